"""The gateway's drive side: a :class:`vsgate.streaming.session.DriveSession` (master + the always-on
:class:`vsgate.streaming.servo_loop.ServoLoop`) behind :class:`vsgate.gateway.motion_control.motion.MotionController`.

Feedback without blocking: the loop sends SYNC every period, moving or not, so positions and
statuswords always come from the drives' TPDO1 answers; :meth:`LoopMotion.snapshot` only reads
them (no SDO while the loop runs, so no SDO user here can stall the servo cycle).

Events (JSON dicts to the gateway's sink). Per execution: ``started``; then exactly one end event:
``finished`` (all samples sent, no fault; ``statistics``), ``stopped`` (stop requested, once every
drive confirmed or was given up on; ``statistics``) or ``fault`` (``node``, ``code``, ``kind``,
``message``), published in the cycle the fault is detected, before any slow clean-up; its
``result`` event (``statistics``, ``stopped_nodes``, ``unconfirmed_nodes``, ``recording``) follows
when the stop is confirmed. Without an execution: ``fault`` (no ``execution_id``) for a fault seen
while idle or stopped, ``bus_lost`` and ``bus_restored``; ``drive_rebooted``, ``drive_reconfigured`` and
``drive_reconfigure_failed`` (``node``, ``joint``, ``message``) for a drive that rebooted under the gateway
(:mod:`vsgate.gateway.motion_control.reboots`: it is configured again, then ``enable`` works). The cause of the first fault
stays in the state (``fault``, ``cause``: node, kind, message) until ``enable``.

Safe start: :func:`open_drive_side` boots and configures the drives and leaves them not enabled (switch on
disabled, the loop sending SYNC only) unless told ``enable=True``; the state's ``status`` says so
(``not_enabled``, :data:`NOT_ENABLED`), and ``enable`` is the explicit request.

A lost bus is reopened in the background (``reopen_interval`` s between tries) and reported;
``enable`` also reopens it (and restarts a servo loop that died) before enabling, so the gateway
always comes back to a state from which ``enable`` works once the cause is gone.
"""
from __future__ import annotations

import logging
import threading
from typing import Any

from drivers.cia402_monitor import DriveFault
from drivers.cia402_objects import NmtState, Statusword
from vsgate.errors import SafetyError, VsgateError
from vsgate.gateway.motion_control.motion import DriveStatus, EventSink, ExecutionProgress, MotionSnapshot
from vsgate.gateway.motion_control.reboots import RebootWatch, loop_quiet
from vsgate.gateway.motion_control.servo_view import servo_state
from vsgate.planner.samples import SampledTrajectory
from vsgate.profile import Profile
from vsgate.streaming.servo_loop import ENABLED_STATES, LoopState
from vsgate.streaming.session import DriveSession, RealTime
from vsgate.streaming.stats import ExecutionResult, StreamEvent

log = logging.getLogger(__name__)


def state_name(statusword: int | None) -> str:
    if statusword is None:
        return "unknown"
    st = Statusword.state(statusword)
    return "undefined" if st is None else st.name.lower()


def fault_body(cause: DriveFault) -> dict[str, Any]:
    return {"node": cause.node_id, "code": cause.code, "kind": cause.kind, "message": cause.message}


#: the state's ``status_message`` while the drives are booted and configured but not enabled
NOT_ENABLED = "drives configured, not enabled: send enable"


def drive_status(loop_state: LoopState, fault: str | None, rebooted: list[int]) -> tuple[str, str]:
    """(``status`` word, ``status_message``) of the state: ``bus_lost``, ``rebooted`` (nodes being configured
    again), ``moving``, ``stopping``, ``fault``, ``enabled`` (holding) or ``not_enabled``."""
    if loop_state in (LoopState.BUS_LOST, LoopState.CLOSED):
        return "bus_lost", "CAN bus lost or servo loop down: the gateway reopens it; send enable once it is back"
    if rebooted:
        nodes = ", ".join(str(n) for n in rebooted)
        return "rebooted", f"node(s) {nodes} rebooted: being configured again; then send enable"
    if loop_state is LoopState.MOVING:
        return "moving", "drives enabled, a motion is running"
    if loop_state in (LoopState.STOPPING, LoopState.DISABLING):
        return "stopping", "the drives are being stopped"
    if fault:
        return "fault", f"fault: {fault}; clear the cause, then send enable"
    if loop_state is LoopState.HOLDING:
        return "enabled", "drives enabled, holding their positions"
    return "not_enabled", NOT_ENABLED


class LoopMotion:
    """MotionController over an open :class:`DriveSession`, which it owns: :meth:`close` stops the motion,
    disables the drives and closes the session. ``recordings``: a
    :class:`vsgate.recording.writer.RecordingStore`; every execution is then recorded there (CAN log +
    sidecar), its path reported as ``"recording"``."""

    def __init__(self, session: DriveSession, *, recordings=None, bus_spec: str = "",
                 reopen_interval: float = 1.0):
        self.session = session
        self.profile: Profile = session.profile
        self.recordings = recordings
        self._bus_spec = bus_spec or session.bus_spec
        self.reopen_interval = reopen_interval
        self._sink: EventSink = lambda event: None
        self._lock = threading.RLock()
        self._run = None
        self._recorder = None
        self._execution_id: str | None = None
        self._planned_duration = 0.0
        # a stop that arrives while start() is still preparing must not be lost: stop() counts itself and
        # waits for the start to finish; start() stops the new run if a stop came meanwhile
        self._stop_requests = 0
        self._not_starting = threading.Event()
        self._not_starting.set()
        self._fault_published: str | None = None
        #: execution id -> s where a path stop brings it to rest (its end is then "stopped", mode "path")
        self._path_stops: dict[str, float] = {}
        self._closed = threading.Event()
        self._reopening = threading.Lock()
        #: held by every SDO user outside the servo loop: enable, and the reconfiguration of rebooted drives
        self._sdo_lock = threading.RLock()
        self._bind()
        self.reboots = RebootWatch(session, lambda event: self._sink(event), self._sdo_lock,
                                   lambda: loop_quiet(self.session.loop, self._run)).start()

    @property
    def loop(self):
        return self.session.loop

    @property
    def sim_arm(self):
        """The simulated arm when the drives are simulated in-process (``open_drive_side(sim_drives=True)``)."""
        return self.session.arm

    def _bind(self) -> None:
        self.loop.on_event = self._on_loop_event

    # ------------------------------------------------------------------ feedback
    def snapshot(self) -> MotionSnapshot:
        loop = self.loop
        statuswords = loop.statuswords()
        monitor = self.session.master.monitor
        silent = set(loop.silent_nodes())
        drives = [DriveStatus(node_id=n, state=self._drive_state(n, sw, n in silent), fault_code=monitor.emcys[n].code)
                  for n, sw in statuswords.items()]
        enabled = loop.state in ENABLED_STATES
        cause = loop.fault
        faults = [f"node {d.node_id}: {d.state}" for d in drives if d.state in ("fault", "fault_reaction_active")]
        fault = cause.message if cause is not None else ("; ".join(faults) if faults else None)
        with self._lock:
            exec_id = self._execution_id
        execution = None
        if exec_id is not None:
            p = loop.progress
            period = self.profile.servo_period
            if p.running:
                execution = ExecutionProgress(exec_id, elapsed=p.cycle * period, duration=p.total * period,
                                              cycles=p.cycle)
            else:  # accepted, not yet cycling: the previous run's counters must not show
                execution = ExecutionProgress(exec_id, elapsed=0.0, duration=self._planned_duration, cycles=0)
        rebooted = self.reboots.pending()
        status, message = drive_status(loop.state, fault, rebooted)
        extra = {"loop": loop.state.value, "cause": None if cause is None else fault_body(cause),
                 "silent_nodes": loop.silent_nodes(), "status": status, "status_message": message,
                 "rebooted_nodes": rebooted, "servo": servo_state(self.session)}
        return MotionSnapshot(q=loop.positions(), drives=drives, enabled=enabled, fault=fault, execution=execution,
                              extra=extra)

    def _drive_state(self, node: int, statusword: int | None, silent: bool) -> str:
        """The CiA 402 state of the last TPDO1, unless that is stale: a drive that no longer answers is
        ``no_answer``, one outside NMT operational (which sends no PDO) shows its NMT state."""
        if silent:
            return "no_answer"
        nmt = self.session.master.monitor.heartbeats[node].state
        if nmt is not None and nmt != NmtState.OPERATIONAL:
            try:
                return "nmt_" + NmtState(nmt).label.lower().replace("-", "_")
            except ValueError:  # a state byte outside CiA 301's four
                return f"nmt_0x{nmt:02X}"
        return state_name(statusword)

    # ------------------------------------------------------------------ motion
    @property
    def execution_id(self) -> str | None:
        """The execution streaming or starting now (None when idle)."""
        with self._lock:
            return self._execution_id

    @property
    def run(self):
        """The servo loop's handle of the execution streaming now (None before the first)."""
        return self._run

    def mark_path_stop(self, execution_id: str, s: float | None) -> None:
        """The running execution ends at rest along its path at ``s`` (None: it does not after all)."""
        with self._lock:
            if s is None:
                self._path_stops.pop(execution_id, None)
            else:
                self._path_stops[execution_id] = s

    def set_event_sink(self, sink: EventSink) -> None:
        self._sink = sink

    def start(self, execution_id: str, traj: SampledTrajectory) -> None:
        with self._lock:
            if self._execution_id is not None:
                raise SafetyError(f"another motion is running (execution {self._execution_id})")
            self._execution_id = execution_id
            self._planned_duration = traj.duration
            self._not_starting.clear()
            stops_before = self._stop_requests
        try:
            self._start_run(execution_id, traj)
        finally:
            with self._lock:
                stopped_meanwhile = self._stop_requests != stops_before
                self._not_starting.set()
        if stopped_meanwhile and self._run is not None:
            self._run.stop("stop requested while the motion was starting")

    def _start_run(self, execution_id: str, traj: SampledTrajectory) -> None:
        rec = None
        loop = self.loop
        try:
            if self.recordings is not None:
                rec = self.recordings.new(self.profile, n_samples=traj.n_samples, settle_cycles=loop.settle_cycles,
                                          label=execution_id, bus=self._bus_spec)
            arm = self.session.arm
            with self._lock:
                self._recorder, self._fault_published = rec, None
                # the simulated drives' lag counted from here: a result says whether they kept real time
                self._lag_start = arm.lag_report() if arm is not None else None
                loop.recorder = rec
                try:
                    self._run = loop.submit(traj)
                finally:
                    loop.recorder = None
        except BaseException as exc:
            if rec is not None:
                rec.finish({"completed": False, "refused": str(exc)})
            with self._lock:
                self._recorder = None
                self._execution_id = None
            raise

    def _on_loop_event(self, event: StreamEvent) -> None:
        """Loop thread: translate to the gateway's events (never blocks: the sink only queues)."""
        with self._lock:
            exec_id = self._execution_id
        if event.kind == "started":
            self._sink({"event": "started", "execution_id": exec_id, "message": event.message,
                        "duration": self.loop.progress.total * self.profile.servo_period})
        elif event.kind == "fault" and event.fault is not None:
            with self._lock:
                if exec_id is not None:  # a later fault (e.g. while stopping) must not forget whose result is due
                    self._fault_published = exec_id
            body = {"event": "fault", **fault_body(event.fault)}
            if exec_id is not None:
                body["execution_id"] = exec_id
                if event.result is not None:  # the figures so far; the confirmed ones follow in "result"
                    body["statistics"] = event.result.stats.to_dict()
                with self._lock:
                    self._execution_id = None  # the end event of the execution: the next one may start
            self._sink(body)
        elif event.kind == "bus_lost":
            self._sink({"event": "bus_lost", "message": event.message})
            threading.Thread(target=self._reopen_in_background, name="vsgate-bus-reopen", daemon=True).start()
        elif event.kind == "finished" and event.result is not None:
            self._on_result(event.result)

    def _on_result(self, result: ExecutionResult) -> None:
        with self._lock:
            rec, self._recorder = self._recorder, None
            exec_id = self._execution_id if self._fault_published is None else self._fault_published
            already_ended = self._fault_published is not None
            self._fault_published = None
            self._execution_id = None
        stats = result.stats
        body: dict[str, Any] = {"execution_id": exec_id, "statistics": stats.to_dict(),
                                "stopped_nodes": list(result.stopped_nodes),
                                "unconfirmed_nodes": list(result.unconfirmed_nodes),
                                "duration": stats.samples_sent * stats.period,
                                # what the client holds the statistics against (rad; profile.streaming)
                                "windows": {"position": self.profile.streaming.position_window,
                                            "following_error": self.profile.streaming.following_error_window}}
        lag_start, self._lag_start = getattr(self, "_lag_start", None), None
        if lag_start is not None and self.session.arm is not None:
            lag = self.session.arm.lag_report().since(lag_start)
            body["simulator"] = {**lag.to_dict(), "lagged": bool(lag.late_syncs or lag.stale_syncs_dropped)}
            if body["simulator"]["lagged"]:
                log.warning("execution %s: the simulated drives fell behind real time during it (%d late SYNCs, "
                            "%d dropped, peak lag %.1f ms)", exec_id, lag.late_syncs, lag.stale_syncs_dropped,
                            lag.peak_lag * 1e3)
        if rec is not None:
            try:
                rec.finish(result)
                body["recording"] = str(rec.log_path)
            except OSError as exc:  # a full disk must not hide how the motion ended
                log.warning("finishing the recording %s failed: %s", rec.log_path, exc)
        cause = result.cause
        with self._lock:
            path_stop = self._path_stops.pop(exec_id, None)
        if already_ended:
            body.update(event="result", completed=False, **({} if cause is None else fault_body(cause)))
        elif result.completed and path_stop is not None:
            body.update(event="stopped", mode="path", s=path_stop, message="stopped along the path; resume to continue")
        elif result.completed:
            body["event"] = "finished"
        elif cause is not None and cause.kind != "stop_requested":
            body.update(event="fault", **fault_body(cause))
        else:
            body.update(event="stopped", message=cause.message if cause else "stopped")
        self._sink(body)

    def request_stop(self, reason: str = "stop requested") -> None:
        """Non-blocking: the running (or starting) motion quick-stops at the loop's next cycle."""
        with self._lock:
            self._stop_requests += 1
        self.loop.stop(reason)

    def stop(self, timeout: float) -> bool:
        """Quick stop; True once every drive confirmed it (or nothing was moving)."""
        with self._lock:
            self._stop_requests += 1
        if not self._not_starting.wait(timeout):  # a start in progress: let it finish, then stop its run
            return False
        run = self._run
        if run is None or run.done:
            return True  # idle: nothing moves, the drives keep holding position
        self.loop.stop("stop requested over Zenoh")
        result = run.wait(timeout)
        return result is not None and not result.unconfirmed_nodes

    def enable(self) -> None:
        """Reopen a lost bus (or restart a dead loop), configure drives that rebooted again, fault reset where
        needed and enable every drive, holding its actual position (idle only)."""
        with self._lock:
            streaming = self._execution_id is not None
        if not streaming and self.loop.busy and self.loop.state is not LoopState.MOVING:
            # a fault's end event comes at detection; the stop it caused may still be confirming: wait for it
            self.loop.wait_idle(5.0)
        if streaming or self.loop.busy:
            raise SafetyError("cannot re-enable the drives while a trajectory is streaming")
        with self._sdo_lock:
            if self.loop.state in (LoopState.BUS_LOST, LoopState.CLOSED) or not self.loop.pacing:
                self._reopen()
            if self.reboots.pending() and self.loop.state is LoopState.STOPPED:
                cleanup = getattr(self.loop, "_cleanup", None)  # a stop's SDO clean-up: one SDO user per drive
                if cleanup is not None and cleanup is not threading.current_thread():
                    cleanup.join(5.0)
                self.reboots.reconfigure(self.session.master, raise_errors=True)
            self.loop.enable()

    # ------------------------------------------------------------------ bus loss
    def _reopen(self) -> None:
        with self._reopening:
            if self.loop.pacing and self.loop.state not in (LoopState.BUS_LOST, LoopState.CLOSED):
                return  # reopened meanwhile
            cause = self.loop.fault
            self.session.reopen()
            self.loop.fault = self.loop.fault or cause  # the cause stays until enable
            self._bind()
        self._sink({"event": "bus_restored", "message": f"CAN bus {self._bus_spec} reopened, drives booted; "
                                                         "enable to continue"})

    def _reopen_in_background(self) -> None:
        while not self._closed.is_set():
            try:
                self._reopen()
                return
            except VsgateError as exc:
                log.info("CAN bus not back yet: %s", exc)
            except Exception:  # noqa: BLE001 - keep trying; the gateway stays up and says why in its state
                log.exception("reopening the CAN bus failed")
            self._closed.wait(self.reopen_interval)

    def close(self) -> None:
        """Stop any motion (quick stop), disable the drives, then release loop, master, simulation and bus."""
        if self._closed.is_set():
            return
        self._closed.set()
        self.reboots.close()
        try:
            self.stop(2.0)
        except Exception:  # noqa: BLE001
            log.exception("stop on close failed")
        for problem in self.session.close(disable=True):
            log.warning("on close: %s", problem)


def open_drive_side(profile: Profile, can_spec: str, *, sim_drives: bool = False, sim_model: str = "kinematic",
                    boot_timeout: float = 5.0, sim_tick: float = 0.005, recordings=None,
                    enable: bool = False) -> LoopMotion:
    """Open the bus ``can_spec`` (refused with :class:`drivers.bus_guard.OtherMasterActive` if another master
    drives it), optionally start the profile's simulated drives on it, boot and configure the drives and start
    the servo loop (:class:`DriveSession`); the drives are left not enabled unless ``enable`` (safe start:
    ``enable`` is the client's explicit request). Returns the gateway's MotionController. Raises
    DriveError/RequestError naming the problem (everything opened so far is closed again)."""
    session = DriveSession(profile, can_spec, RealTime(sim_tick), sim_drives=sim_drives, sim_model=sim_model,
                           boot_timeout=boot_timeout, enable=enable).open()
    try:
        return LoopMotion(session, recordings=recordings, bus_spec=can_spec)
    except BaseException:
        session.close()
        raise

