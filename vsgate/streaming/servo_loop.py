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
SYNC; after the last motion's last sample the loop holds it, ``settle_cycles`` of which at least
count to the motion's result: it is finished only once every joint has been within
``streaming.position_window`` of its last target for ``streaming.position_window_time``, and ends as a
``not_in_position`` fault (quick stop) when that has not happened ``streaming.settle_timeout`` after the
last sample (:mod:`vsgate.streaming.following`, which also supervises the following error: every
cycle, every drive, ``following_error`` and ``frozen_feedback`` faults). Overruns: a cycle that starts more than ``overrun_threshold`` · period late
re-anchors the schedule (never a catch-up burst) and sends the next sample, never skipping one.

Faults: any fault while holding or moving (monitor, feedback lost, a drive leaving operation enabled,
following error or frozen feedback seen by the loop itself, not in position, a stop request) quick-stops every drive in the same cycle (RPDO1 controlword 0x0002 with the held
target, then SYNC, for ``stop_cycles`` cycles); the event is emitted at detection, before any slow
clean-up; drives that do not confirm the stop by TPDO1 get the quick stop by SDO in a clean-up
thread, and only then does the motion's 'finished' event carry its result. Any exception on send
(``can.CanError``, ``OSError`` such as ``BrokenPipeError`` from a remote bus) is a ``bus_error`` fault
and the state ``bus_lost``. The first fault is kept in :attr:`fault` until the next :meth:`enable`.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from typing import Callable

import can
import numpy as np

from drivers.cia402_monitor import DriveFault
from drivers.cia402_objects import Cia402State, Statusword, Sync
from drivers.master import Cia402Master
from vsgate.errors import DriveError, SafetyError
from vsgate.planner.samples import SampledTrajectory
from vsgate.streaming.busload import check_bus_load
from vsgate.streaming.feedback import FeedbackWatch
from vsgate.streaming.following import FollowingWatch
from vsgate.streaming.loop_cycle import ENABLED_STATES, STOPPED_STATES, LoopCycle, LoopState, rpdo1_frame
from vsgate.streaming.motion_run import MotionRun, Recorder, SpliceRequest
from vsgate.streaming.prepared import check_motion, prepare_motion, splice_motion
from vsgate.streaming.stats import ExecutionResult, Progress, StreamEvent

log = logging.getLogger(__name__)

Clock = Callable[[], float]
Sleep = Callable[[float], None]

__all__ = ["ServoLoop", "LoopState", "ENABLED_STATES", "STOPPED_STATES"]


class ServoLoop(LoopCycle):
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
        #: clock time at which the next cycle is due (read by re-timing callers to pick where to splice)
        self.next_cycle_at = 0.0
        self.realtime_note = ("realtime off", False)
        self._sync = can.Message(arbitration_id=Sync.COB_ID, data=b"", is_extended_id=False)
        self._rpdos = [rpdo1_frame(n) for n in self.node_ids]
        self._watch = FeedbackWatch(master.monitor, self.profile, self.feedback_cycles(self.period))
        self._following = FollowingWatch(self.profile, self._watch.feedback, self.feedback_cycles(self.period))
        st = self.profile.streaming
        #: answers in a row within streaming.position_window that make a joint in position
        self.position_answers = max(1, math.ceil(st.position_window_time / self.period - 1e-9))
        #: cycles after the last sample a motion may take to come into position (streaming.settle_timeout)
        self.settle_timeout_cycles = max(1, math.ceil(st.settle_timeout / self.period - 1e-9))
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
        #: the clean-up thread of the last stop (SDO quick stop to drives that did not confirm it)
        self._cleanup: threading.Thread | None = None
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
        # a stop is over once its confirmation ran (it may hand slow SDO to a clean-up thread)
        self._wait_for(lambda: self.state not in (LoopState.STOPPING, LoopState.DISABLING)
                       and self._stop_answers is None, timeout)
        if self.state in ENABLED_STATES:
            return
        cleanup = self._cleanup
        if cleanup is not None and cleanup is not threading.current_thread():
            cleanup.join(timeout)  # the quick stop by SDO to drives that did not confirm: one SDO user at a time
        if self.state in (LoopState.BUS_LOST, LoopState.CLOSED) or not self.pacing:
            raise DriveError(f"cannot enable: the servo loop is {self.state.value}"
                             + (f" ({self.fault.message})" if self.fault else ""))
        self.master.enable()
        self._await_heartbeats(timeout)
        actual = self.master.actual_positions_counts()
        with self._cond:
            self._hold_request = [int(c) for c in actual]
        self._wait_for(lambda: self._hold_request is None or not self.pacing, timeout)
        # the SDO sequence confirmed it; wait (bounded) for the cyclic feedback to say so too, so what a caller
        # reads next (TPDO1 statuswords: the state's drives) is not an answer to a SYNC from before the enable
        settle = time.monotonic() + min(timeout, 1.0)
        while self.state in ENABLED_STATES and time.monotonic() < settle and not all(
                Statusword.state(f.statusword) is Cia402State.OPERATION_ENABLED
                for f in self.master.monitor.feedback.values()):
            time.sleep(0.002)
        if self.state not in ENABLED_STATES:
            why = f": {self.fault.message}" if self.fault else ""
            raise DriveError(f"the servo loop did not take over the enabled drives (state {self.state.value}{why})",
                             node_id=self.fault.node_id if self.fault else None)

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
                ages = ", ".join(f"node {n}: " + ("never" if monitor.heartbeats[n].last_seen is None else
                                                  f"{now - monitor.heartbeats[n].last_seen:.3f} s ago") for n in stale)
                raise DriveError(f"cannot enable: no recent heartbeat (consumer timeout "
                                 f"{monitor.heartbeat_timeout:g} s; last seen {ages})", node_id=stale[0])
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

    def splice(self, run: MotionRun, after: int, tail: SampledTrajectory, timeout: float = 1.0,
               wait: bool = True) -> SpliceRequest:
        """Replace the samples of the running ``run`` after sample ``after`` by ``tail`` (tail sample 0 goes out
        one period after sample ``after``), checked like a motion before it is handed over (limits; its first
        setpoint one cycle from sample ``after``: raises SafetyError). Returns the request once the loop
        answered: ``accepted`` False if sample ``after`` + 1 had gone out already or the run is over (then
        nothing changed). The motions queued behind ``run`` are dropped when it is accepted. ``wait`` False:
        return at once (``done`` is set when the loop answered)."""
        req = SpliceRequest(after, splice_motion(run.prepared, after, tail, self.profile))
        with self._cond:
            if self._motion is not run or run.done:
                req.reason = "the motion is not running"
                req.done.set()
                return req
            run.splice_request = req
        return self.await_splice(run, req, timeout) if wait else req

    def await_splice(self, run: MotionRun, req: SpliceRequest, timeout: float = 1.0) -> SpliceRequest:
        """Wait for the loop's answer to a splice handed over with ``wait=False``; one not taken within
        ``timeout`` s is withdrawn (never taken later) and refused."""
        if not req.done.wait(timeout):
            with self._cond:
                if run.splice_request is req:
                    run.splice_request = None
                    req.reason = "the servo loop did not answer"
                    req.done.set()
        req.done.wait(timeout)
        return req

    def wait_idle(self, timeout: float) -> bool:
        """Wait until no motion runs or waits (a stop's confirmation included); True if so within ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while self.busy and time.monotonic() < deadline:
            time.sleep(0.002)
        return not self.busy

    @property
    def motion(self) -> MotionRun | None:
        """The running motion (None while holding or stopped)."""
        return self._motion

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

    def silent_nodes(self) -> list[int]:
        """Drives whose TPDO1 answers are missing for the whole feedback window (dead, unplugged)."""
        return self._watch.silent_nodes()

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
