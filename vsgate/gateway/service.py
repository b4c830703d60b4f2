"""The gateway: plan / execute / stop queryables, state and events publishers, liveliness.

Key expressions (ROBOT = profile name or ``--name``), all bodies JSON:

- ``vsgate/ROBOT/plan`` (queryable): a ``vsgate plan`` request (``profile`` defaults to the
  gateway's; naming another profile is refused) plus the gateway-only field
  ``"return_samples": true``. Reply ``{"plan_id", "duration", "summary", "report"[, "samples"]}``, whose
  body the planner process encoded (the gateway adds the plan id and forwards the bytes).
- ``vsgate/ROBOT/execute`` (queryable): ``{"plan_id": ...}`` or ``{"request": {...}}``, optional
  ``"approach": true``. Reply ``{"accepted": true, "execution_id", "plan_id", "duration", "approach"}``
  or an error: ``refused`` (drives not enabled, fault, another motion running, far from the path
  start: the error carries ``"approach_available": true`` and the distance), ``unknown_plan``, ...
- ``vsgate/ROBOT/stop`` (queryable): quick stop; the reply comes when every drive reports it
  (``{"stopped": true, "was_running": ...}``). Stop while idle is a no-op that says so.
- ``vsgate/ROBOT/enable`` (queryable): after start (drives configured, not enabled), a stop or a fault: fault
  reset + enable every drive, holding its actual position (refused while a motion runs).
- ``vsgate/ROBOT/state`` (publisher, ~50 Hz, congestion control DROP): feedback ``q`` (rad), drive states,
  running execution's progress, the servo loop's state (``loop``), the cause of the last fault
  (``cause``: node, kind, message; kept until ``enable``), the drives whose feedback is missing
  (``silent_nodes``), ``status`` (``not_enabled`` after the safe start, ``enabled``, ``moving``, ``fault``,
  ``rebooted``, ...) with ``status_message``, and ``rebooted_nodes`` (being configured again).
- ``vsgate/ROBOT/events`` (publisher, reliable, BLOCK): ``started``, ``finished`` (with ``statistics``),
  ``stopped``, ``fault`` (``node``, ``code``, ``kind``; at detection), ``result`` (a faulted execution's
  statistics, once its stop is confirmed), ``bus_lost``, ``bus_restored``, ``drive_rebooted``,
  ``drive_reconfigured``, ``drive_reconfigure_failed`` (``node``, ``joint``).
- liveliness token ``vsgate/ROBOT/alive``.

Threading: Zenoh callbacks only size-check a query and hand it to a bounded
:class:`~vsgate.gateway.lanes.WorkerPool` (plan lane, execute lane, stop
lane, so a queue of plans never delays a stop); a plan query's callback also
writes its payload to an idle planner process, if there is one
(:mod:`vsgate.gateway.planning.plan_queries`), so the lane thread only collects the result. A full lane is answered
``busy`` at once. Every query is answered (reply or ``reply_err`` with
``{code, message}``) and then dropped, so no client waits for a timeout.
Planning runs in spawned processes (:mod:`vsgate.gateway.planning.planner_pool`) so it does
not take the GIL from the servo thread. Motion events from the servo loop go
through a queue to a publisher thread: a congested Zenoh link never blocks the
servo loop. An execution belongs to the gateway, not to the client that asked
for it: if that client disappears the trajectory (validated before it started)
runs to its end, and its result is published on ``events``.
"""
from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import zenoh

from vsgate.errors import RequestError, SafetyError, VsgateError
from vsgate.gateway.config import ZenohConfigError
from vsgate.gateway.control import ControlHandlers
from vsgate.gateway.motion_control.path_control import Leg, PathControl
from vsgate.gateway.motion_control.motion import MotionController, MotionSnapshot
from vsgate.gateway.planning.plan_queries import PlanHandlers, PlanRecord
from vsgate.gateway.planning.planner_pool import Planner, PlanResult
from vsgate.gateway.protocol import (MAX_PAYLOAD_BYTES, Busy, GatewayClosing, Keys, UnknownPlan, check_payload_size,
                                     pop_bool, query_json, reply_error, reply_ok, to_json_bytes)
from vsgate.gateway.control import wants_path_stop
from vsgate.gateway.cpus import ProcessPin, split_cpus
from vsgate.gateway.priority import ProcessPriority
from vsgate.gateway.store import LruStore, new_id
from vsgate.profile import Profile

log = logging.getLogger(__name__)


class FarFromStart(SafetyError):
    """The path starts away from where the arm is; an approach move is offered."""

    def __init__(self, message: str, distance: float, joint: int):
        super().__init__(message)
        self.distance = distance
        self.joint = joint

    def to_dict(self) -> dict:
        return {**super().to_dict(), "approach_available": True, "distance": self.distance, "joint": self.joint}


@dataclass
class GatewayOptions:
    """Tuning of one gateway. Periods and timeouts in s, sizes in entries/bytes."""

    robot: str
    plan_workers: int = 2
    plan_queue: int = 16
    plan_processes: int = 1
    plan_timeout: float = 60.0
    control_queue: int = 4
    max_payload: int = MAX_PAYLOAD_BYTES
    plan_store: int = 64
    state_period: float = 0.02
    stop_timeout: float = 2.0
    #: with 2 or more usable CPUs, this process on one and the express planner on the others
    #: (:mod:`vsgate.gateway.cpus`; ``vsgate serve`` sets it); the process's threads get their mask back on close
    cpu_split: bool = False


@dataclass
class ExecutionRecord:
    execution_id: str
    plan_id: str | None
    duration: float
    approach_duration: float


class Gateway(ControlHandlers, PlanHandlers):
    """One arm's gateway. Use as a context manager, or :meth:`start` / :meth:`close`.

    motion: the drive side (``None``: plan-only gateway; execute answers ``refused``).
    clock / sleep: injectable for the state publisher loop (monotonic seconds).
    """

    def __init__(self, zenoh_config: zenoh.Config, profile: Profile, motion: MotionController | None,
                 options: GatewayOptions, *, planner: Planner | None = None,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        self.profile = profile
        self.motion = motion
        self.options = options
        self.keys = Keys(options.robot)
        self._zenoh_config = zenoh_config
        split = split_cpus() if options.cpu_split else None
        self._pin: ProcessPin | None = None  # set last: nothing is pinned if construction fails
        self._planner = planner if planner is not None else \
            Planner(options.plan_processes, options.plan_timeout, cpus=split)
        self._clock = clock
        self._sleep = sleep
        self.plans: LruStore[PlanRecord] = LruStore(options.plan_store)
        self._execution: ExecutionRecord | None = None
        #: counts stop queries; an execute prepared across a stop is not started
        self._stop_generation = 0
        self._exec_lock = threading.Lock()
        self._events: queue.Queue[dict | None] = queue.Queue(maxsize=10_000)
        self._closing = threading.Event()
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._pools = {}
        self.counters = {"queries": 0, "busy": 0, "errors": 0}
        self._counter_lock = threading.Lock()
        #: stop along the path, override, resume (only over the servo loop's drive side)
        self.path = PathControl(profile, motion, processes=1,  # stops computed off this process's GIL, always
                                stop_timeout=max(10.0, options.stop_timeout),
                                cpus=None if split is None else split.planners) \
            if motion is not None and hasattr(motion, "loop") else None
        # last: the helper processes above were started from threads not yet pinned, and a failure above
        # leaves this process as it was
        self._pin = ProcessPin(split.gateway) if split is not None else None
        self._priority: ProcessPriority | None = None  # at the end of start()

    def _unpin(self) -> None:
        if self._priority is not None:
            self._priority.restore()
        if self._pin is not None:
            self._pin.restore()

    @property
    def cpu_pin(self) -> ProcessPin | None:
        """The CPU pin of this process while the gateway runs with ``cpu_split`` (None without)."""
        return self._pin

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "Gateway":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        from vsgate.gateway.lanes import WorkerPool

        o = self.options
        self._pools = {
            "plan": WorkerPool(f"{o.robot}-plan", o.plan_workers, o.plan_queue),
            "execute": WorkerPool(f"{o.robot}-execute", 1, o.control_queue),
            "stop": WorkerPool(f"{o.robot}-stop", 1, o.control_queue),
        }
        if self.motion is not None:
            self.motion.set_event_sink(self._on_motion_event)
        try:
            self._session = s = zenoh.open(self._zenoh_config)
        except zenoh.ZError as exc:
            for pool in self._pools.values():
                pool.close()
            raise ZenohConfigError(f"gateway {o.robot}: cannot open the Zenoh session: {exc} "
                                   "(is the listen port already in use?)") from None
        self._state_pub = s.declare_publisher(self.keys.state, encoding=zenoh.Encoding.APPLICATION_JSON,
                                              congestion_control=zenoh.CongestionControl.DROP,
                                              reliability=zenoh.Reliability.BEST_EFFORT)
        self._events_pub = s.declare_publisher(self.keys.events, encoding=zenoh.Encoding.APPLICATION_JSON,
                                               congestion_control=zenoh.CongestionControl.BLOCK,
                                               reliability=zenoh.Reliability.RELIABLE)
        self._entities += [self._state_pub, self._events_pub]
        for key, lane, handler in ((self.keys.plan, "plan", self._handle_plan),
                                   (self.keys.execute, "execute", self._handle_execute),
                                   (self.keys.stop, "stop", self._handle_stop),
                                   (self.keys.enable, "execute", self._handle_enable),
                                   (self.keys.resume, "execute", self._handle_resume),
                                   (self.keys.override, "stop", self._handle_override)):
            self._entities.append(s.declare_queryable(key, self._dispatcher(lane, key, handler)))
        for name, target in (("state", self._state_loop), ("events", self._events_loop)):
            t = threading.Thread(target=target, name=f"{o.robot}-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        self._token = s.liveliness().declare_token(self.keys.alive)
        if self._pin is not None:
            # on its one CPU, nothing at normal priority preempts a gateway thread holding the GIL the servo loop
            # waits for; the caller's thread stays as it is (vsgate.gateway.priority)
            self._priority = ProcessPriority(exclude=frozenset({threading.get_native_id()}))
            log.info("%s", self._priority.note)
        log.info("gateway %s serving on %s/*", o.robot, self.keys.prefix)

    def close(self) -> None:
        """Safe stop of any motion, then undeclare everything and close the Zenoh session; the planners and the
        CPU pin go last, whatever failed before them."""
        if self._closing.is_set():
            return
        self._closing.set()
        try:
            self._close_serving()
        finally:
            try:
                self._planner.close()
            finally:
                self._unpin()

    def _close_serving(self) -> None:
        if self.motion is not None:
            try:
                self.motion.close()
            except Exception:  # noqa: BLE001 - keep closing the rest
                log.exception("closing the drive side failed")
        for pool in self._pools.values():
            pool.close()
        if self.path is not None:
            self.path.close()
        self._events.put(None)
        for t in self._threads:
            t.join(5.0)
        if self._session is not None:
            try:
                self._token.undeclare()
            except Exception:  # noqa: BLE001
                pass
            for e in reversed(self._entities):
                try:
                    e.undeclare()
                except Exception:  # noqa: BLE001
                    pass
            self._session.close()
            self._session = None

    def wait_planners_warm(self, timeout: float = 60.0) -> bool:
        """Wait up to ``timeout`` (s) for the planner processes (and the re-timing process, if any) to finish
        warming up; True if the planners did."""
        warm = self._planner.wait_warm(timeout)
        if self.path is not None:
            self.path.retimers.ping()
        return warm

    @property
    def lanes(self) -> dict:
        """The worker lanes by name (``plan``, ``execute``, ``stop``), for diagnostics."""
        return dict(self._pools)

    def wait_closed(self, timeout: float | None = None) -> bool:
        return self._closing.wait(timeout)

    # ------------------------------------------------------------------ query plumbing
    def _count(self, key: str) -> None:
        with self._counter_lock:
            self.counters[key] += 1

    def _dispatcher(self, lane: str, key: str, handler: Callable[[zenoh.Query], dict | bytes]):
        """The Zenoh callback for one queryable: never blocks, always leads to exactly one answer + drop."""
        reply_key = zenoh.KeyExpr(key)  # parsed once, not on every reply

        def job(query: zenoh.Query, handler: Callable[[zenoh.Query], dict | bytes]) -> None:
            try:
                body = handler(query)
                reply_ok(query, reply_key, body)
            except Exception as exc:  # noqa: BLE001 - every failure becomes a reply_err
                if not isinstance(exc, VsgateError):
                    log.exception("%s: unexpected error", key)
                self._count("errors")
                _safe(lambda: reply_error(query, exc))
            finally:
                _safe(query.drop)

        is_plan, is_stop = key == self.keys.plan, key == self.keys.stop

        def callback(query: zenoh.Query) -> None:
            try:
                if self._closing.is_set():
                    raise GatewayClosing(f"gateway {self.options.robot} is shutting down")
                if is_stop and not wants_path_stop(query):
                    self._request_stop_now()  # before anything can fail or queue: the arm stops even if busy
                elif is_stop and self.path is not None:  # the loop hands it over at its next cycle, from its table
                    _safe(self.path.request_stop)
                # a plan for an idle worker is written to it first thing (its size checked on the way): the
                # worker's wake-up is on the reply's path, the lane thread's overlaps the planning
                direct = self._dispatch_plan(query) if is_plan else None
                if direct is None:
                    check_payload_size(query, self.options.max_payload)
                run = handler if direct is None else direct.handle
                if not self._pools[lane].submit(lambda: job(query, run)):
                    if direct is not None:
                        direct.abandon()
                    self._count("busy")
                    raise Busy(f"gateway {self.options.robot} is busy ({lane} queue full); retry later")
            except Exception as exc:  # noqa: BLE001
                _safe(lambda: reply_error(query, exc))
                _safe(query.drop)
            finally:
                self._count("queries")

        return callback

    # ------------------------------------------------------------------ execute
    def _handle_execute(self, query: zenoh.Query) -> dict:
        with self._exec_lock:
            stops_seen = self._stop_generation
        body = query_json(query, limit=self.options.max_payload)
        approach = pop_bool(body, "approach")
        unknown = set(body) - {"plan_id", "request"}
        if unknown:
            raise RequestError(f"execute: unknown field(s) {sorted(unknown)}; send plan_id or request")
        if ("plan_id" in body) == ("request" in body):
            raise RequestError("execute: send exactly one of plan_id or request")
        record = None
        if "plan_id" in body:
            plan_id = body["plan_id"]
            if not isinstance(plan_id, str):
                raise RequestError(f"plan_id must be a string, got {plan_id!r}")
            record = self.plans.get(plan_id)
            if record is None:
                raise UnknownPlan(f"unknown plan_id {plan_id!r} (never planned here, or evicted from the "
                                  f"{self.options.plan_store} most recent plans)")
        if self.motion is None:
            raise SafetyError(f"gateway {self.options.robot} has no drives attached")
        self._check_ready(self.motion.snapshot())  # refuse early, before spending time planning
        if record is None:
            record = self._plan(self._checked_request(body["request"]))
        return self._start(record, approach, stops_seen)

    def _check_ready(self, snap: MotionSnapshot) -> None:
        if snap.fault:
            raise SafetyError(f"drives in fault: {snap.fault}; clear the cause, then send enable "
                              f"({self.keys.enable}) to reset the fault")
        with self._exec_lock:
            running = self._execution
        if running is not None or snap.execution is not None:
            rid = running.execution_id if running else snap.execution.execution_id
            raise SafetyError(f"another motion is running (execution {rid}); stop it or wait for it to finish")
        if not snap.enabled:
            states = ", ".join(f"node {d.node_id}: {d.state}" for d in snap.drives) or "no drive seen"
            raise SafetyError(f"drives not enabled ({states}); send enable ({self.keys.enable}) first")
        if snap.q is None:
            raise SafetyError("no position feedback from the drives yet")

    def _start(self, record: PlanRecord, approach: bool, stops_seen: int | None = None) -> dict:
        snap = self.motion.snapshot()
        self._check_ready(snap)
        samples = record.result.servo_samples
        if samples is None:
            err = record.result.servo_error or {}
            raise SafetyError(f"plan {record.plan_id} cannot run at the drives' servo period "
                              f"{self.profile.servo_period:g} s: {err.get('message', 'resampling failed')}")
        q_start = np.asarray(samples.q[0], dtype=float)
        q_actual = np.asarray(snap.q, dtype=float)
        diff = np.abs(q_start - q_actual)
        joint = int(np.argmax(diff))
        tol = self.profile.streaming.start_tolerance
        approach_info = None
        legs = [Leg(record.request, samples)]
        if diff[joint] > tol:
            if not approach:
                raise FarFromStart(
                    f"first setpoint is {diff[joint]:.4g} rad from the actual position at joint {joint} "
                    f"({self.profile.joint_names[joint]}), tolerance {tol:g} rad; resend with \"approach\": true "
                    "for a time-optimal approach move", float(diff[joint]), joint)
            approach_request, approach_result = self._plan_approach(record.request, q_actual, q_start)
            if approach_result.servo_samples is None:
                raise SafetyError(f"approach move cannot run at the servo period: {approach_result.servo_error}")
            legs.insert(0, Leg(approach_request, approach_result.servo_samples))
            samples = approach_result.servo_samples.then(samples)
            approach_info = {"duration": approach_result.duration, "distance": float(diff[joint])}
        reply = self._launch(record.plan_id, samples, legs, approach_info["duration"] if approach_info else 0.0,
                             stops_seen, factor=float(record.request.get("override", 1.0)))
        return {**reply, "approach": approach_info}

    def _launch(self, plan_id: str | None, samples, legs: list[Leg], approach_duration: float = 0.0,
                stops_seen: int | None = None, factor: float = 1.0) -> dict:
        """Hand ``samples`` (the legs end to end) to the drive side as a new execution."""
        execution = ExecutionRecord(new_id("exec"), plan_id, samples.duration, approach_duration)
        if self.path is not None:  # the re-timing data and the first stops along the path, before the loop has it
            self.path.stage(execution.execution_id, legs, factor, samples)
        with self._exec_lock:
            if stops_seen is not None and self._stop_generation != stops_seen:
                raise SafetyError("a stop was requested while this execute was being prepared; not started")
            if self._execution is not None:
                raise SafetyError(f"another motion is running (execution {self._execution.execution_id})")
            self._execution = execution
        try:
            self.motion.start(execution.execution_id, samples)
        except BaseException:
            with self._exec_lock:
                self._execution = None
            raise
        if self.path is not None:
            self.path.begin(execution.execution_id, legs, factor)
        return {"accepted": True, "execution_id": execution.execution_id, "plan_id": plan_id,
                "duration": execution.duration}

    def _plan_approach(self, request: dict, q_actual: np.ndarray, q_start: np.ndarray) -> tuple[dict, PlanResult]:
        approach_request = {"profile": self.profile.name,
                            "path": {"kind": "joint", "waypoints": [q_actual.tolist(), q_start.tolist()]}}
        for key in ("limits", "servo_period", "grid", "override"):
            if key in request:
                approach_request[key] = request[key]
        return approach_request, self._planner.plan(approach_request)

    # ------------------------------------------------------------------ events and state
    def _on_motion_event(self, event: dict) -> None:
        """Called by the drive side (any thread); never blocks."""
        if event.get("event") in ("finished", "stopped", "fault"):
            with self._exec_lock:
                cur = self._execution
                if cur is not None and event.get("execution_id") in (None, cur.execution_id):
                    self._execution = None
        if self.path is not None:
            self.path.on_event(event)
        try:
            self._events.put_nowait({"robot": self.options.robot, **event})
        except queue.Full:
            log.error("events queue full; dropping %s", event.get("event"))

    def _events_loop(self) -> None:
        while True:
            event = self._events.get()
            if event is None:
                return
            try:
                self._events_pub.put(to_json_bytes(event))
            except Exception:  # noqa: BLE001
                log.exception("publishing event failed")

    def state_message(self) -> dict:
        """The body published on ``state``: q (rad), drive states, execution progress."""
        msg: dict[str, Any] = {"robot": self.options.robot, "t": self._clock()}
        if self.motion is None:
            return {**msg, "q": None, "drives": [], "enabled": False, "fault": None, "execution": None,
                    "loop": None, "cause": None, "silent_nodes": [], "override": None, "resumable": None,
                    "status": "no_drives", "status_message": "plan-only gateway: no drives attached"}
        snap = self.motion.snapshot()
        x = snap.extra
        msg.update(q=None if snap.q is None else [float(v) for v in snap.q],
                   drives=[dataclasses.asdict(d) for d in snap.drives],
                   enabled=snap.enabled, fault=snap.fault, execution=None,
                   loop=x.get("loop"), cause=x.get("cause"), silent_nodes=x.get("silent_nodes", []),
                   status=x.get("status"), status_message=x.get("status_message"),
                   rebooted_nodes=x.get("rebooted_nodes", []), servo=x.get("servo"),
                   **(self.path.status() if self.path is not None else {"override": None, "resumable": None}))
        if snap.execution is not None:
            e = snap.execution
            msg["execution"] = {"execution_id": e.execution_id, "elapsed": e.elapsed, "duration": e.duration,
                                "progress": e.fraction, "cycles": e.cycles}
        return msg

    def _state_loop(self) -> None:
        period = self.options.state_period
        next_t = self._clock()
        while not self._closing.is_set():
            try:
                self._state_pub.put(to_json_bytes(self.state_message()))
            except Exception:  # noqa: BLE001
                log.exception("publishing state failed")
            if self._priority is not None:
                self._priority.sweep_due(next_t)
            next_t += period
            now = self._clock()
            if next_t <= now:  # late (machine stall): re-anchor, never catch up in a burst
                next_t = now + period
            self._sleep(next_t - now)


def _safe(fn: Callable[[], Any]) -> None:
    try:
        fn()
    except Exception:  # noqa: BLE001 - the query may already be finalized
        log.debug("ignored error while answering a query", exc_info=True)
