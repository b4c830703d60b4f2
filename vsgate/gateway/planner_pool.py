"""Planning off the servo thread: ``vsgate.plan`` in worker processes.

The servo loop is a Python thread; a planner running in the same interpreter
competes with it for the GIL and shows up as servo-cycle lateness. The gateway
therefore plans in a small pool of *spawned* processes (never forked: the
parent holds Zenoh and CAN threads). ``processes=0`` plans in the calling
thread instead (handy for debugging; not for a gateway streaming to drives). Worker processes run
at niceness +10, so on a loaded machine the scheduler prefers the servo thread; they load every
shipped profile and plan once at start (warm), and exit when the gateway dies, even by SIGKILL.
"""
from __future__ import annotations

import multiprocessing
import pickle
import queue
import threading
import time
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


def retime_request(request: dict):
    """Plan ``request`` again and return what re-timing its motion needs
    (:class:`vsgate.planner.retime_data.RetimeData`, None for a jerk-limited plan) with the plan's servo samples,
    by whose q the gateway checks that it is the plan it executes (planning is deterministic)."""
    import vsgate
    from vsgate.planner.retime_data import RetimeData

    plan = vsgate.plan(request)
    samples = plan.sample(plan.profile.servo_period)
    data = RetimeData.from_plan(plan)
    if data is not None and abs(data.period - samples.period) > 1e-12:
        data = None  # planned at another servo period than the drives'; re-timing works at the plan's own
    return data, samples


#: niceness added to planner worker processes: planning is background work next to the servo thread
PLANNER_NICENESS = 10


def _init_worker() -> None:
    """Worker process setup: die with the gateway; lower priority; ignore SIGINT (a Ctrl-C in the terminal
    reaches the whole process group; the gateway process decides when its planners stop); warm the planner."""
    import os
    import signal

    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        os.nice(PLANNER_NICENESS)
    except OSError:  # pragma: no cover - lowering one's own priority is always allowed on Linux
        pass
    _warm_up()


def _die_with_parent() -> None:
    """Exit as soon as the gateway process is gone, even after a SIGKILL that gave it no chance to shut the
    pool down: a thread blocks on the parent's sentinel, the pipe that spawn gives every child and that the
    kernel closes when the parent dies. (PR_SET_PDEATHSIG would fire when the *thread* that spawned the
    worker exits, and the pool spawns workers from whichever thread submits; the sentinel has no such catch.)
    The multiprocessing resource tracker exits by itself once the gateway and every worker are gone (its
    pipe's last writer closes)."""
    import multiprocessing.connection
    import os
    import threading

    parent = multiprocessing.parent_process()
    if parent is None:  # pragma: no cover - only ever called in a spawned worker
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="vsgate-planner-parent-watch", daemon=True).start()


die_with_parent = _die_with_parent  # also for the gateway's other helper processes (re-timing)


def _warm_up() -> bool:
    """Import the planner and load every shipped profile with its Pinocchio model, then plan a tiny motion on
    each, so that no request pays for imports, YAML/URDF parsing, model building or first-call caches."""
    import vsgate  # noqa: F401 - numpy, scipy, pinocchio, the C kernel
    from vsgate.planner.planning import cached_profile
    from vsgate.profile import available_profiles

    for name in available_profiles():
        try:
            profile = cached_profile(name)
            home = profile.home.tolist()
            step = [q + 0.05 if q + 0.05 <= hi else q - 0.05 for q, hi in zip(home, profile.position_limits[:, 1])]
            vsgate.plan({"profile": name, "path": {"kind": "joint", "waypoints": [home, step]}, "grid": 20})
        except Exception:  # noqa: BLE001 - a broken profile only loses its warm-up; requests name the error
            continue
    return True


warm_up = _warm_up


def _worker_main(conn) -> None:
    """A planner worker: requests over its own pipe, one at a time, until None or the pipe closes."""
    _init_worker()
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        try:
            reply = ("ok", plan_request(request))
        except Exception as exc:  # noqa: BLE001 - every error goes back to the caller, who raises it
            reply = ("error", exc)
        try:
            conn.send(reply)
        except (pickle.PicklingError, TypeError, AttributeError):  # an exception that does not pickle
            conn.send(("error", RuntimeError(f"{type(reply[1]).__name__}: {reply[1]}")))


class _Worker:
    """One spawned planner process and the parent's end of its pipe."""

    def __init__(self, ctx):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child,), name="vsgate-planner", daemon=True)
        self.process.start()
        child.close()

    def stop(self, wait: bool) -> None:
        try:
            self.conn.send(None)
        except OSError:
            pass
        if wait:
            self.process.join(5.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(1.0)
        self.conn.close()


class Planner:
    """Plans requests in ``processes`` spawned worker processes (0: in the calling thread).

    Each worker has its own pipe: the calling thread sends the request and receives the result itself, with
    no executor threads or queues in between (the request and the ~20 kB result are pickled once each way).
    A request waits for an idle worker; ``timeout`` (s) covers the wait and the planning. A worker that
    overruns the timeout is killed and replaced, so it cannot hold up the next requests.
    """

    def __init__(self, processes: int = 1, timeout: float = 60.0):
        self.processes = processes
        self.timeout = timeout
        self._ctx = multiprocessing.get_context("spawn")
        self._lock = threading.Lock()
        # last in, first out: a lone request goes to the worker that planned last, whose caches are warm (a FIFO
        # would rotate through the workers and hand each request to the one idle longest)
        self._idle: queue.LifoQueue[_Worker] = queue.LifoQueue()
        self._workers: list[_Worker] = []
        self._closed = False
        for _ in range(processes):  # spawned (and warming) now, not on the first requests
            self._add()

    def _add(self) -> None:
        worker = _Worker(self._ctx)
        with self._lock:
            self._workers.append(worker)
        self._idle.put(worker)

    def _replace(self, worker: _Worker) -> None:
        with self._lock:
            if worker in self._workers:
                self._workers.remove(worker)
            closed = self._closed
        worker.stop(wait=False)
        if not closed:
            self._add()

    def worker_pids(self) -> list[int]:
        """Process ids of the live planner workers (diagnostics, tests)."""
        with self._lock:
            return [w.process.pid for w in self._workers if w.process.is_alive()]

    def plan(self, request: dict) -> PlanResult:
        if self.processes == 0:
            return plan_request(request)
        return self._call(request)

    def _call(self, request):
        deadline = time.monotonic() + self.timeout
        if self._closed:
            raise VsgateError("planner is shut down")
        try:
            worker = self._idle.get(timeout=self.timeout)
        except queue.Empty:
            raise PlanTimeout(f"no planner process became free within {self.timeout:g} s") from None
        try:
            worker.conn.send(request)
            if not worker.conn.poll(max(0.0, deadline - time.monotonic())):
                self._replace(worker)
                raise PlanTimeout(f"planning took longer than {self.timeout:g} s")
            kind, value = worker.conn.recv()
        except (EOFError, OSError):
            self._replace(worker)
            raise VsgateError("the planner process died while planning this request (request not executed)") from None
        self._idle.put(worker)
        if kind == "error":
            raise value
        return value

    def close(self) -> None:
        with self._lock:
            self._closed, workers, self._workers = True, self._workers, []
        for worker in workers:
            worker.stop(wait=True)
