"""The speed override of a running replay: requests from any thread or a signal handler
(:class:`OverrideControl`), and handing the re-timed rest of the running run to the servo loop
(:class:`LiveRun`).

Requests: :meth:`OverrideControl.set` (a factor in [0.01, 1]; the command line's stdin lines, parsed by
:func:`vsgate.replay.override.parse_factor`) and :meth:`OverrideControl.step` (halve or double, clipped to
[0.01, 1]; SIGUSR1 steps down, SIGUSR2 up, :func:`override_signals`). Both only queue the request (a
``queue.SimpleQueue``, whose ``put`` is safe in a signal handler); the replay's thread applies them in
order (:meth:`OverrideControl.take`) and re-times the running run with :class:`LiveRun`.
"""
from __future__ import annotations

import math
import queue
import signal
import threading
import time
from contextlib import contextmanager
from typing import Callable, Iterator

from vsgate.errors import SafetyError
from vsgate.replay.override import Recorded, Warp, check_factor, step_factor, warp_start, warp_tail

#: samples ahead of the last one sent where a re-timed rest starts, at first (doubled after each refusal)
LEAD_SECONDS = 0.05
ATTEMPTS = 6


class OverrideControl:
    """The override factor of a replay and the requests to change it (thread- and signal-safe)."""

    def __init__(self, factor: float = 1.0):
        self.factor = check_factor(factor)
        self._requests: "queue.SimpleQueue[tuple[str, float]]" = queue.SimpleQueue()

    def set(self, factor: float) -> None:
        """Ask for ``factor`` (raises RequestError, naming it, outside [0.01, 1])."""
        self._requests.put(("set", check_factor(factor, "override")))

    def step(self, up: bool) -> None:
        """Ask for double (up) or half (down) the factor in force when the request is applied."""
        self._requests.put(("step", 1.0 if up else 0.0))

    def take(self, timeout: float = 0.0) -> bool:
        """Apply the queued requests (waiting up to ``timeout`` s for one); True if the factor changed."""
        before = self.factor
        try:
            item = self._requests.get(timeout=timeout) if timeout > 0 else self._requests.get_nowait()
        except queue.Empty:
            return False
        while True:
            kind, value = item
            self.factor = value if kind == "set" else step_factor(self.factor, up=value > 0)
            try:
                item = self._requests.get_nowait()
            except queue.Empty:
                break
        return self.factor != before


@contextmanager
def override_signals(control: OverrideControl) -> Iterator[None]:
    """SIGUSR1 halves the override, SIGUSR2 doubles it (clipped to [0.01, 1]) while the block runs; only in
    the main thread (where Python delivers signals), the previous handlers restored after."""
    previous = {}
    if threading.current_thread() is threading.main_thread():
        handlers = {signal.SIGUSR1: lambda *_: control.step(up=False), signal.SIGUSR2: lambda *_: control.step(up=True)}
        previous = {sig: signal.signal(sig, h) for sig, h in handlers.items()}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class LiveRun:
    """One run of ``rec`` on the servo loop, started at ``factor``: :attr:`warp` is what it sends (what the
    loop has, after every accepted splice). ``changes``: (sample after which the new rate starts, factor)."""

    def __init__(self, servo, rec: Recorded, factor: float, start: Warp | None = None):
        self.servo, self.rec = servo, rec
        self.warp = start if start is not None else warp_start(rec, factor)
        self.factors = [factor]
        self.changes: list[tuple[int, float]] = []
        self.lead = max(2, math.ceil(LEAD_SECONDS / rec.period))

    @property
    def warped(self) -> bool:
        """Whether the samples sent are anything but the recorded ones."""
        return any(f != 1.0 for f in self.factors)

    def apply(self, handle, factor: float, warn: Callable[[str], None]) -> int | None:
        """Re-time the rest of the running ``handle`` to ``factor`` from a sample not sent yet; returns that
        sample (the last one unchanged), or None when the run ends before one could be taken."""
        lead = self.lead
        for _ in range(ATTEMPTS):
            if handle.done:
                return None
            t0 = time.monotonic()
            after = max(handle.sample, 0) + lead
            if after >= self.warp.n_samples - 1:
                return None  # ending anyway: the factor applies from the next run
            w = self.warp
            tail = warp_tail(self.rec, w.tau[after - 1] if after > 0 else 0.0, w.tau[after], factor,
                             at_rest=after == 0)
            try:
                req = self.servo.splice(handle, after, tail.trajectory())
            except SafetyError as exc:  # not expected: a warp of a checked motion at a lower speed
                warn(f"override {factor:.0%} refused: {exc}")
                return None
            if req.accepted:
                self.warp = w.spliced(after, tail)
                self.factors.append(factor)
                self.changes.append((after, factor))
                return after
            # too late for that sample (or the run not started yet): start later, by what the attempt took
            # and twice the lead, after a period
            lead = 2 * lead + math.ceil((time.monotonic() - t0) / self.rec.period)
            time.sleep(self.rec.period)
        warn(f"override {factor:.0%} not taken after {ATTEMPTS} attempts; it applies from the next run")
        return None
