"""Which CPUs the gateway's process and its helper processes run on (Linux; elsewhere nothing is pinned).

With :attr:`GatewayOptions.cpu_split <vsgate.gateway.service.GatewayOptions>` (what ``vsgate serve`` does by
default) on a machine with at least 2 usable CPUs:

- every thread of the gateway process (the servo loop, the fieldbus, Zenoh's threads, the query lanes) runs
  on one CPU, the first usable one;
- the express planner worker, the one that takes a lone plan request, runs on the others;
- the niced planner workers and the re-timing process run anywhere: at niceness +10 they yield the gateway's
  CPU to the gateway (a process that starts, or restarts, gets its CPUs from the gateway as it starts,
  before it lowers its niceness).

One gateway per process: a second one started while the first runs sees only the first's CPU (so it does not
split), and the first one's close gives every thread its old mask back.

Why: a plan request passes through about six threads (Zenoh's, the callback, the plan lane, the worker and
back). Each hand-over between threads on different CPUs is a wake-up across CPUs, which on a virtual machine
whose idle CPUs halt costs tens of microseconds, and the servo thread pays the same when it wakes for its
cycle. With the gateway's threads on one CPU their hand-overs stay on it, and only the two to and from the
express worker cross. The same split is what a real-time controller does anyway: keep planning off the
servo loop's CPU. ``tools/bench_gateway.py`` measures both ways in one run.
"""
from __future__ import annotations

import os
from dataclasses import dataclass


@dataclass(frozen=True)
class CpuSplit:
    """CPU numbers (as ``os.sched_setaffinity`` takes them) for each part of a gateway."""

    gateway: frozenset[int]   # every thread of the gateway process
    express: frozenset[int]   # the express planner worker
    planners: frozenset[int]  # the niced planner workers and the re-timing process


def usable_cpus() -> frozenset[int]:
    """The CPUs this thread may run on (every CPU where affinity is not supported)."""
    try:
        return frozenset(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return frozenset(range(os.cpu_count() or 1))


def split_cpus(usable: frozenset[int] | None = None) -> CpuSplit | None:
    """The split for ``usable`` CPUs (this thread's by default); None with fewer than 2 (nothing to split)."""
    cpus = sorted(usable_cpus() if usable is None else usable)
    if len(cpus) < 2:
        return None
    return CpuSplit(gateway=frozenset(cpus[:1]), express=frozenset(cpus[1:]), planners=frozenset(cpus))


def pin_this_process(cpus: frozenset[int] | None) -> None:
    """Helper processes: run on ``cpus`` from now on (None: leave as inherited). Call before starting threads."""
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except (AttributeError, OSError):  # pragma: no cover - not Linux, or a CPU taken away meanwhile
            pass


def pin_child(pid: int, cpus: frozenset[int] | None) -> None:
    """A helper process just started (by ``pid``) on ``cpus`` at once, not only once it has set them itself:
    a child started from a pinned thread would otherwise import and warm up on the gateway's CPU first."""
    if cpus:
        try:
            os.sched_setaffinity(pid, cpus)
        except (AttributeError, OSError):  # pragma: no cover - not Linux, or already gone (its own error)
            pass


def _thread_ids() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # pragma: no cover - not Linux
        return []


class ProcessPin:
    """Every thread of this process on ``cpus`` until :meth:`restore` (threads started meanwhile inherit the
    pin from the thread that starts them). :meth:`restore` gives every thread the mask the calling thread had;
    it is idempotent."""

    def __init__(self, cpus: frozenset[int]):
        self.cpus = cpus
        self._before = usable_cpus()
        self._pinned = False
        for tid in _thread_ids():
            try:
                os.sched_setaffinity(tid, cpus)
                self._pinned = True
            except (AttributeError, OSError):  # a thread that has just exited
                continue

    @property
    def pinned(self) -> bool:
        return self._pinned

    def restore(self) -> None:
        if not self._pinned:
            return
        self._pinned = False
        for tid in _thread_ids():
            try:
                os.sched_setaffinity(tid, self._before)
            except (AttributeError, OSError):
                continue
