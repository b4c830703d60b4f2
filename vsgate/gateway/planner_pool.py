"""Planning off the servo thread: ``vsgate.plan`` in worker processes.

The servo loop is a Python thread; a planner running in the same interpreter
competes with it for the GIL and shows up as servo-cycle lateness. The gateway
therefore plans in a small pool of *spawned* processes (never forked: the
parent holds Zenoh and CAN threads). ``processes=0`` plans in the calling
thread instead (handy for debugging; not for a gateway streaming to drives). Worker processes run
at niceness +10, so on a loaded machine the scheduler prefers the servo side; they load every
shipped profile and plan once at start (warm), and exit when the gateway dies, even by SIGKILL.

Where at least 2 CPUs are usable, one more worker, the *express* worker, runs at the gateway's own
priority and takes a request only when no other plan is running: a lone plan on an otherwise idle
machine is not slowed by the niceness (it uses one CPU and leaves the others to the servo side), while
under load (a plan already running) every plan goes to the niced workers, as before.

A worker answers with one binary message: a small header, the reply body (duration, summary, report)
encoded as JSON once, in the worker, so the gateway forwards the bytes, and the sample arrays as raw
float64 (:meth:`SampledTrajectory.to_bytes`): no pickling of arrays, no JSON encoding in the servo
process.
"""
from __future__ import annotations

import json
import multiprocessing
import os
import pickle
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

from vsgate.errors import VsgateError
from vsgate.gateway.jsonbytes import to_json_bytes
from vsgate.planner.samples import SampledTrajectory


class PlanTimeout(VsgateError):
    code = "timeout"


@dataclass
class PlanResult:
    """What the gateway keeps of a plan: the servo-rate samples and the reply body, JSON encoded once.

    duration: trajectory duration (s). samples: the planner's :class:`SampledTrajectory` (q rad, qd rad/s,
    qdd rad/s², tau N·m), sampled at the request's servo period (the profile's by default). body: the JSON
    object ``{"duration", "summary", "report"}`` (UTF-8 bytes); :attr:`summary` and :attr:`report` decode it.
    samples_json: ``samples.to_dict()`` as JSON, only when the caller asked for it (the gateway sends it once
    and drops it).
    """

    duration: float
    samples: SampledTrajectory
    profile: str
    servo_samples: SampledTrajectory | None = None
    servo_error: dict[str, Any] | None = None
    body: bytes = b"{}"
    samples_json: bytes | None = None

    @property
    def summary(self) -> dict[str, Any]:
        return self._decoded()["summary"]

    @property
    def report(self) -> dict[str, Any]:
        return self._decoded()["report"]

    def _decoded(self) -> dict[str, Any]:
        decoded = self.__dict__.get("_body_dict")
        if decoded is None:  # decoded on demand: the gateway itself only forwards the bytes
            decoded = self.__dict__["_body_dict"] = json.loads(self.body)
        return decoded

    def reply_bytes(self, plan_id: str) -> bytes:
        """The plan reply ``{"plan_id", "duration", "summary", "report"[, "samples"]}`` as JSON bytes, built
        around the body without decoding it."""
        parts = [b'"plan_id":' + json.dumps(plan_id).encode()]
        inner = self.body.strip()[1:-1]
        if inner.strip():
            parts.append(inner)
        if self.samples_json is not None:
            parts.append(b'"samples":' + self.samples_json)
        return b"{" + b",".join(parts) + b"}"


def plan_request(request: dict, samples_json: bool = False) -> PlanResult:
    """Plan ``request`` (the ``vsgate plan`` schema) here and now. Raises the planner's ``VsgateError``s.

    ``samples`` are at the request's servo period; ``servo_samples`` at the profile's servo period, the
    cycle the drives are configured for (the same object when the periods agree). When resampling at the
    profile's period breaks a limit, ``servo_samples`` is None and ``servo_error`` says why (the plan can
    still be returned, but not executed). ``samples_json``: also encode the samples for the reply.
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
    body = to_json_bytes({"duration": float(plan.duration), "summary": plan.summary(), "report": plan.report})
    return PlanResult(duration=float(plan.duration), samples=samples, profile=plan.profile.name,
                      servo_samples=servo_samples, servo_error=servo_error, body=body,
                      samples_json=to_json_bytes(samples.to_dict()) if samples_json else None)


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


def _init_worker(niceness: int = PLANNER_NICENESS) -> None:
    """Worker process setup: die with the gateway; lower priority by ``niceness`` (0 for the express
    worker); ignore SIGINT (a Ctrl-C in the terminal reaches the whole process group; the gateway process
    decides when its planners stop); warm the planner, always at :data:`PLANNER_NICENESS`: the express
    worker warms up in a thread of its own at that niceness (Linux nices threads one by one), because a
    warm-up at full priority takes a CPU for about a second while the gateway starts its drives (simulated
    drives in the gateway's process missed heartbeats that way)."""
    import signal

    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if niceness:
        _lower_priority(niceness)
        _warm_up()
        return
    warm = threading.Thread(target=lambda: (_lower_priority(PLANNER_NICENESS), _warm_up()),
                            name="vsgate-planner-warm-up")
    warm.start()
    warm.join()


def _lower_priority(niceness: int) -> None:
    """Add ``niceness`` to the calling thread's (on Linux; elsewhere the process's)."""
    try:
        os.nice(niceness)
    except OSError:  # pragma: no cover - lowering one's own priority is always allowed on Linux
        pass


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


#: result message: tag b"R", header length, pickled header (small: numbers, names, part sizes), parts;
#: b"E" + a pickled exception; b"W" alone, once, when the worker has warmed up
_RESULT, _ERROR, _WARM = b"R", b"E", b"W"
_LENGTH = struct.Struct("<I")


def _pack_result(result: PlanResult) -> bytes:
    """One message for ``result``: the body and samples JSON as they are, the trajectories as raw arrays."""
    servo = result.servo_samples
    servo_kind = "none" if servo is None else "same" if servo is result.samples else "own"
    parts = [result.body, result.samples_json or b"", result.samples.to_bytes(),
             servo.to_bytes() if servo_kind == "own" else b""]
    header = pickle.dumps({"duration": result.duration, "profile": result.profile,
                           "servo_error": result.servo_error, "servo": servo_kind,
                           "samples_json": result.samples_json is not None, "sizes": [len(p) for p in parts]},
                          protocol=pickle.HIGHEST_PROTOCOL)
    return b"".join([_RESULT, _LENGTH.pack(len(header)), header, *parts])


def _unpack_result(message: bytes) -> PlanResult:
    view = memoryview(message)
    (size,) = _LENGTH.unpack_from(view, 1)
    offset = 1 + _LENGTH.size + size
    header = pickle.loads(view[1 + _LENGTH.size:offset])
    parts = []
    for size in header["sizes"]:
        parts.append(view[offset:offset + size])
        offset += size
    samples = SampledTrajectory.from_bytes(parts[2])
    servo = None
    if header["servo"] != "none":
        servo = samples if header["servo"] == "same" else SampledTrajectory.from_bytes(parts[3])
    return PlanResult(duration=header["duration"], samples=samples, profile=header["profile"],
                      servo_samples=servo, servo_error=header["servo_error"], body=bytes(parts[0]),
                      samples_json=bytes(parts[1]) if header["samples_json"] else None)


def _pack_error(exc: BaseException) -> bytes:
    """The planner's exception, pickled; one that does not survive the round trip goes as its message."""
    try:
        message = _ERROR + pickle.dumps(exc, protocol=pickle.HIGHEST_PROTOCOL)
        pickle.loads(message[1:])  # an exception class with its own __init__ may pickle but not unpickle
        return message
    except Exception:  # noqa: BLE001 - whatever the reason, the caller still gets the message
        return _ERROR + pickle.dumps(RuntimeError(f"{type(exc).__name__}: {exc}"))


#: multiprocessing.Connection's frame header (the message length, big-endian), for messages under 2 GiB
_FRAME = struct.Struct("!i")


def send_whole(conn, data: bytes) -> None:
    """``conn.send_bytes(data)`` in as few writes as the socket takes (one, for a plan result).

    ``Connection.send_bytes`` writes a message over 16 kB as two, its length and then the data; the first
    wakes the reader, which reads the length and sleeps again until the second: two wake-ups (each a
    cross-CPU interrupt on a virtual machine) where one does."""
    if len(data) > 0x7FFFFFFF:  # pragma: no cover - another frame format; never a plan result
        conn.send_bytes(data)
        return
    fd = conn.fileno()
    pending = memoryview(_FRAME.pack(len(data)) + data)
    while pending:
        pending = pending[os.write(fd, pending):]


def _worker_main(conn, niceness: int = PLANNER_NICENESS) -> None:
    """A planner worker: ``(request, samples_json)`` over its own pipe, one at a time, until None or the
    pipe closes; each answered with one :func:`_pack_result` or :func:`_pack_error` message."""
    _init_worker(niceness)
    try:
        conn.send_bytes(_WARM)
    except OSError:
        return
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        request, samples_json = message
        try:
            reply = _pack_result(plan_request(request, samples_json))
        except Exception as exc:  # noqa: BLE001 - every error goes back to the caller, who raises it
            reply = _pack_error(exc)
        try:
            send_whole(conn, reply)
        except OSError:  # the gateway is gone or gave up on this worker
            return


def usable_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1


class _Worker:
    """One spawned planner process at ``niceness`` and the parent's end of its pipe."""

    def __init__(self, ctx, niceness: int):
        self.niceness = niceness
        self.warm = False  # its warm-up message read
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child, niceness), name="vsgate-planner",
                                   daemon=True)
        self.process.start()
        child.close()

    def wait_warm(self, deadline: float) -> bool:
        """Read the worker's warm-up message if it has not been read, waiting until ``deadline`` (monotonic s);
        True once warm. Raises EOFError/OSError if the worker died. Only by the thread using this worker."""
        while not self.warm:
            if not self.conn.poll(max(0.0, deadline - time.monotonic())):
                return False
            self.warm = self.conn.recv_bytes() == _WARM
        return True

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
    """Plans requests in ``processes`` spawned worker processes at :data:`PLANNER_NICENESS` (0: in the calling
    thread), plus the express worker at full priority when ``express`` (default: 2 or more usable CPUs).

    Each worker has its own pipe: the calling thread sends the request and receives the result itself, with
    no executor threads or queues in between. A request waits for an idle worker; it gets the express worker
    only if no other plan is running and no other request is waiting then. ``timeout`` (s) covers the wait
    and the planning. A worker that overruns the timeout is killed and replaced, so it cannot hold up the
    next requests.
    """

    def __init__(self, processes: int = 1, timeout: float = 60.0, express: bool | None = None):
        self.processes = processes
        self.timeout = timeout
        self.express = processes > 0 and (usable_cpus() >= 2 if express is None else express)
        self._ctx = multiprocessing.get_context("spawn")
        self._cond = threading.Condition()
        # last in, first out: a lone request goes to the worker that planned last, whose caches are warm (a FIFO
        # would rotate through the workers and hand each request to the one idle longest)
        self._idle: list[_Worker] = []
        self._express_idle: _Worker | None = None
        self._running = 0  # workers planning
        self._waiting = 0  # requests waiting for a worker: while any do, the load is on and express is off
        self._workers: list[_Worker] = []
        self._closed = False
        for _ in range(processes):  # spawned (and warming) now, not on the first requests
            self._add(PLANNER_NICENESS)
        if self.express:
            self._add(0)

    def _add(self, niceness: int) -> None:
        worker = _Worker(self._ctx, niceness)
        with self._cond:
            self._workers.append(worker)
            self._put_idle(worker)

    def _put_idle(self, worker: _Worker) -> None:
        if worker.niceness == 0:
            self._express_idle = worker
        else:
            self._idle.append(worker)
        # one waiter, not all: under load up to a lane's worth of threads wait here, and waking them all for
        # one worker is a round of GIL hand-offs in the servo process per plan (servo-cycle lateness)
        self._cond.notify()

    def _take(self, deadline: float) -> _Worker:
        """An idle worker for one request: the express one if no plan is running and no other request waits,
        else a niced one."""
        with self._cond:
            while True:
                if self._closed:
                    raise VsgateError("planner is shut down")
                if self._running == 0 and self._waiting == 0 and self._express_idle is not None:
                    worker, self._express_idle = self._express_idle, None
                elif self._idle:
                    worker = self._idle.pop()
                else:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise PlanTimeout(f"no planner process became free within {self.timeout:g} s")
                    self._waiting += 1
                    try:
                        self._cond.wait(remaining)
                    finally:
                        self._waiting -= 1
                    continue
                self._running += 1
                if self._idle:  # more than one became free: pass the word on to the next waiter
                    self._cond.notify()
                return worker

    def _give_back(self, worker: _Worker) -> None:
        with self._cond:
            self._running -= 1
            if worker in self._workers:
                self._put_idle(worker)

    def _replace(self, worker: _Worker) -> None:
        with self._cond:
            self._running -= 1
            if worker in self._workers:
                self._workers.remove(worker)
            closed = self._closed
        worker.stop(wait=False)
        if not closed:
            self._add(worker.niceness)

    def worker_pids(self) -> list[int]:
        """Process ids of the live planner workers, the express one included (diagnostics, tests)."""
        with self._cond:
            return [w.process.pid for w in self._workers if w.process.is_alive()]

    def plan(self, request: dict, *, samples_json: bool = False) -> PlanResult:
        """Plan ``request``; ``samples_json``: the result also carries the samples encoded for a reply."""
        if self.processes == 0:
            return plan_request(request, samples_json)
        return self._call(request, samples_json)

    def _call(self, request: dict, samples_json: bool) -> PlanResult:
        deadline = time.monotonic() + self.timeout
        worker = self._take(deadline)
        try:
            worker.conn.send((request, samples_json))
            if not worker.wait_warm(deadline) or not worker.conn.poll(max(0.0, deadline - time.monotonic())):
                self._replace(worker)
                raise PlanTimeout(f"planning took longer than {self.timeout:g} s")
            message = worker.conn.recv_bytes()
        except (EOFError, OSError):
            self._replace(worker)
            raise VsgateError("the planner process died while planning this request (request not executed)") from None
        self._give_back(worker)
        if message[:1] == _ERROR:
            raise pickle.loads(message[1:])
        return _unpack_result(message)

    def wait_warm(self, timeout: float = 60.0) -> bool:
        """Wait up to ``timeout`` (s) until every idle worker has finished its warm-up; True if all did (a busy
        worker is warm once it answers). Requests wait meanwhile. A warming worker takes a CPU for about a
        second: benchmarks wait for this before timing anything."""
        deadline = time.monotonic() + timeout
        with self._cond:
            held = [w for w in self._workers if w is self._express_idle or w in self._idle]
            self._idle = [w for w in self._idle if w not in held]
            self._express_idle = None
            self._running += len(held)
        warm = True
        for worker in held:
            try:
                warm = worker.wait_warm(deadline) and warm
            except (EOFError, OSError):
                self._replace(worker)
                warm = False
                continue
            self._give_back(worker)
        return warm

    def close(self) -> None:
        with self._cond:
            self._closed, workers, self._workers = True, self._workers, []
            self._cond.notify_all()
        for worker in workers:
            worker.stop(wait=True)
