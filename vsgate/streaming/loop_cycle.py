"""The servo loop's own thread: one cycle every period (requests, supervision, frames, hand-over,
stopping, bus loss). :class:`LoopCycle` is the half of :class:`vsgate.streaming.servo_loop.ServoLoop`
that runs in the loop thread; ServoLoop's constructor sets every attribute it uses, and its public
methods (other threads) only leave requests that :meth:`LoopCycle._take_requests` takes at the start
of a cycle. See :mod:`vsgate.streaming.servo_loop` for the cycle and the policies.
"""
from __future__ import annotations

import enum
import logging
import sys
import threading

import can

from drivers.cia402_monitor import DriveFault
from drivers.cia402_objects import RPDO1_STRUCT, Cia402State, Controlword, Statusword, rpdo1_cob_id
from vsgate.streaming.motion_run import MotionRun
from vsgate.streaming.realtime import realtime_on
from vsgate.streaming.stats import StreamEvent

log = logging.getLogger(__name__)

#: states that confirm a drive has stopped after a quick stop
STOPPED_STATES = (Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED,
                  Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT)


class LoopState(str, enum.Enum):
    """What the loop sends each period (see :mod:`vsgate.streaming.servo_loop`)."""

    STOPPED = "stopped"
    HOLDING = "holding"
    MOVING = "moving"
    STOPPING = "stopping"
    DISABLING = "disabling"
    BUS_LOST = "bus_lost"
    CLOSED = "closed"


ENABLED_STATES = (LoopState.HOLDING, LoopState.MOVING)

#: the GIL switch interval while a real-time loop runs, as a fraction of its period: the loop thread woken
#: for its cycle waits this long for a thread running Python code to hand the GIL over (CPython's default,
#: 5 ms, is more than a 4 ms period; at 0.05 a wake-up waits at most 0.2 ms of a 4 ms period for it)
GIL_SWITCH_FRACTION = 0.05


def rpdo1_frame(node_id: int) -> can.Message:
    """An RPDO1 frame for ``node_id``, refilled in place every cycle (every python-can backend copies on send)."""
    return can.Message(arbitration_id=rpdo1_cob_id(node_id), data=bytes(RPDO1_STRUCT.size), is_extended_id=False)


_switch_lock = threading.Lock()
_switch_users: list[float] = []  # the intervals asked for by the real-time loops running in this process
_switch_before: list[float] = []  # the process's interval before the first of them


def _short_switch_interval(interval: float | None) -> None:
    """A real-time loop starts (``interval``: the GIL switch interval it wants, s) or ends (None): the
    process's interval is the shortest asked for while any runs, and what it was before once none does."""
    with _switch_lock:
        if interval is not None:
            if not _switch_users:
                _switch_before[:] = [sys.getswitchinterval()]
            _switch_users.append(interval)
        elif _switch_users:
            _switch_users.pop()  # every loop asks for the same fraction of its period: any one entry will do
        if _switch_users:
            sys.setswitchinterval(min(_switch_before[0], *_switch_users))
        elif _switch_before:
            sys.setswitchinterval(_switch_before.pop())


class LoopCycle:
    """The loop-thread half of :class:`ServoLoop` (see the module docstring)."""

    def _main(self) -> None:
        self.thread_ident = threading.get_ident()
        rt, note, restore = realtime_on(self.rt_priority) if self.realtime else (False, "realtime off", None)
        self.realtime_note = (note, rt)
        threshold = self.overrun_threshold * self.period
        if rt:  # process-wide; put back when the last real-time loop of the process ends
            _short_switch_interval(GIL_SWITCH_FRACTION * self.period)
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
                self.next_cycle_at = deadline
        except BaseException as exc:  # a bug or a failing injected sleep: quick stop, then the loop dies silent
            log.exception("servo loop died")
            cause = DriveFault("internal_error", None, None,
                               f"servo loop died: {type(exc).__name__}: {exc}", self.clock())
            self._die(cause)
        finally:
            if restore is not None:
                restore()
                _short_switch_interval(None)
            with self._cond:
                if self.state is not LoopState.BUS_LOST:
                    self.state = LoopState.CLOSED
                self._cond.notify_all()

    def _cycle(self, now: float, late: float, overrun: bool) -> None:
        if self.state is LoopState.BUS_LOST:
            return
        self._take_requests(now)
        self._supervise(now)
        self._complete_motion(now)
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
                self._following.restart()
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
            if self._motion is not None and self._motion.splice_request is not None:
                self._take_splice(self._motion, now)

    def _take_splice(self, run: MotionRun, now: float) -> None:
        """A re-timed rest for the running motion: taken if sample ``after`` + 1 has not gone out yet (the
        samples up to it are the same); the motions queued behind it are dropped (they started where it
        used to end)."""
        req, run.splice_request = run.splice_request, None
        if req.pick is not None and self.state is LoopState.MOVING:
            verdict = req.pick(run)  # a path stop from the stop table, for the sample sent last
            if verdict is False:  # none at hand: never a wait, the quick stop in this very cycle
                self._begin_stop(DriveFault("stop_requested", None, None, req.reason, now))
            if not verdict:
                req.done.set()
                return
        req.accepted = self.state is LoopState.MOVING and req.prepared is not None and run.sample <= req.after
        if req.accepted:
            run.prepared = req.prepared
            run.splices += 1
            self._cancel_queued(DriveFault("stop_requested", None, None,
                                           "dropped: the motion before it was re-timed", now))
        else:
            req.reason = (f"sample {run.sample} already sent" if self.state is LoopState.MOVING
                          else f"the servo loop is {self.state.value}")
        req.done.set()

    def _begin_motion(self, run: MotionRun) -> None:
        run.rx_before = self._rx_count()
        run.send_errors_before = self.send_errors
        run.first_sync = self.syncs_sent + 1
        run.started = True
        self._motion = run
        self._watch.reset_peak()
        self._following.reset_peak()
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
        run = self._motion
        first = run.first_sync if run is not None and self.state is LoopState.MOVING else 0
        following = self._following.check(now, self.syncs_sent, self.held, first) if enabled else None
        cause = cause or fb or following
        if cause is None:
            self._lost_reported.intersection_update(
                {n for n, m in zip(self.node_ids, self._watch.missing) if m > 0})
            return
        if enabled:
            self._begin_stop(cause)
        elif cause.kind == "feedback_lost" and cause.node_id not in self._lost_reported:
            self._lost_reported.add(cause.node_id)  # reported once while stopped, until it answers again
            if self._stop_under_way():
                return  # part of the stop's outcome (its result names the unconfirmed drives): not a new fault
            self._set_fault(cause)
            self._emit(None, StreamEvent("fault", 0, cause.message, cause))

    def _stop_under_way(self) -> bool:
        """A quick stop whose motion has not had its result yet (frames, confirmation or SDO clean-up)."""
        cleanup = self._cleanup
        return (self.state is LoopState.STOPPING or self._stop_answers is not None
                or (cleanup is not None and cleanup.is_alive()))

    def _begin_stop(self, cause: DriveFault) -> None:
        """Quick stop from this cycle on; the event goes out now, before any frame or clean-up."""
        self._stop_cause = cause
        self._countdown = self.stop_cycles
        self._stop_answers = [f.count for f in self._watch.feedback]
        self._lost_reported.update(self._watch.silent_nodes())  # this stop's fault names them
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
        if self._latched is not None:
            self._following.latched(self.syncs_sent, self._latched)
        with self._cond:
            if self.state in (LoopState.STOPPING, LoopState.DISABLING):
                self._countdown -= 1
                if self._countdown <= 0:
                    self._set_state(LoopState.STOPPED)

    def _complete_motion(self, now: float) -> None:
        """A motion whose last sample is out ends once the answers to its last SYNC passed supervision:
        right away when the next motion is waiting (which then takes over in this very cycle, without a
        gap); else after at least its settle cycles, once every joint has been in position
        (:meth:`FollowingWatch.in_position`) for ``position_window_time``, or as a ``not_in_position``
        fault (quick stop) when that has not happened ``settle_timeout`` after the last sample."""
        run = self._motion
        if self.state is not LoopState.MOVING or not run.last_sample_sent:
            return
        with self._cond:
            if not self._queue and run.cycles < run.total:
                return
            if not self._queue and not self._following.in_position(self.position_answers):
                if run.cycles - (run.prepared.n_samples - run.first) >= self.settle_timeout_cycles:
                    self._begin_stop(self._not_in_position(now))
                return
            self._finish(run, None)
            self._set_state(LoopState.HOLDING)
            if self._queue:
                nxt = self._queue.popleft()
                nxt.follow_on(self.held)
                self._begin_motion(nxt)

    def _not_in_position(self, now: float) -> DriveFault:
        st = self.profile.streaming
        errors = self._following.final_errors(self.held, self._watch.positions())
        worst = max(range(len(errors)), key=lambda j: errors[j])
        per_joint = ", ".join(f"{name} {e:.3g} rad" + (" OUT" if e > st.position_window else "")
                              for name, e in zip(self.profile.joint_names, errors))
        return DriveFault("not_in_position", self.node_ids[worst], None,
                          f"not in position {self.settle_timeout_cycles * self.period:g} s after the last setpoint "
                          f"(streaming.position_window {st.position_window:g} rad for position_window_time "
                          f"{st.position_window_time:g} s): final error per joint: {per_joint}", now)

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
            self._cond.notify_all()
            return
        self._cleanup = threading.Thread(target=self._clean_up, args=(runs, cause, stopped, unconfirmed),
                                         name="vsgate-quick-stop-sdo", daemon=True)
        self._cleanup.start()
        self._cond.notify_all()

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
                    peak=list(self._following.peak) if run.started else [0.0] * len(self.node_ids),
                    final_error=(self._following.final_errors(self.held, self._watch.positions())
                                 if run.started and self.held else None),
                    drive_peak=self._watch.drive_peaks() if run.started else None,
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
        run = None if self._stop_under_way() else self._motion  # a stopping run had its fault event already
        self._emit(run, StreamEvent("fault", run.cycles if run else 0, cause.message, cause))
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
            # at the default verbosity of every command (WARNING): a fault is never only in an event
            log.warning("fault: %s (node %s): %s", cause.kind, cause.node_id, cause.message)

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

