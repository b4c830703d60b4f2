"""SCHED_FIFO for every thread of the gateway's process while it runs with the CPU split (Linux, where the OS
allows it; elsewhere, or refused, normal scheduling and a note saying so).

Why: with the CPU split (:mod:`vsgate.gateway.cpus`) every thread of the gateway runs on one CPU. The servo
loop's thread is at SCHED_FIFO 80, but each cycle it needs the GIL, and the GIL may be held by one of the
process's other threads (Zenoh's callbacks, the query lanes, the state publisher, simulated drives' helpers).
At normal scheduling such a thread shares its CPU with any other process there (a browser showing the
console, the console itself, a compiler), and a thread preempted while it holds the GIL keeps the servo loop
waiting for the rest of the other process's time slice: ``tools/bench_console.py``'s motion, with a busy Python
loop in place of the console (a one-off run before this module), had 2 overruns in 2538 cycles without it and 14
with it, although a bare SCHED_FIFO thread on this host woke within 0.12 ms with one or two busy processes beside it.

At :data:`GATEWAY_THREAD_PRIORITY` (1, the lowest real-time priority) those threads are above every normal
process and below every thread that asks for its own priority (the servo loop 80, the fieldbus notifier 75,
simulated drives 70; :mod:`drivers.realtime`). They are raised once the gateway has started them (the
end of :meth:`Gateway.start <vsgate.gateway.service.Gateway.start>`), and threads started later inherit it from
the thread that starts them. Child processes must not: a planner worker importing at SCHED_FIFO on the gateway's CPU would hold it
for a second, so they start under :func:`normal_scheduling` and set their own niceness as before.
"""
from __future__ import annotations

import contextlib
import logging
import os
from typing import Iterator

log = logging.getLogger(__name__)

#: SCHED_FIFO priority of the gateway process's threads that do not ask for their own
GATEWAY_THREAD_PRIORITY = 1
#: s between two sweeps (:meth:`ProcessPriority.sweep_due`) for threads started at normal scheduling meanwhile
SWEEP_PERIOD = 1.0


def fifo_allowed() -> bool:
    """Whether this process may take SCHED_FIFO (root, or an RLIMIT_RTPRIO of at least 1; CAP_SYS_NICE alone
    is not seen here and counts as not allowed)."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        return True
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    except (ImportError, AttributeError, OSError, ValueError):
        return False
    return soft == resource.RLIM_INFINITY or soft >= 1


def _thread_ids() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # pragma: no cover - not Linux
        return []


class ProcessPriority:
    """Every thread of this process at normal scheduling raised to SCHED_FIFO ``priority`` until
    :meth:`restore` (threads already real-time keep theirs; ``exclude``: native thread ids left as they are,
    e.g. the thread that started the gateway, which is the caller's: a demo's figures, a test).
    :attr:`note` says what the OS granted; :meth:`restore` puts the raised threads, and those started from
    them meanwhile, back to normal scheduling, and is idempotent."""

    def __init__(self, priority: int = GATEWAY_THREAD_PRIORITY, exclude: frozenset[int] = frozenset(),
                 what: str = "the gateway's threads"):
        self.priority = priority
        self.exclude = exclude
        self.raised: list[int] = []
        self.refused = False
        self._next_sweep: float | None = None
        if not hasattr(os, "sched_setscheduler"):
            self.refused = True
            self.note = f"SCHED_FIFO not available on this OS; {what} at normal scheduling"
            return
        self.sweep()
        if self.refused:
            self.note = f"SCHED_FIFO refused by the OS; {what} at normal scheduling"
        else:
            self.note = f"{what} at SCHED_FIFO {priority} or above"

    def sweep(self) -> int:
        """Raise the threads at normal scheduling not raised yet (Zenoh's runtime starts threads when it needs
        them, from whatever thread asks, e.g. a client session the caller opens); how many. Nothing once
        the OS refused."""
        if self.refused:
            return 0
        count = 0
        for tid in _thread_ids():
            if tid in self.exclude:
                continue
            try:
                if os.sched_getscheduler(tid) != os.SCHED_OTHER:
                    continue
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(self.priority))
            except PermissionError:
                self.refused = True
                return count
            except OSError:  # a thread that has just exited
                continue
            self.raised.append(tid)
            count += 1
        return count

    def sweep_due(self, now: float) -> None:
        """:meth:`sweep` once every :data:`SWEEP_PERIOD` s of ``now`` (monotonic s; the gateway's state
        publisher calls it every period)."""
        if self._next_sweep is None or now >= self._next_sweep:
            if self._next_sweep is not None:
                self.sweep()
            self._next_sweep = now + SWEEP_PERIOD

    @property
    def granted(self) -> bool:
        return bool(self.raised)

    def restore(self) -> None:
        self.refused = True  # no sweep after it
        raised, self.raised = self.raised, []
        for tid in raised + [t for t in _thread_ids() if t not in raised and _is_fifo_at(t, self.priority)]:
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:  # exited meanwhile
                continue


def _is_fifo_at(tid: int, priority: int) -> bool:
    """A thread started meanwhile from a raised one (it inherited the raised priority)."""
    try:
        return os.sched_getscheduler(tid) == os.SCHED_FIFO and os.sched_getparam(tid).sched_priority == priority
    except OSError:
        return False


@contextlib.contextmanager
def normal_scheduling() -> Iterator[None]:
    """The calling thread at normal scheduling for the block, then back to its policy: a child process
    started in the block starts at normal scheduling (it inherits the starting thread's policy)."""
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        yield
        return
    if policy == os.SCHED_OTHER:
        yield
        return
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:  # pragma: no cover - lowering one's own priority is always allowed
        yield
        return
    try:
        yield
    finally:
        try:
            os.sched_setscheduler(0, policy, param)
        except OSError:  # pragma: no cover - root gave it a moment ago
            log.warning("could not give the thread its SCHED_FIFO priority back after starting a child process")
