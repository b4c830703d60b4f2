"""The one servo loop of a process that drives the arm: SYNC and setpoints every period, from the moment
the drives are booted until shutdown.

Use::

    loop = ServoLoop(master).start()     # after master.boot(): SYNC + gateway heartbeat every period
    loop.enable()                        # drives to operation enabled, then held where they stand
    result = loop.run(SampledTrajectory(q, profile.servo_period))      # blocking; or loop.submit(traj)
    loop.stop("why")                     # quick stop, from any thread
    loop.disable(); loop.close()

Every period, on an absolute-deadline schedule of ``clock``, the loop thread

1. takes the requests of other threads (enable/hold, stop, disable, motions handed over),
2. supervises: the master's monitor flags (EMCY, heartbeat, statusword fault and following-error bits)
   and the TPDO1 answers to the previous SYNC (:mod:`vsgate.streaming.feedback`),
3. sends one RPDO1 per drive (controlword + 0x607A target) **then** SYNC, which makes the drives latch
   the targets: the next sample of the running motion, or the held target while idle (the last target
   sent, never a jump); in ``stopped`` no RPDO1 at all, only SYNC,
4. produces the gateway heartbeat 0x77F when due (:meth:`drivers.master.Cia402Master.tick`).

Liveness dies with the loop: SYNC, RPDO1 and heartbeat all come from this thread, none from a periodic
task of the bus, the bus server or the kernel, so a process that hangs, stalls or dies goes silent and
the drives' own supervision (consumer heartbeat 0x1016, SYNC/RPDO deadline) stops them.

States (:class:`LoopState`): ``stopped`` (drives not enabled by the loop), ``holding``, ``moving``,
``stopping`` (quick stop frames, ``stop_cycles`` cycles), ``disabling`` (disable voltage frames),
``bus_lost`` (a send failed; silent until the bus is reopened), ``closed``.

Motions: :meth:`submit` checks a trajectory in the caller's thread (shape, period, limits, bus load,
first setpoint against the held target or the end of the motion queued before it) and queues it. A
motion that starts exactly where the previous one ends follows it with no gap cycle and no extra
SYNC; after the last motion's last sample the loop holds it, ``settle_cycles`` of which count to the
motion's result. Overruns: a cycle that starts more than ``overrun_threshold`` · period late
re-anchors the schedule (never a catch-up burst) and sends the next sample, never skipping one.

Faults: any fault while holding or moving (monitor, feedback lost, a drive leaving operation enabled,
a stop request) quick-stops every drive in the same cycle (RPDO1 controlword 0x0002 with the held
target, then SYNC, for ``stop_cycles`` cycles); the event is emitted at detection, before any slow
clean-up; drives that do not confirm the stop by TPDO1 get the quick stop by SDO in a clean-up
thread, and only then does the motion's 'finished' event carry its result. Any exception on send
(``can.CanError``, ``OSError`` such as ``BrokenPipeError`` from a remote bus) is a ``bus_error`` fault
and the state ``bus_lost``. The first fault is kept in :attr:`fault` until the next :meth:`enable`.
"""
from __future__ import annotations

import enum
import logging
import math
import threading
import time
from collections import deque
from typing import Callable

import can
import numpy as np

from drivers.cia402_monitor import DriveFault
from drivers.cia402_objects import RPDO1_STRUCT, Cia402State, Controlword, Statusword, Sync, rpdo1_cob_id
from drivers.master import Cia402Master
from vsgate.errors import DriveError, SafetyError
from vsgate.planner.samples import SampledTrajectory
from vsgate.streaming.feedback import FeedbackWatch
from vsgate.streaming.motion_run import MotionRun, Recorder
from vsgate.streaming.prepared import check_motion, prepare_motion
from vsgate.streaming.realtime import realtime_on
from vsgate.streaming.busload import check_bus_load
from vsgate.streaming.stats import ExecutionResult, Progress, StreamEvent

log = logging.getLogger(__name__)

Clock = Callable[[], float]
Sleep = Callable[[float], None]

#: states that confirm a drive has stopped after a quick stop
STOPPED_STATES = (Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED,
                  Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT)


class LoopState(str, enum.Enum):
    STOPPED = "stopped"
    HOLDING = "holding"
    MOVING = "moving"
    STOPPING = "stopping"
    DISABLING = "disabling"
    BUS_LOST = "bus_lost"
    CLOSED = "closed"


ENABLED_STATES = (LoopState.HOLDING, LoopState.MOVING)


def _rpdo1(node_id: int) -> can.Message:
    return can.Message(arbitration_id=rpdo1_cob_id(node_id), data=bytes(RPDO1_STRUCT.size), is_extended_id=False)


class ServoLoop:
    """The cyclic CSP master of ``master``'s drives (see the module docstring).

    clock / sleep: monotonic seconds and a blocking sleep, injectable for deterministic tests (clock
    defaults to the master's, which stamps the supervision). feedback_timeout: s without TPDO1 from a
    drive before its feedback counts as lost (default the profile's ``streaming.feedback_timeout``).
    send_timeout: s a frame may wait for bus buffer space (default one period). recorder: a
    ``can.Listener`` or callable given every frame sent and received during the next motions handed
    over. on_event: callable given every :class:`StreamEvent`, in the loop thread (keep it short).
    """

    def __init__(self, master: Cia402Master, *, clock: Clock | None = None, sleep: Sleep = time.sleep,
                 settle_cycles: int = 5, stop_cycles: int = 3, overrun_threshold: float = 0.1,
                 feedback_timeout: float | None = None, send_timeout: float | None = None, realtime: bool = True,
                 rt_priority: int = 80, recorder: Recorder | None = None,
                 on_event: Callable[[StreamEvent], None] | None = None):
        self.master = master
        self.profile = master.profile
        self.period = self.profile.servo_period
        self.clock = clock or master.clock
        self.sleep = sleep
        self.settle_cycles = int(settle_cycles)
        self.stop_cycles = max(1, int(stop_cycles))
        self.overrun_threshold = float(overrun_threshold)
        self.feedback_timeout = None if feedback_timeout is None else float(feedback_timeout)
        self.send_timeout = self.period if send_timeout is None else send_timeout
        self.realtime, self.rt_priority = realtime, rt_priority
        self.recorder = recorder
        self.on_event = on_event
        self.node_ids = tuple(d.node_id for d in self.profile.drives)
        self.state = LoopState.STOPPED
        self.fault: DriveFault | None = None
        self.held: list[int] = []
        self.syncs_sent = 0
        #: cycles that carried a motion's setpoints, over the loop's life
        self.motion_cycles = 0
        #: frames whose send raised, over the loop's life
        self.send_errors = 0
        self._failed_cycles = 0
        self._cycle_errors = 0
        self.thread_ident: int | None = None
        self.realtime_note = ("realtime off", False)
        self._sync = can.Message(arbitration_id=Sync.COB_ID, data=b"", is_extended_id=False)
        self._rpdos = [_rpdo1(n) for n in self.node_ids]
        self._watch = FeedbackWatch(master.monitor, self.profile, self.feedback_cycles(self.period))
        self._cond = threading.Condition()
        self._queue: deque[MotionRun] = deque()
        self._motion: MotionRun | None = None
        self._stop_reason: str | None = None
        self._hold_request: list[int] | None = None
        self._disable_request = False
        self._countdown = 0
        self._stop_cause: DriveFault | None = None
        self._stop_answers: list[int] | None = None
        self._latched: list[int] | None = None
        self._lost_reported: set[int] = set()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        #: (first SYNC number, cycles) of the latest motions, newest last: which SYNCs carried which motion
        self.recent_motions: deque[tuple[int, int]] = deque(maxlen=100)

    # ================================================================== lifecycle
    @property
    def pacing(self) -> bool:
        """True while the loop thread runs (a lock-step clock waits for the drives' answers then)."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> "ServoLoop":
        """Start the loop thread (state ``stopped``: SYNC and heartbeat only). Call after the master's boot.
        Refuses (SafetyError) a servo period whose worst-case bus load is over the profile's budget: the
        loop sends a full cycle every period, moving or not."""
        check_bus_load(self.profile, self.period)
        if self._thread is None:
            self._thread = threading.Thread(target=self._main, name="vsgate-servo-loop", daemon=True)
            self._thread.start()
        return self

    def close(self, timeout: float = 5.0) -> None:
        """Quick-stop a motion, end the loop thread (the drives then see the heartbeat and SYNC stop)."""
        if self.busy:
            self.stop("the servo loop is shutting down")
            self._wait_for(lambda: not self.busy and self.state is not LoopState.STOPPING, timeout)
        self._closing.set()
        if self._thread is not None and threading.get_ident() != self.thread_ident:
            self._thread.join(timeout)

    def feedback_cycles(self, period: float) -> int:
        """Cycles without TPDO1 from a drive after which its feedback counts as lost."""
        timeout = self.feedback_timeout if self.feedback_timeout is not None else self.profile.streaming.feedback_timeout
        return max(2, math.ceil(timeout / period - 1e-9))

    # ================================================================== requests (any thread)
    @property
    def progress(self) -> Progress:
        motion = self._motion
        return motion.progress if motion is not None else Progress(0, 0, False)

    @property
    def busy(self) -> bool:
        return self._motion is not None or bool(self._queue)

    def enable(self, timeout: float = 10.0) -> None:
        """Drives to operation enabled by SDO (fault reset where needed) while the loop sends SYNC only,
        then hold them at their actual positions. Clears :attr:`fault`. Idempotent while enabled."""
        self._wait_for(lambda: self.state not in (LoopState.STOPPING, LoopState.DISABLING), timeout)
        if self.state in ENABLED_STATES:
            return
        if self.state in (LoopState.BUS_LOST, LoopState.CLOSED) or not self.pacing:
            raise DriveError(f"cannot enable: the servo loop is {self.state.value}"
                             + (f" ({self.fault.message})" if self.fault else ""))
        self.master.enable()
        self._await_heartbeats(timeout)
        actual = self.master.actual_positions_counts()
        with self._cond:
            self._hold_request = [int(c) for c in actual]
        self._wait_for(lambda: self._hold_request is None or not self.pacing, timeout)
        if self.state not in ENABLED_STATES:
            raise DriveError(f"the servo loop did not take over the enabled drives (state {self.state.value})")

    def _await_heartbeats(self, timeout: float) -> None:
        """Every drive's heartbeat younger than the consumer timeout (clock time) before supervision starts:
        a drive back from silence answers SDO before its next heartbeat is due."""
        monitor = self.master.monitor
        deadline = time.monotonic() + timeout
        while True:
            now = self.clock()
            stale = [n for n, h in monitor.heartbeats.items()
                     if h.last_seen is None or now - h.last_seen > monitor.heartbeat_timeout]
            if not stale:
                return
            if time.monotonic() > deadline:
                raise DriveError(f"cannot enable: no heartbeat from node(s) {stale}", node_id=stale[0])
            time.sleep(0.001)

    def disable(self, timeout: float = 5.0) -> None:
        """Quick-stop a motion, then disable voltage (controlword 0x0000 by RPDO1) on every drive."""
        if self.state is LoopState.MOVING:
            self.stop("disabling the drives")
        self._wait_for(lambda: self.state is not LoopState.MOVING and self.state is not LoopState.STOPPING, timeout)
        with self._cond:
            if self.state is LoopState.HOLDING:
                self._disable_request = True
        self._wait_for(lambda: self.state not in (LoopState.HOLDING, LoopState.DISABLING), timeout)

    def stop(self, reason: str = "stop requested") -> bool:
        """Quick-stop the running motion at the start of the next cycle and drop the queued ones (thread-safe).
        False (and nothing happens: the drives keep holding) if no motion runs or waits."""
        with self._cond:
            if self._motion is None and not self._queue:
                return False
            self._stop_reason = reason
            self._cond.notify_all()
            return True

    def check(self, trajectory: SampledTrajectory) -> SampledTrajectory:
        """The checks that need no bus (shape, period, limits, bus load); raises :class:`SafetyError`."""
        return check_motion(trajectory, self.profile)[0]

    def submit(self, trajectory: SampledTrajectory) -> MotionRun:
        """Check ``trajectory`` and queue it behind the running motion; raises before any frame if a check
        fails or the drives are not enabled. Returns the run's handle."""
        start = self._start_counts()
        prepared = prepare_motion(trajectory, self.profile, np.asarray(start, dtype=np.int64))
        with self._cond:
            if self._start_counts() != start:
                raise SafetyError("trajectory refused: another motion was handed over meanwhile; resubmit")
            run = MotionRun(prepared, self.settle_cycles, self.stop, self.recorder)
            self._queue.append(run)
        return run

    start_motion = submit

    def run(self, trajectory: SampledTrajectory) -> ExecutionResult:
        """Submit ``trajectory`` and block until its result. An exception in the waiting thread (Ctrl-C)
        quick-stops the motion, waits for the stop, then propagates."""
        handle = self.submit(trajectory)
        try:
            return handle.wait()
        except BaseException as exc:
            handle.stop(f"interrupted: {type(exc).__name__}")
            handle.wait(5.0)
            raise

    def positions(self) -> np.ndarray | None:
        """Joint positions (rad) from the latest TPDO1 of every drive; None before every drive answered."""
        if any(f.count == 0 for f in self._watch.feedback):
            return None
        return np.array([d.to_rad(c) for d, c in zip(self.profile.drives, self._watch.positions())])

    def statuswords(self) -> dict[int, int | None]:
        return {f.node_id: (f.statusword if f.count else None) for f in self._watch.feedback}

    def _start_counts(self) -> list[int]:
        with self._cond:
            if self.state not in ENABLED_STATES:
                why = f" ({self.fault.message})" if self.fault else ""
                raise DriveError(f"the drives are not enabled: servo loop {self.state.value}{why}; enable first")
            last = self._queue[-1] if self._queue else self._motion
            return last.prepared.counts[-1].tolist() if last is not None else list(self.held)

    def _wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(predicate, timeout)

    # ================================================================== the loop thread
    def _main(self) -> None:
        self.thread_ident = threading.get_ident()
        rt, note, restore = realtime_on(self.rt_priority) if self.realtime else (False, "realtime off", None)
        self.realtime_note = (note, rt)
        threshold = self.overrun_threshold * self.period
        try:
            deadline = self.clock()
            while not self._closing.is_set():
                now = self.clock()
                if now < deadline:
                    self.sleep(deadline - now)
                    now = self.clock()
                late = now - deadline
                overrun = late > threshold
                if overrun:
                    deadline = now  # re-anchor: never a catch-up burst
                self._cycle(now, late, overrun)
                deadline += self.period
        except BaseException as exc:  # a bug or a failing injected sleep: quick stop, then the loop dies silent
            log.exception("servo loop died")
            cause = DriveFault("internal_error", None, None,
                               f"servo loop died: {type(exc).__name__}: {exc}", self.clock())
            self._die(cause)
        finally:
            if restore is not None:
                restore()
            with self._cond:
                if self.state is not LoopState.BUS_LOST:
                    self.state = LoopState.CLOSED
                self._cond.notify_all()

    def _cycle(self, now: float, late: float, overrun: bool) -> None:
        if self.state is LoopState.BUS_LOST:
            return
        self._take_requests(now)
        self._supervise(now)
        self._complete_motion()
        frames = self._frames()
        error = self._send_cycle(frames, every_frame=self.state not in ENABLED_STATES)
        if error is not None:
            self._send_failed(error, now)
            if self.state is LoopState.BUS_LOST:
                return
        else:
            self._failed_cycles = 0
        self.syncs_sent += 1
        self._after_send(frames, late, overrun)

    def _send_cycle(self, frames: list[can.Message], every_frame: bool = True) -> BaseException | None:
        """RPDO1s, then SYNC, then the heartbeat when due; returns the first error (counted in ``send_errors``).
        Setpoints (``every_frame`` False) stop at the first failure, so no SYNC latches a cycle whose targets
        did not all go out; a quick stop or disable is attempted frame by frame whatever the bus says."""
        error = None
        before = self.send_errors
        bus = self.master.bus
        with self.master.network.send_lock:
            for msg in frames + [self._sync]:
                try:
                    bus.send(msg, self.send_timeout)
                except Exception as exc:  # noqa: BLE001 - CanError, OSError (BrokenPipeError), anything
                    self.send_errors += 1
                    error = error or exc
                    if not every_frame:
                        break
        self._cycle_errors = self.send_errors - before
        try:
            self.master.tick()
        except Exception as exc:  # noqa: BLE001
            error = error or exc
        return error

    def _send_failed(self, exc: BaseException, now: float) -> None:
        """The first failed send ends the motion as a fault (the quick stop is still attempted every cycle);
        ``stop_cycles`` failed cycles in a row mean the bus is lost."""
        self._failed_cycles += 1
        cause = DriveFault("bus_error", None, None, f"sending on the CAN bus failed: {type(exc).__name__}: {exc}", now)
        if self.state in ENABLED_STATES:
            self._begin_stop(cause)
        elif self.fault is None or self.fault.kind != "bus_error":
            self._set_fault(cause)
            self._emit(None, StreamEvent("fault", 0, cause.message, cause))
        if self._failed_cycles >= self.stop_cycles:
            self._bus_lost(cause)

    # ------------------------------------------------------------------ 1. requests
    def _take_requests(self, now: float) -> None:
        with self._cond:
            if self._stop_answers is not None and self.state is LoopState.STOPPED:
                self._confirm_stop()
            if self._stop_reason is not None:
                reason, self._stop_reason = self._stop_reason, None
                if self.state in ENABLED_STATES:
                    self._begin_stop(DriveFault("stop_requested", None, None, reason, now))
                else:
                    self._cancel_queued(DriveFault("stop_requested", None, None, reason, now))
            if self._hold_request is not None and self.state is LoopState.STOPPED:
                self.held, self._hold_request = self._hold_request, None
                self.master.monitor.arm()
                self._watch.restart()
                self.fault, self._latched = None, None
                self._lost_reported.clear()
                self._set_state(LoopState.HOLDING)
                self._emit(None, StreamEvent("enabled", 0, "drives enabled, holding their positions"))
            if self._disable_request and self.state is LoopState.HOLDING:
                self._disable_request = False
                self._countdown = self.stop_cycles
                self._set_state(LoopState.DISABLING)
            if self.state is LoopState.HOLDING and self._queue:
                self._begin_motion(self._queue.popleft())

    def _begin_motion(self, run: MotionRun) -> None:
        run.rx_before = self._rx_count()
        run.send_errors_before = self.send_errors
        run.first_sync = self.syncs_sent + 1
        run.started = True
        self._motion = run
        self._watch.reset_peak()
        if run.recorder is not None:
            self.master.add_listener(run.record)
        self._set_state(LoopState.MOVING)
        n = run.prepared.n_samples
        note, _ = self.realtime_note
        self._emit(run, StreamEvent("started", 0, f"streaming {n} samples every {self.period * 1e3:g} ms ({note}; "
                                    f"bus load {run.prepared.bus_load.load:.1%})"))

    # ------------------------------------------------------------------ 2. supervision
    def _supervise(self, now: float) -> None:
        enabled = self.state in ENABLED_STATES
        cause = self.master.monitor.check(now) if enabled else None
        fb = self._watch.check(now, self._latched if enabled else None, enabled)
        cause = cause or fb
        if cause is None:
            self._lost_reported.intersection_update(
                {n for n, m in zip(self.node_ids, self._watch.missing) if m > 0})
            return
        if enabled:
            self._begin_stop(cause)
        elif cause.kind == "feedback_lost" and cause.node_id not in self._lost_reported:
            self._lost_reported.add(cause.node_id)  # reported once while stopped, until it answers again
            self._set_fault(cause)
            self._emit(None, StreamEvent("fault", 0, cause.message, cause))

    def _begin_stop(self, cause: DriveFault) -> None:
        """Quick stop from this cycle on; the event goes out now, before any frame or clean-up."""
        self._stop_cause = cause
        self._countdown = self.stop_cycles
        self._stop_answers = [f.count for f in self._watch.feedback]
        self._set_state(LoopState.STOPPING)
        if cause.kind != "stop_requested":
            self._set_fault(cause)
        kind = "stopped" if cause.kind == "stop_requested" else "fault"
        run = self._motion
        so_far = run.outcome(**self._figures(run, cause)) if run is not None else None
        self._emit(run, StreamEvent(kind, run.cycles if run is not None else 0, cause.message, cause, so_far))

    # ------------------------------------------------------------------ 3. frames
    def _frames(self) -> list[can.Message]:
        state = self.state
        if state is LoopState.MOVING:
            run = self._motion
            sample = run.next_sample()
            dof, size = len(self._rpdos), RPDO1_STRUCT.size
            base = sample * dof * size
            payloads = run.prepared.payloads
            for j, msg in enumerate(self._rpdos):
                msg.data[:] = payloads[base + j * size: base + (j + 1) * size]
            self.held = run.prepared.counts[sample].tolist()
            return self._rpdos
        controlword = {LoopState.HOLDING: Controlword.ENABLE_OPERATION, LoopState.STOPPING: Controlword.QUICK_STOP,
                       LoopState.DISABLING: Controlword.DISABLE_VOLTAGE}.get(state)
        if controlword is None:
            return []
        for msg, target in zip(self._rpdos, self.held):
            msg.data[:] = RPDO1_STRUCT.pack(controlword, int(target))
        return self._rpdos

    # ------------------------------------------------------------------ 4. after a cycle went out
    def _after_send(self, frames: list[can.Message], late: float, overrun: bool) -> None:
        run = self._motion
        if run is not None and self.state in (LoopState.MOVING, LoopState.STOPPING):
            moving = int(self.state is LoopState.MOVING)
            run.cycles += moving
            self.motion_cycles += moving
            run.frames_sent += len(frames) + 1 - self._cycle_errors
            run.lateness.append(late)
            run.overruns += int(overrun)
            for msg in frames:
                run.record_sent(msg)
            run.record_sent(self._sync)
        self._latched = list(self.held) if self.state in ENABLED_STATES else None
        with self._cond:
            if self.state in (LoopState.STOPPING, LoopState.DISABLING):
                self._countdown -= 1
                if self._countdown <= 0:
                    self._set_state(LoopState.STOPPED)

    def _complete_motion(self) -> None:
        """A motion whose last sample is out ends once the answers to its last SYNC passed supervision:
        after its settle cycles, or right away when the next motion is waiting (which then takes over in
        this very cycle, without a gap)."""
        run = self._motion
        if self.state is not LoopState.MOVING or not run.last_sample_sent:
            return
        with self._cond:
            if self._queue or run.cycles >= run.total:
                self._finish(run, None)
                self._set_state(LoopState.HOLDING)
                if self._queue:
                    nxt = self._queue.popleft()
                    nxt.follow_on(self.held)
                    self._begin_motion(nxt)

    # ------------------------------------------------------------------ ending motions
    def _confirm_stop(self) -> None:
        """After the quick stop frames: drives whose TPDO1 since then shows a stopped state are confirmed;
        the others get the quick stop by SDO in a clean-up thread, which then ends the motion."""
        answered = self._watch.answered_since(self._stop_answers)
        self._stop_answers = None
        stopped, unconfirmed = [], []
        for j, f in enumerate(self._watch.feedback):
            ok = answered[j] and Statusword.state(f.statusword) in STOPPED_STATES
            (stopped if ok else unconfirmed).append(self.node_ids[j])
        cause = self._stop_cause
        runs = ([self._motion] if self._motion is not None else []) + list(self._queue)
        self._motion = None
        self._queue.clear()
        if not unconfirmed:
            for run in runs:
                self._finish(run, cause, tuple(stopped), ())
            return
        threading.Thread(target=self._clean_up, args=(runs, cause, stopped, unconfirmed),
                         name="vsgate-quick-stop-sdo", daemon=True).start()

    def _clean_up(self, runs: list[MotionRun], cause: DriveFault, stopped: list[int], unconfirmed: list[int]) -> None:
        still = []
        for drive in self.master.drives:
            if drive.node_id not in unconfirmed:
                continue
            try:
                drive.quick_stop()
                if Statusword.state(drive.statusword()) in STOPPED_STATES:
                    stopped.append(drive.node_id)
                    continue
            except Exception as exc:  # noqa: BLE001 - a dead drive or bus: report, try the others
                log.error("quick stop by SDO: %s", exc)
            still.append(drive.node_id)
        with self._cond:
            for run in runs:
                self._finish(run, cause, tuple(sorted(stopped)), tuple(still))

    def _cancel_queued(self, cause: DriveFault) -> None:
        while self._queue:
            self._finish(self._queue.popleft(), cause)

    def _figures(self, run: MotionRun, cause: DriveFault | None, stopped: tuple[int, ...] = (),
                 unconfirmed: tuple[int, ...] = ()) -> dict:
        final = tuple(float(d.to_rad(f.position)) if f.count else float("nan")
                      for d, f in zip(self.profile.drives, self._watch.feedback))
        note, rt = self.realtime_note
        return dict(cause=cause, rx_after=self._rx_count() if run.started else run.rx_before,
                    peak=list(self._watch.peak) if run.started else [0.0] * len(self.node_ids),
                    final=final, realtime=(rt, note), stopped=stopped, unconfirmed=unconfirmed,
                    send_errors=self.send_errors - run.send_errors_before if run.started else 0)

    def _finish(self, run: MotionRun, cause: DriveFault | None, stopped: tuple[int, ...] = (),
                unconfirmed: tuple[int, ...] = ()) -> None:
        if run.recorder is not None and run.started:
            self.master.remove_listener(run.record)
        result = run.finish(**self._figures(run, cause, stopped, unconfirmed))
        if self._motion is run:
            self._motion = None
        if run.started:
            self.recent_motions.append((run.first_sync, run.cycles))
        self._emit(run, StreamEvent("finished", run.cycles, "completed" if result.completed else cause.message,
                                    cause, result))
        run.close()

    def _end_all(self, cause: DriveFault, unconfirmed: tuple[int, ...]) -> None:
        with self._cond:
            run, self._motion = self._motion, None
            if run is not None:
                self._finish(run, cause, (), unconfirmed)
            self._cancel_queued(cause)
            self._stop_answers = None

    def _die(self, cause: DriveFault) -> None:
        """Last words of a dying loop: quick stop frames where the drives were enabled (best effort, no
        pacing), the fault event, every motion ended. Then nothing more is sent: the drives' supervision
        of SYNC, RPDO and heartbeat takes over."""
        was_enabled = self.state in ENABLED_STATES + (LoopState.STOPPING,)
        self._set_fault(cause)
        self._emit(self._motion, StreamEvent("fault", self._motion.cycles if self._motion else 0, cause.message, cause))
        if was_enabled and self.held:
            for msg, target in zip(self._rpdos, self.held):
                msg.data[:] = RPDO1_STRUCT.pack(Controlword.QUICK_STOP, int(target))
            for _ in range(self.stop_cycles):
                self._send_cycle(self._rpdos)
                if self._motion is not None:
                    for msg in self._rpdos + [self._sync]:
                        self._motion.record_sent(msg)
        self._end_all(cause, unconfirmed=self.node_ids)

    def _bus_lost(self, cause: DriveFault) -> None:
        """Silent from now on (nothing can be sent); what was running ends, every drive unconfirmed."""
        with self._cond:
            self._set_state(LoopState.BUS_LOST)
            self._set_fault(cause)
        self._emit(None, StreamEvent("bus_lost", 0, cause.message, cause))
        self._end_all(cause, unconfirmed=self.node_ids)

    # ------------------------------------------------------------------ helpers
    def _set_state(self, state: LoopState) -> None:
        with self._cond:
            self.state = state
            self._cond.notify_all()

    def _set_fault(self, cause: DriveFault) -> None:
        if self.fault is None:
            self.fault = cause

    def _rx_count(self) -> int:
        m = self.master.monitor
        return sum(m.feedback[n].count + m.heartbeats[n].count + m.emcys[n].count for n in self.node_ids)

    def _emit(self, run: MotionRun | None, event: StreamEvent) -> None:
        if run is not None:
            run.events.put(event)
        if self.on_event is not None:
            try:
                self.on_event(event)
            except Exception:  # a broken observer must not stop a stop
                log.exception("servo loop event callback failed")
