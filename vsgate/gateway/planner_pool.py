"""Planning off the servo thread: ``vsgate.plan`` in worker processes.

The CSP streamer is a Python thread; a planner running in the same interpreter
competes with it for the GIL and shows up as servo-cycle lateness. The gateway
therefore plans in a small pool of *spawned* processes (never forked: the
parent holds Zenoh and CAN threads). ``processes=0`` plans in the calling
thread instead (handy for debugging; not for a gateway streaming to drives). Worker processes run
at niceness +10, so on a loaded machine the scheduler prefers the servo thread.
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import threading
from dataclasses import dataclass
from typing import Any

from vsgate.errors import VsgateError
from vsgate.planner.samples import SampledTrajectory


class PlanTimeout(VsgateError):
    code = "timeout"


@dataclass
class PlanResult:
    """What the gateway keeps of a plan: JSON-ready summary/report and the servo-rate samples.

    duration: trajectory duration (s). samples: the planner's :class:`SampledTrajectory` (q rad, qd rad/s, qdd rad/s², tau N·m),
    sampled at the request's servo period (the profile's by default).
    """

    duration: float
    summary: dict[str, Any]
    report: dict[str, Any]
    samples: SampledTrajectory
    profile: str
    servo_samples: SampledTrajectory | None = None
    servo_error: dict[str, Any] | None = None


def plan_request(request: dict) -> PlanResult:
    """Plan ``request`` (the ``vsgate plan`` schema) here and now. Raises the planner's ``VsgateError``s.

    ``samples`` are at the request's servo period; ``servo_samples`` at the profile's servo period, the
    cycle the drives are configured for (the same object when the periods agree). When resampling at the
    profile's period breaks a limit, ``servo_samples`` is None and ``servo_error`` says why (the plan can
    still be returned, but not executed).
    """
    import vsgate

    plan = vsgate.plan(request)
    samples = plan.sample()
    servo_samples, servo_error = samples, None
    if abs(plan.profile.servo_period - samples.period) > 1e-12:
        try:
            servo_samples = plan.sample(plan.profile.servo_period)
        except VsgateError as exc:
            servo_samples, servo_error = None, exc.to_dict()
    return PlanResult(duration=float(plan.duration), summary=plan.summary(), report=plan.report,
                      samples=samples, profile=plan.profile.name, servo_samples=servo_samples,
                      servo_error=servo_error)


#: niceness added to planner worker processes: planning is background work next to the servo thread
PLANNER_NICENESS = 10


def _init_worker() -> None:
    """Worker process setup: lower priority; ignore SIGINT (a Ctrl-C in the terminal reaches the whole
    process group; the gateway process decides when its planners stop)."""
    import os
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        os.nice(PLANNER_NICENESS)
    except OSError:  # pragma: no cover - lowering one's own priority is always allowed on Linux
        pass


def _warm_up() -> bool:
    import vsgate  # noqa: F401 - import the planner (numpy, scipy, pinocchio) once per worker process
    from vsgate.planner import planning  # noqa: F401

    return True


class Planner:
    """Plans requests in ``processes`` spawned worker processes (0: in the calling thread)."""

    def __init__(self, processes: int = 1, timeout: float = 60.0):
        self.processes = processes
        self.timeout = timeout
        self._lock = threading.Lock()
        self._pool: cf.ProcessPoolExecutor | None = None
        if processes > 0:
            self._pool = self._new_pool()

    def _new_pool(self) -> cf.ProcessPoolExecutor:
        pool = cf.ProcessPoolExecutor(max_workers=self.processes, mp_context=multiprocessing.get_context("spawn"),
                                      initializer=_init_worker)
        pool.submit(_warm_up)  # start loading the planner now, not on the first request
        return pool

    def plan(self, request: dict) -> PlanResult:
        if self._pool is None:
            return plan_request(request)
        with self._lock:
            pool = self._pool
        if pool is None:
            raise VsgateError("planner is shut down")
        try:
            future = pool.submit(plan_request, request)
        except (cf.process.BrokenProcessPool, RuntimeError):
            pool = self._restart(pool)
            future = pool.submit(plan_request, request)
        try:
            return future.result(timeout=self.timeout)
        except cf.TimeoutError:
            future.cancel()
            raise PlanTimeout(f"planning took longer than {self.timeout:g} s") from None
        except cf.process.BrokenProcessPool:
            self._restart(pool)
            raise VsgateError("the planner process died while planning this request (request not executed)") from None

    def _restart(self, broken: cf.ProcessPoolExecutor) -> cf.ProcessPoolExecutor:
        with self._lock:
            if self._pool is broken:
                broken.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()
            return self._pool

    def close(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
