"""Deterministic time for simulated drives: a manual clock and the one lock-step pacer.

Tests, replay (``--lockstep`` time base) and the streamer benchmark share :class:`Lockstep`: it is
the ``sleep`` injected into the master and the streamer, so every cycle runs as fast as the CPU
allows and no wall-clock figure means anything under it. Times are in seconds.
"""
from __future__ import annotations

import threading
import time
from typing import Any, Callable


class ManualClock:
    """A clock tests advance by hand: ``clock()`` returns the time in s."""

    def __init__(self, start: float = 0.0):
        self._t = float(start)
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self._t

    def advance(self, dt: float) -> float:
        if dt < 0:
            raise ValueError(f"a clock does not go back (dt = {dt})")
        with self._lock:
            self._t += dt
            return self._t


class Lockstep:
    """Injected ``sleep`` for master and streamer over simulated drives on one :class:`ManualClock`.

    While the attached streamer runs, ``sleep(dt)`` first waits (real time, bounded by
    ``feedback_timeout``) until every drive not in ``skip`` has answered every SYNC sent so far with its
    TPDO1, runs the hooks registered with ``at(k, fn)`` for k SYNCs sent, then advances the clock by
    ``dt`` and ticks the clock-driven services (drive heartbeats, gateway heartbeat) unless
    ``ticking`` is off. Outside a run (boot, enable) it lets SDO answers through with a short real
    sleep. ``cpu`` accumulates the thread CPU time spent in here, so a benchmark can subtract it.
    """

    heartbeat = "tick"
    realtime = False

    def __init__(self, start: float | ManualClock = 1000.0, feedback_timeout: float = 2.0):
        self.clock = start if isinstance(start, ManualClock) else ManualClock(start)
        self.feedback_timeout = feedback_timeout
        self.arm: Any = None
        self.master: Any = None
        self.streamer: Any = None
        self.skip: set[int] = set()
        self.ticking = True
        self.cpu = 0.0
        self.hooks: dict[int, list[Callable[[], None]]] = {}
        self._base: dict[int, int] = {}
        self._sync_base = 0

    def attach_arm(self, arm) -> None:
        self.arm = arm

    def attach_master(self, master) -> None:
        self.master = master

    def attach_streamer(self, streamer) -> None:
        """Count SYNCs and TPDO1 answers from now on (a streamer that has run before keeps its totals)."""
        self.streamer = streamer
        self._sync_base = streamer.syncs_sent
        self._base = {n: f.count for n, f in self.master.monitor.feedback.items()}

    def at(self, syncs: int, fn: Callable[[], None]) -> None:
        """Run ``fn`` once the streamer has sent ``syncs`` SYNCs, before the next cycle."""
        self.hooks.setdefault(syncs, []).append(fn)

    def sleep(self, dt: float) -> None:
        t0 = time.thread_time()
        try:
            self._pace(dt)
        finally:
            self.cpu += time.thread_time() - t0

    __call__ = sleep

    def _pace(self, dt: float) -> None:
        if self.streamer is not None and self.streamer.progress.running:
            sent = self.streamer.syncs_sent - self._sync_base
            for n, f in self.master.monitor.feedback.items():
                if n not in self.skip:
                    f.wait_count(self._base[n] + sent, timeout=self.feedback_timeout)
            for fn in self.hooks.pop(sent, []):
                fn()
        else:
            time.sleep(0.0002)  # boot / enable: let the SDO answers through
        self.clock.advance(max(0.0, dt))
        if self.ticking and self.arm is not None:
            self.arm.tick()
        if self.ticking and self.master is not None:
            self.master.tick()
