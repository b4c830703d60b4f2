"""The gateway's drive side: ``drivers.master.Cia402Master`` + ``vsgate.streaming.streamer.Streamer`` behind
:class:`vsgate.gateway.motion.MotionController`.

Feedback without blocking: while a trajectory streams, positions and statuswords come from the
drives' TPDO1 answers to SYNC (``FaultMonitor.feedback``); while idle, a supervisor thread reads
0x6064 and 0x6041 by SDO every ``idle_poll`` s (never during a run, never concurrently with the
execute path: one lock orders all SDO users here). :meth:`StreamerMotion.snapshot` only reads
those cached values.

Events (JSON dicts to the gateway's sink), one end event per execution:
``started``; then exactly one of ``finished`` (all samples sent, no fault; ``statistics`` =
the streamer's RunStats), ``stopped`` (stop requested) or ``fault`` (``node``, ``code``, ``kind``,
``message``, plus ``statistics``). A fault seen while idle (statusword fault, EMCY) is reported
as a ``fault`` event without ``execution_id``, once per fault.

Stop while idle is a no-op (nothing is moving; the drives keep holding position).
"""
from __future__ import annotations

import logging
import re
import threading
import time
from typing import Any, Callable

import numpy as np

from drivers.cia402_objects import Cia402State, NmtState, Statusword
from vsgate.errors import DriveError, SafetyError
from vsgate.gateway.motion import DriveStatus, EventSink, ExecutionProgress, MotionSnapshot
from vsgate.profile import Profile
from vsgate.planner.samples import SampledTrajectory
from vsgate.streaming.session import DriveSession, RealTime

log = logging.getLogger(__name__)


def state_name(statusword: int | None) -> str:
    if statusword is None:
        return "unknown"
    st = Statusword.state(statusword)
    return "undefined" if st is None else st.name.lower()


class StreamerMotion:
    """MotionController over an open :class:`DriveSession` (drives booted and enabled), which it owns:
    :meth:`close` stops the motion, disables the drives and closes the session."""

    def __init__(self, session: DriveSession, *, idle_poll: float = 0.2, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], Any] | None = None, recordings=None, bus_spec: str = ""):
        """recordings: a :class:`vsgate.recording.store.RecordingStore`; every execution is then recorded
        there (CAN log + sidecar), its path reported in the end event as ``"recording"``."""
        profile = session.profile
        self.session = session
        self.profile = profile
        self.recordings = recordings
        self._bus_spec = bus_spec or session.bus_spec
        self._recorder = None
        self.master = session.master
        self.streamer = session.streamer
        self.streamer.on_event = self._on_stream_event
        self._idle_poll = idle_poll
        self._clock = clock
        self._stop_event = threading.Event()
        self._wake = threading.Event()  # set to poll now (end of a run, close)
        self._sleep = sleep or self._wake.wait
        self._sdo_lock = threading.Lock()
        self._sink: EventSink = lambda event: None
        self._run = None
        # a stop that arrives while start() is still preparing (SDO round trips) must not be lost:
        # stop() counts itself and waits for the start to finish; start() stops the new run if a stop came
        self._stop_requests = 0
        self._not_starting = threading.Event()
        self._not_starting.set()
        self._execution_id: str | None = None
        self._planned_duration = 0.0
        self._run_lock = threading.Lock()
        self._counts = np.zeros(profile.dof, dtype=np.int64)
        self._have_q = False
        self._statuswords: dict[int, int | None] = {d.node_id: None for d in profile.drives}
        self._idle_fault_reported: set[int] = set()
        self._poll_failed = False
        self._last_fault: str | None = None
        self._closed = False
        #: the simulated arm when the drives are simulated in-process (``open_drive_side(sim_drives=True)``)
        self.sim_arm = session.arm
        self._poll_once()
        self._thread = threading.Thread(target=self._supervise, name="vsgate-drive-supervisor", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ feedback
    def _poll_once(self) -> None:
        """Read positions and statuswords by SDO (idle only)."""
        with self._sdo_lock:
            if self.streamer.busy:
                return
            try:
                counts = self.master.actual_positions_counts()
                states = self.master.states()
            except DriveError as exc:
                # a drive that stops answering while idle is a fault: states unknown (so `enabled` is false
                # and executes are refused), reported once until the drives answer again
                log.warning("drive poll failed: %s", exc)
                for node in self._statuswords:
                    self._statuswords[node] = None
                if not self._poll_failed:
                    self._poll_failed = True
                    self._last_fault = f"drives not answering: {exc}"
                    node = getattr(exc, "node_id", None)
                    if node is None:  # the master's messages name the node: "node 3 (elbow_joint): ..."
                        m = re.search(r"\bnode (\d+)", str(exc))
                        node = int(m.group(1)) if m else None
                    self._sink({"event": "fault", "node": node, "code": None, "kind": "no_answer",
                                "message": self._last_fault})
                return
        if self._poll_failed:
            self._poll_failed = False
            if self._last_fault and self._last_fault.startswith("drives not answering"):
                self._last_fault = None
        self._counts = np.asarray(counts, dtype=np.int64)
        self._have_q = True
        self._statuswords.update(states)
        self._check_idle_faults(states)

    def _check_idle_faults(self, states: dict[int, int]) -> None:
        for node, sw in states.items():
            if Statusword.state(sw) is Cia402State.FAULT:
                if node not in self._idle_fault_reported:
                    self._idle_fault_reported.add(node)
                    emcy = self.master.monitor.emcys[node].code
                    self._last_fault = f"node {node}: {Statusword.describe(sw)}"
                    self._sink({"event": "fault", "node": node, "code": emcy, "kind": "fault_bit",
                                "message": self._last_fault})
            else:
                self._idle_fault_reported.discard(node)

    def _supervise(self) -> None:
        while not self._stop_event.is_set():
            woken = self._wake.is_set()
            if not woken:
                self._sleep(self._idle_poll)
            if self._stop_event.is_set():
                return
            if not self.streamer.busy:
                self._wake.clear()
                self._poll_once()
            elif woken:  # a run is just ending: look again shortly
                self._sleep(self.profile.servo_period)

    def _live_feedback(self) -> None:
        fb = self.master.monitor.feedback
        for j, d in enumerate(self.profile.drives):
            f = fb[d.node_id]
            if f.count:
                self._counts[j] = f.position
                self._statuswords[d.node_id] = f.statusword

    def snapshot(self) -> MotionSnapshot:
        running = self.streamer.busy
        if running:
            self._live_feedback()
        q = None
        if self._have_q:
            q = np.array([float(m.to_rad(c)) for m, c in zip(self.profile.drives, self._counts)])
        hb = self.master.monitor.heartbeats
        drives, enabled, faults = [], bool(self._statuswords), []
        for d in self.profile.drives:
            sw = self._statuswords.get(d.node_id)
            name = state_name(sw)
            drives.append(DriveStatus(node_id=d.node_id, state=name))
            if name != "operation_enabled" or hb[d.node_id].state != NmtState.OPERATIONAL:
                enabled = False
            if name in ("fault", "fault_reaction_active"):
                faults.append(f"node {d.node_id}: {name}")
        execution = None
        with self._run_lock:
            exec_id = self._execution_id
        if exec_id is not None:
            p = self.streamer.progress
            period = self.profile.servo_period
            if p.running:
                execution = ExecutionProgress(exec_id, elapsed=p.cycle * period, duration=p.total * period,
                                              cycles=p.cycle)
            else:  # accepted, streamer not yet cycling: the previous run's counters must not show
                execution = ExecutionProgress(exec_id, elapsed=0.0, duration=self._planned_duration, cycles=0)
        return MotionSnapshot(q=q, drives=drives, enabled=enabled,
                              fault="; ".join(faults) if faults else None, execution=execution)

    # ------------------------------------------------------------------ motion
    def set_event_sink(self, sink: EventSink) -> None:
        self._sink = sink

    def start(self, execution_id: str, traj: SampledTrajectory) -> None:
        with self._run_lock:
            if self._execution_id is not None:
                raise SafetyError(f"another motion is running (execution {self._execution_id})")
            self._execution_id = execution_id
            self._planned_duration = traj.duration
            self._not_starting.clear()
            stops_before = self._stop_requests
        try:
            self._start_run(execution_id, traj)
        finally:
            with self._run_lock:
                stopped_meanwhile = self._stop_requests != stops_before
                self._not_starting.set()
        if stopped_meanwhile and self._run is not None:
            self._run.stop("stop requested while the motion was starting")

    def _start_run(self, execution_id: str, traj: SampledTrajectory) -> None:
        rec = None
        try:
            if self.recordings is not None:
                rec = self.recordings.new(self.profile, n_samples=traj.n_samples,
                                          settle_cycles=self.streamer.settle_cycles, label=execution_id,
                                          bus=self._bus_spec)
            self._recorder = rec
            self.streamer.recorder = rec
            with self._sdo_lock:
                for f in self.master.monitor.feedback.values():
                    f.clear()
                self._run = self.streamer.start(traj)
        except BaseException as exc:
            self.streamer.recorder = self._recorder = None
            if rec is not None:
                rec.finish({"completed": False, "refused": str(exc)})
            with self._run_lock:
                self._execution_id = None
            raise

    def _on_stream_event(self, event) -> None:
        """Streamer thread: translate to the gateway's events (never blocks: the sink only queues)."""
        with self._run_lock:
            exec_id = self._execution_id
        if event.kind == "started":
            self._sink({"event": "started", "execution_id": exec_id, "message": event.message,
                        "duration": self.streamer.progress.total * self.profile.servo_period})
            return
        if event.kind != "finished" or event.result is None:
            return  # fault/stopped are reported once, with the result, below
        result = event.result
        rec, self._recorder = self._recorder, None
        self.streamer.recorder = None
        body: dict[str, Any] = {"execution_id": exec_id, "statistics": result.stats.to_dict(),
                                "stopped_nodes": list(result.stopped_nodes),
                                "unconfirmed_nodes": list(result.unconfirmed_nodes)}
        stats = result.stats
        body["duration"] = stats.samples_sent * stats.period
        if rec is not None:
            try:
                rec.finish(result)
                body["recording"] = str(rec.log_path)
            except OSError as exc:  # a full disk must not hide how the motion ended
                log.warning("finishing the recording %s failed: %s", rec.log_path, exc)
        cause = result.cause
        if result.completed:
            body["event"] = "finished"
        elif cause is not None and cause.kind != "stop_requested":
            body.update(event="fault", node=cause.node_id, code=cause.code, kind=cause.kind, message=cause.message)
            self._last_fault = cause.message
        else:
            body.update(event="stopped", message=cause.message if cause else "stopped")
        final = np.asarray(stats.final_positions, dtype=float)
        if final.shape == (self.profile.dof,) and np.all(np.isfinite(final)):
            self._counts = np.array([int(m.to_counts(x)) for m, x in zip(self.profile.drives, final)])
        with self._run_lock:
            self._execution_id = None
        self._wake.set()  # fresh statuswords by SDO as soon as the streamer lets go
        self._sink(body)

    def request_stop(self, reason: str = "stop requested") -> None:
        """Non-blocking: the running (or starting) motion quick-stops at its next cycle."""
        with self._run_lock:
            self._stop_requests += 1
        self.streamer.stop(reason)

    def stop(self, timeout: float) -> bool:
        with self._run_lock:
            self._stop_requests += 1
        if not self._not_starting.wait(timeout):  # a start in progress: let it finish, then stop its run
            return False
        run = self._run
        if run is None or run.done:
            return True  # idle: nothing moves, the drives keep holding position
        self.streamer.stop("stop requested over Zenoh")
        result = run.wait(timeout)
        if result is None:
            return False
        self._poll_once()  # the run has released the bus: report the drives' states as they are now
        return not result.unconfirmed_nodes

    def enable(self) -> None:
        """Fault reset where needed and enable every drive, holding its actual position (idle only)."""
        with self._sdo_lock:
            if self.streamer.busy:
                raise SafetyError("cannot re-enable the drives while a trajectory is streaming")
            self.master.enable()
            for watch in self.master.monitor.emcys.values():
                watch.clear()  # faults before the reset are history; the next EMCY is news
        self._idle_fault_reported.clear()
        self._last_fault = None
        self._poll_once()

    def close(self) -> None:
        """Stop any motion (quick stop), disable the drives, then release the master, simulation and bus."""
        if self._closed:
            return
        self._closed = True
        try:
            self.stop(2.0)
        except Exception:  # noqa: BLE001
            log.exception("stop on close failed")
        self._stop_event.set()
        self._wake.set()
        self._thread.join(2.0)
        with self._sdo_lock:  # a silent drive must not prevent releasing the rest
            for problem in self.session.close(disable=True):
                log.warning("on close: %s", problem)


def open_drive_side(profile: Profile, can_spec: str, *, sim_drives: bool = False,
                    boot_timeout: float = 5.0, sim_tick: float = 0.005, recordings=None) -> StreamerMotion:
    """Open the bus ``can_spec``, optionally start the profile's simulated drives on it, boot and enable
    every drive (:class:`DriveSession`), and return the gateway's MotionController. Raises
    DriveError/RequestError naming the problem (everything opened so far is closed again)."""
    session = DriveSession(profile, can_spec, RealTime(sim_tick), sim_drives=sim_drives,
                           boot_timeout=boot_timeout).open()
    try:
        return StreamerMotion(session, recordings=recordings, bus_spec=can_spec)
    except BaseException:
        session.close()
        raise
