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

A plan query's body goes to a worker as the bytes Zenoh delivered (:meth:`Planner.plan_payload`,
:meth:`Planner.dispatch`): the worker decodes and checks it, so the servo process does no JSON work for a
plan. A worker answers with two binary messages: a small header with the reply body (duration, summary,
report) encoded as JSON once, in the worker, so the gateway forwards the bytes; then the sample arrays as
raw float64 (:meth:`SampledTrajectory.to_bytes`): no pickling of arrays, no JSON encoding in the servo
process. The reply goes out as soon as the first message (header and body) is read; the arrays follow in a
second message, which stays in the pipe until someone needs them (an execute, :class:`PendingSamples`) or the
next request to that worker is collected, while the worker plans it. The messages are in
:mod:`vsgate.gateway.planning.plan_wire`.
"""
from __future__ import annotations

import collections
import multiprocessing
import os
import threading
import time

from vsgate.errors import VsgateError
from vsgate.gateway.cpus import CpuSplit, pin_child, pin_this_process, usable_cpus
from vsgate.gateway.priority import fifo_allowed, normal_scheduling
from vsgate.gateway.jsonbytes import MAX_PAYLOAD_BYTES
from vsgate.gateway.planning.plan_wire import (QUIT, WARM, PendingSamples, PlanResult, PlanTimeout, answer,  # noqa: F401
                                      is_error, is_head, pack_dict_request, pack_payload_request, parse_plan_payload,
                                      plan_request, send_whole, unpack_head)


def retime_request(request: dict):
    """Plan ``request`` again and return what re-timing its motion needs
    (:class:`vsgate.planner.retiming.retime_data.RetimeData`, None for a jerk-limited plan) with the plan's servo samples,
    by whose q the gateway checks that it is the plan it executes (planning is deterministic)."""
    import vsgate
    from vsgate.planner.retiming.retime_data import RetimeData

    plan = vsgate.plan(request)
    samples = plan.sample(plan.profile.servo_period)
    data = RetimeData.from_plan(plan)
    if data is not None and abs(data.period - samples.period) > 1e-12:
        data = None  # planned at another servo period than the drives'; re-timing works at the plan's own
    return data, samples


#: largest plan payload (bytes) :meth:`Planner.dispatch` writes to a worker from a Zenoh callback: far under
#: a Unix socket's send buffer (about 200 kB on Linux), so the write never blocks that thread
DISPATCH_MAX_BYTES = 32 * 1024

#: the error of a request whose planner process died before answering it
DIED_PLANNING = "the planner process died while planning this request (request not executed)"

#: niceness added to planner worker processes: planning is background work next to the servo thread
PLANNER_NICENESS = 10


def _init_worker(niceness: int = PLANNER_NICENESS, cpus: frozenset[int] | None = None,
                 warm_niceness: int = PLANNER_NICENESS) -> None:
    """Worker process setup: die with the gateway; lower priority by ``niceness`` (0 for the express
    worker); ignore SIGINT (a Ctrl-C in the terminal reaches the whole process group; the gateway process
    decides when its planners stop); warm the planner. The express worker warms up in a thread of its own
    at ``warm_niceness`` (Linux nices threads one by one): :data:`PLANNER_NICENESS` where the gateway's
    threads cannot be real-time, because a warm-up at full priority takes a CPU for about a second while the
    gateway starts its drives (simulated drives in the gateway's process missed heartbeats that way); 0 where
    they can (:mod:`vsgate.gateway.priority`), since a warm-up at niceness +10 on a loaded host took 45 s
    and the first plan request waited for it. ``cpus``: the CPUs to run on (None: as inherited; see
    :mod:`vsgate.gateway.cpus`), set first, so every thread started here inherits them."""
    import signal

    pin_this_process(cpus)
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if niceness:
        _lower_priority(niceness)
        _warm_up()
        return
    warm = threading.Thread(target=lambda: (_lower_priority(warm_niceness), _warm_up()),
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


def _worker_main(conn, niceness: int = PLANNER_NICENESS, cpus: frozenset[int] | None = None,
                 warm_niceness: int = PLANNER_NICENESS) -> None:
    """A planner worker: requests (:mod:`vsgate.gateway.planning.plan_wire` messages) over its own pipe, one at a
    time, until :data:`~vsgate.gateway.planning.plan_wire.QUIT` or the pipe closes; each answered with an error or a
    result's two messages."""
    _init_worker(niceness, cpus, warm_niceness)
    try:
        conn.send_bytes(WARM)
    except OSError:
        return
    while True:
        try:
            message = conn.recv_bytes()
        except (EOFError, OSError):
            return
        if message == QUIT:
            return
        try:
            for part in answer(message):  # the reply's part first, the arrays packed after it is written
                send_whole(conn, part)
        except OSError:  # the gateway is gone or gave up on this worker
            return


class _Worker:
    """One spawned planner process at ``niceness`` and the parent's end of its pipe."""

    def __init__(self, ctx, niceness: int, cpus: frozenset[int] | None = None):
        self.niceness = niceness
        self.warm = False  # its warm-up message read
        # results whose arrays are still in the pipe, oldest first, and the lock of whoever reads them
        self.unread: collections.deque[PendingSamples] = collections.deque()
        self.reads = threading.Lock()
        self.conn, child = ctx.Pipe()
        warm = 0 if niceness == 0 and fifo_allowed() else PLANNER_NICENESS  # see _init_worker
        self.process = ctx.Process(target=_worker_main, args=(child, niceness, cpus, warm), name="vsgate-planner",
                                   daemon=True)
        with normal_scheduling():  # not the gateway threads' SCHED_FIFO (vsgate.gateway.priority)
            self.process.start()
        pin_child(self.process.pid, cpus)
        child.close()

    def wait_warm(self, deadline: float) -> bool:
        """Read the worker's warm-up message if it has not been read, waiting until ``deadline`` (monotonic s);
        True once warm. Raises EOFError/OSError if the worker died. Only by the thread using this worker."""
        while not self.warm:
            if not self.conn.poll(max(0.0, deadline - time.monotonic())):
                return False
            self.warm = self.conn.recv_bytes() == WARM
        return True

    def drain(self) -> None:
        """Read the arrays of every earlier result still in the pipe (they come right after their result, so
        this does not wait for a plan). Raises EOFError/OSError/PlanTimeout if the pipe broke."""
        with self.reads:
            while self.unread:
                self.unread[0].read_locked()

    def stop(self, wait: bool) -> None:
        try:  # never waits: a worker that reads nothing (hung, or writing to a full pipe) is killed instead
            os.set_blocking(self.conn.fileno(), False)
            self.conn.send_bytes(QUIT)
        except OSError:  # BlockingIOError included
            self.process.kill()
        with self.reads:  # arrays nobody read are lost with the worker; a reader gets the error
            for pending in self.unread:
                pending.error = VsgateError("the planner process stopped before its plan's samples were read")
            if self.unread:  # it may be blocked writing them, and would not read the QUIT
                self.process.kill()
            self.unread.clear()
        if wait:
            self.process.join(5.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(1.0)
        self.conn.close()


def _ready(worker: _Worker) -> bool:
    """True if ``worker`` has warmed up (its warm-up message read now, without waiting) and lives."""
    try:
        return worker.wait_warm(0.0)
    except (EOFError, OSError):  # died: left to a blocking request, which replaces it
        return False


class Dispatched:
    """A plan request written to a planner worker from a Zenoh callback (:meth:`Planner.dispatch`); a lane
    thread collects it with :meth:`result`. The callback's thread only writes one small message to the
    worker's pipe (at most :data:`DISPATCH_MAX_BYTES`, which the socket buffer takes without blocking), before
    it queues the collecting job: the worker's wake-up is on the reply's path, the lane thread's is not (it
    overlaps the planning)."""

    def __init__(self, planner: "Planner", worker: _Worker, message: bytes, deadline: float):
        self._planner, self._worker, self._deadline = planner, worker, deadline
        try:
            send_whole(worker.conn, message)
            self._failed = False
        except OSError:  # the worker died; result() says so
            self._failed = True

    def result(self) -> PlanResult:
        """The plan (raises its planner error, :class:`PlanTimeout`, or a VsgateError if the worker died)."""
        if self._failed:
            self._planner._replace(self._worker)
            raise VsgateError(DIED_PLANNING)
        return self._planner._collect(self._worker, self._deadline)

    def abandon(self) -> None:
        """Nobody will collect the result (the lane was full or closed): a thread of its own reads and drops
        it, and the worker goes back to the idle ones (rare: the callback dispatches only to an empty lane)."""
        def drain() -> None:
            try:
                self.result()
            except Exception:  # noqa: BLE001 - the query was answered busy; this plan is nobody's
                pass

        threading.Thread(target=drain, name="vsgate-planner-drain", daemon=True).start()


class Planner:
    """Plans requests in ``processes`` spawned worker processes at :data:`PLANNER_NICENESS` (0: in the calling
    thread), plus the express worker at full priority when ``express`` (default: with ``cpus``, or 2 or more
    usable CPUs).

    Each worker has its own pipe: the calling thread sends the request and receives the result itself, with
    no executor threads or queues in between (or a Zenoh callback sends it, :meth:`dispatch`, and a lane
    thread receives it). A request waits for an idle worker; it gets the express worker
    only if no other plan is running and no other request is waiting then. ``timeout`` (s) covers the wait
    and the planning. A worker that overruns the timeout is killed and replaced, so it cannot hold up the
    next requests. ``cpus``: where the express and the niced workers run (:mod:`vsgate.gateway.cpus`; None:
    wherever the scheduler puts them).
    """

    def __init__(self, processes: int = 1, timeout: float = 60.0, express: bool | None = None,
                 cpus: CpuSplit | None = None):
        self.processes = processes
        self.cpus = cpus
        self.timeout = timeout
        # with a CPU split the express worker has CPUs of its own, whatever this thread is pinned to now
        self.express = processes > 0 and ((cpus is not None or len(usable_cpus()) >= 2) if express is None
                                          else express)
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
        cpus = None if self.cpus is None else self.cpus.planners if niceness else self.cpus.express
        worker = _Worker(self._ctx, niceness, cpus)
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
        return self._call(pack_dict_request(request, samples_json))

    def plan_payload(self, payload: bytes, encoding: str | None, profile: str,
                     limit: int = MAX_PAYLOAD_BYTES) -> PlanResult:
        """Plan a plan query's body as it came (bytes, at most ``limit``) for the gateway of ``profile``:
        decoded and checked where it is planned (:func:`~vsgate.gateway.planning.plan_wire.parse_plan_payload`), so
        once, with the errors the gateway's own checks would give."""
        if self.processes == 0:
            return plan_request(*parse_plan_payload(payload, encoding, profile, limit))
        return self._call(pack_payload_request(payload, encoding, profile, limit))

    def dispatch(self, payload: bytes, encoding: str | None, profile: str,
                 limit: int = MAX_PAYLOAD_BYTES) -> "Dispatched | None":
        """Without blocking (for a Zenoh callback): ``payload`` (as :meth:`plan_payload`) written to a worker
        that is idle and warm now, as a :class:`Dispatched` whose result the caller has collected (or
        :meth:`Dispatched.abandon`); None if there is no such worker, a request waits for one, the payload
        is over :data:`DISPATCH_MAX_BYTES`, or planning is in-thread."""
        if self.processes == 0 or len(payload) > DISPATCH_MAX_BYTES:
            return None
        worker = self._take_now()
        if worker is None:
            return None
        return Dispatched(self, worker, pack_payload_request(payload, encoding, profile, limit),
                          time.monotonic() + self.timeout)

    def _take_now(self) -> _Worker | None:
        """The worker :meth:`_take` would give one request now, if it is idle and warm; else None."""
        with self._cond:
            if self._closed or self._waiting:
                return None
            if self._running == 0 and self._express_idle is not None:
                if not _ready(self._express_idle):
                    return None
                worker, self._express_idle = self._express_idle, None
            elif self._idle and _ready(self._idle[-1]):
                worker = self._idle.pop()
            else:
                return None
            self._running += 1
            return worker

    def _call(self, message: bytes) -> PlanResult:
        deadline = time.monotonic() + self.timeout
        worker = self._take(deadline)
        try:
            # the arrays of its last result first: a worker still writing a large one reads no request
            worker.drain()
            send_whole(worker.conn, message)
        except (EOFError, OSError, PlanTimeout):
            self._replace(worker)
            raise VsgateError(DIED_PLANNING) from None
        return self._collect(worker, deadline)

    def _collect(self, worker: _Worker, deadline: float) -> PlanResult:
        """The answer to the request sent to ``worker``, which goes back to the idle ones (or is replaced)."""
        try:
            worker.drain()  # the arrays of its last result, if nobody has read them: they come first in the pipe
            ready = worker.wait_warm(deadline) and worker.conn.poll(max(0.0, deadline - time.monotonic()))
            message = worker.conn.recv_bytes() if ready else None
        except (EOFError, OSError):
            self._replace(worker)
            raise VsgateError(DIED_PLANNING) from None
        except PlanTimeout:  # from drain: the worker stopped in the middle of its last answer
            self._replace(worker)
            raise PlanTimeout("the planner process stopped answering (request not executed)") from None
        if message is None:
            self._replace(worker)
            raise PlanTimeout(f"planning took longer than {self.timeout:g} s")
        if not (is_head(message) or is_error(message)):  # out of step with its answers: never trust it again
            self._replace(worker)
            raise VsgateError("the planner process answered out of turn and was replaced (request not executed)")
        pending = None
        if is_head(message):  # its arrays follow; read on demand, or before this worker's next result
            pending = PendingSamples(worker)
            with worker.reads:
                worker.unread.append(pending)
        self._give_back(worker)
        return unpack_head(message, pending)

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
