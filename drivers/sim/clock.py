"""Deterministic time for simulated drives: a manual clock and the one lock-step pacer.

Tests, replay and the servo-loop benchmark share :class:`Lockstep`: it is the ``sleep`` injected into
the master and the servo loop, so every cycle runs as fast as the CPU allows and no wall-clock figure
means anything under it. Times are in seconds.
"""
from __future__ import annotations

import threading
import time
from typing import Any, Callable


#: NMT state byte of OPERATIONAL in a heartbeat (CiA 301): only then does a drive answer SYNC with TPDO1
NMT_OPERATIONAL = 0x05

#: real seconds the loop thread yields per idle cycle under :class:`Lockstep` (caps idle holding at ~2000
#: cycles per real second, so a test that waits for something else does not starve the machine)
IDLE_YIELD = 0.0005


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
    """Injected ``sleep`` for master and servo loop over simulated drives on one :class:`ManualClock`.

    Only the loop thread moves time: while the attached loop runs (``loop.pacing``), its ``sleep(dt)``
    first waits (real time, bounded by ``feedback_timeout``) until every drive not in ``skip`` has
    answered every SYNC sent so far with its TPDO1 (a drive that did not answer in time is waited for
    only briefly until it answers again, and its count starts afresh), runs the hooks registered with
    ``at(k, fn)`` once the loop has sent k cycles of motion setpoints since it was attached (idle
    holding between motions does not count), then advances the clock by ``dt`` and ticks the simulated
    drives' clock-driven services (heartbeat production and consumption, supervision) unless
    ``ticking`` is off. Any other thread's sleep (the master's waits for an SDO answer or a state)
    just yields. Before a loop runs (boot), every sleep advances the clock, ticks drives and master,
    and lets SDO answers through with a short real sleep. ``cpu`` accumulates the thread CPU time
    spent in the loop's sleeps, so a benchmark can subtract it.
    """

    heartbeat = "tick"
    realtime = False

    def __init__(self, start: float | ManualClock = 1000.0, feedback_timeout: float = 2.0):
        self.clock = start if isinstance(start, ManualClock) else ManualClock(start)
        self.feedback_timeout = feedback_timeout
        self.arm: Any = None
        self.master: Any = None
        self.loop: Any = None
        self.skip: set[int] = set()
        self.ticking = True
        self.cpu = 0.0
        self.hooks: dict[int, list[Callable[[], None]]] = {}
        self._expected: dict[int, int] = {}
        self._lagging: set[int] = set()
        self._last_syncs = 0
        self._motion_base = 0
        self._resync = False

    def attach_arm(self, arm) -> None:
        self.arm = arm

    def attach_master(self, master) -> None:
        self.master = master

    def attach_loop(self, loop) -> None:
        """Pace ``loop`` (a :class:`vsgate.streaming.servo_loop.ServoLoop`): count SYNCs and TPDO1 answers
        from now on (call again after a drive answered fewer SYNCs than the others, e.g. back from silence)."""
        if self.loop is loop and loop.pacing and threading.get_ident() != loop.thread_ident:
            self._resync = True  # counted afresh by the loop thread itself, between two of its cycles
            return
        self.loop = loop
        self._last_syncs = loop.syncs_sent
        self._motion_base = loop.motion_cycles
        self._expected = {n: f.count for n, f in self.master.monitor.feedback.items()}

    def at(self, cycles: int, fn: Callable[[], None]) -> None:
        """Run ``fn`` once ``cycles`` cycles of motion have gone out since attaching, before the next cycle."""
        self.hooks.setdefault(cycles, []).append(fn)

    def sleep(self, dt: float) -> None:
        loop = self.loop
        if loop is not None and loop.pacing and threading.get_ident() != loop.thread_ident:
            time.sleep(0.0002)  # only the loop thread moves time; the others wait for it
            return
        t0 = time.thread_time()
        try:
            self._pace(dt, loop is not None and loop.pacing)
        finally:
            self.cpu += time.thread_time() - t0

    __call__ = sleep

    def _pace(self, dt: float, looping: bool) -> None:
        if looping:
            loop = self.loop
            if self._resync:  # (from another thread: the answers to the SYNC just sent may still be on the way)
                self._resync = False
                self._last_syncs = loop.syncs_sent
                self._expected = {n: f.count for n, f in self.master.monitor.feedback.items()}
                self._lagging.clear()
            syncs = loop.syncs_sent
            new, self._last_syncs = syncs - self._last_syncs, syncs
            heartbeats = self.master.monitor.heartbeats
            for n, f in self.master.monitor.feedback.items():
                state = heartbeats[n].state
                if n in self.skip or (state is not None and state != NMT_OPERATIONAL):
                    self._expected[n] = f.count  # skipped, or no PDO at all in its NMT state: nothing to wait for
                    self._lagging.add(n)  # and when it is back, only briefly until it answers again
                    continue
                want = self._expected.get(n, f.count) + new
                timeout = 0.05 if n in self._lagging else self.feedback_timeout
                if f.wait_count(want, timeout=timeout):
                    self._expected[n] = want
                    self._lagging.discard(n)
                else:  # silent or behind: count afresh from what it has answered
                    self._expected[n] = f.count
                    self._lagging.add(n)
            if loop.progress.running:
                for fn in self.hooks.pop(loop.motion_cycles - self._motion_base, []):
                    fn()
            else:
                time.sleep(IDLE_YIELD)  # holding: no need to spin the CPU (and the clock) flat out
        else:
            time.sleep(0.0002)  # boot / enable: let the SDO answers through
        self.clock.advance(max(0.0, dt))
        if self.ticking and self.arm is not None:
            self.arm.tick()
        if self.ticking and self.master is not None and not looping:
            self.master.tick()  # the loop ticks the master (heartbeat) itself
