"""Cyclic synchronous position (CSP) streaming of a sampled trajectory to the arm's CiA 402 drives.

Use::

    master = Cia402Master(bus, profile); master.boot(); master.enable()
    streamer = Streamer(master)
    result = streamer.run(SampledTrajectory(q, profile.servo_period))   # blocking
    # or: handle = streamer.start(traj); handle.progress; handle.events.get(); handle.stop(); handle.wait()

One streamer serves one master; it runs one trajectory at a time (a second
``run``/``start`` while one is active raises :class:`DriveError`), and can be
reused for any number of trajectories. ``run`` may be called from any thread
(the Zenoh gateway and the replay tool call it from a worker thread);
``stop()`` is safe from any thread.

Before the first frame (any failure raises, nothing is sent):
shape and period (must equal the profile's servo period, which is what 0x60C2
holds); rad -> counts once (``DriveMapping.to_counts``); every setpoint within
the position limits (the 0x607D counts) and every finite-difference velocity
within the velocity limit × (1 + 1e-3); the worst-case bus load
(:mod:`vsgate.streaming.busload`); every drive OPERATION ENABLED and NMT operational;
the first setpoint within ``streaming.start_tolerance`` of the actual position
(and within one cycle at the velocity limit). All RPDO1 payloads of the
trajectory are then built into one buffer (controlword 0x000F + target
counts, 6 bytes each), so a cycle only copies 6 prepared bytes into each of
six prebuilt ``can.Message`` objects and sends them raw on the python-can bus
(canopen's PDO API is kept for configuration; it would encode per variable).

A cycle, every ``period`` s on an absolute-deadline schedule of ``clock``:

1. supervision: the flags the notifier-thread callbacks set since the last
   cycle (EMCY, heartbeat lost / not operational, statusword fault bit 3,
   following-error bit 13) and the TPDO1 answers to the previous SYNC (missing
   for ``feedback_timeout`` = lost; a statusword no longer showing operation
   enabled, e.g. a drive-internal stop without EMCY; following error
   measured); a stop request.
2. RPDO1 to every drive (controlword + target of this cycle's sample), **then**
   SYNC. The order matters: in CSP a drive latches the last received 0x607A on
   SYNC, so the targets must be on the bus before the SYNC that latches them;
   the drives answer the SYNC with TPDO1 (statusword + position actual), read
   at the start of the next cycle.
3. sleep until the next deadline.

Overrun policy: a cycle that starts more than ``overrun_threshold`` · period
after its deadline is counted as an overrun and the schedule is re-anchored at
that moment (next deadline = now + period): the trajectory clock advances by
cycles, not by wall time. A late cycle sends the *next* sample, never skips
one, and there is no catch-up burst, so each SYNC moves a drive by one sample
step (≤ velocity limit × period) and consecutive SYNCs are at least
(1 - overrun_threshold) · period apart. Late cycles slow the motion down; they
never make it faster.

After the last sample, ``settle_cycles`` more cycles repeat it (the drives
catch up, final positions are read); then SYNC stops and the drives stay in
OPERATION ENABLED holding the last target.

Stopping (fault, bus send error, ``stop()``, or an exception inside the cycle
such as KeyboardInterrupt, which is re-raised after the stop): in the same cycle, every drive
gets RPDO1 with controlword quick stop (0x0002) and its last latched target,
then SYNC, repeated for ``stop_cycles`` cycles; no further setpoints are sent
to any drive. Drives whose statusword does not confirm (quick stop active,
switch on disabled, fault reaction active, fault) also get the quick stop by
SDO. The result names the cause (kind, node, code). ``master.enable()``
(fault reset where needed, then re-enable) makes the arm ready again.

Recording: ``recorder`` (a ``can.Listener`` or a callable taking a
``can.Message``) gets a copy of every frame the streamer sends (``is_rx`` False,
``timestamp`` = ``time.time()``) and, through the master's notifier, every frame
received during a run (``is_rx`` True, timestamped by the bus backend).

Real time: the cycle thread asks for SCHED_FIFO (``os.sched_setscheduler``)
during a run and restores its policy after; if the OS refuses, the run goes on
with normal scheduling and ``stats.realtime_note`` (and a 'started' event) say so.
"""
from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
from dataclasses import dataclass
from typing import Callable

import can
import numpy as np

from drivers.cia402_monitor import DriveFault
from drivers.cia402_objects import (
    RPDO1_STRUCT,
    Cia402State,
    Controlword,
    NmtState,
    Statusword,
    Sync,
    TargetPosition,
    rpdo1_cob_id,
)
from drivers.master import Cia402Master
from vsgate.streaming.busload import BusLoad, check_bus_load
from vsgate.errors import DriveError, SafetyError
from vsgate.planner.samples import SampledTrajectory
from vsgate.streaming.checks import as_trajectory, check_limits, check_shape, check_start, to_counts
from vsgate.streaming.stats import ExecutionResult, Progress, RunStats, StreamEvent, lateness_percentiles

log = logging.getLogger(__name__)

Clock = Callable[[], float]
Sleep = Callable[[float], None]

#: statusword mask / pattern of OPERATION ENABLED, checked on every TPDO1 during motion
ENABLED_MASK, ENABLED_PATTERN = Cia402State.OPERATION_ENABLED.value

#: states that confirm a drive has stopped after a quick stop
STOPPED_STATES = (Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED,
                  Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT)


#: RPDO1 payload as a numpy record: controlword (u16), target position (i32), little endian, 6 bytes
RPDO1_DTYPE = np.dtype([("controlword", "<u2"), ("target", "<i4")])
assert RPDO1_DTYPE.itemsize == RPDO1_STRUCT.size


@dataclass(frozen=True)
class PreparedTrajectory:
    """A checked trajectory and its ready-to-send RPDO1 payloads.

    ``payloads`` holds, for sample k and joint j, the 6-byte RPDO1 payload (controlword 0x000F, target
    counts) at offset (k · dof + j) · 6: one contiguous buffer (6 bytes per setpoint, not one Python object
    per frame, so long trajectories stay small). ``counts`` (n_samples, dof) are the targets.
    """

    trajectory: SampledTrajectory
    counts: np.ndarray
    payloads: bytes
    bus_load: BusLoad
    actual_counts: np.ndarray

    @property
    def n_samples(self) -> int:
        return int(self.counts.shape[0])


def _rpdo1(node_id: int, controlword: int, target: int) -> can.Message:
    return can.Message(arbitration_id=rpdo1_cob_id(node_id), data=RPDO1_STRUCT.pack(controlword, target),
                       is_extended_id=False)


def build_payloads(counts: np.ndarray) -> bytes:
    """RPDO1 payloads (controlword enable operation 0x000F, target position) for every sample and drive."""
    if counts.size and (counts.min() < TargetPosition.MIN or counts.max() > TargetPosition.MAX):
        raise SafetyError("trajectory refused: a target position does not fit 0x607A (INTEGER32 counts)")
    rec = np.empty(counts.shape, dtype=RPDO1_DTYPE)
    rec["controlword"] = Controlword.ENABLE_OPERATION
    rec["target"] = counts
    return rec.tobytes()


def _realtime_on(priority: int) -> tuple[bool, str, Callable[[], None] | None]:
    if not hasattr(os, "sched_setscheduler"):
        return False, "SCHED_FIFO not available on this OS; normal scheduling", None
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        return False, f"SCHED_FIFO refused by the OS ({exc}); normal scheduling", None

    def restore() -> None:
        try:
            os.sched_setscheduler(0, policy, param)
        except OSError:  # pragma: no cover - restoring our own previous policy does not fail in practice
            log.warning("could not restore the scheduling policy of the streamer thread")

    return True, f"SCHED_FIFO priority {priority}", restore


class StreamRun:
    """A run in a background thread (from :meth:`Streamer.start`).

    ``events`` is a queue of :class:`StreamEvent` ('started', 'fault', 'stopped', 'finished'; the last one
    carries the result and comes after the streamer is free again, so its listener may start the next run);
    ``progress`` is live; ``stop()`` requests a stop; ``wait()`` returns the result.
    """

    def __init__(self, streamer: "Streamer", prepared: PreparedTrajectory):
        self._streamer = streamer
        self._prepared = prepared
        self.events: "queue.Queue[StreamEvent]" = queue.Queue()
        self.result: ExecutionResult | None = None
        self.error: BaseException | None = None
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._main, name="vsgate-streamer", daemon=True)

    def _main(self) -> None:
        try:
            self.result = self._streamer._execute(self._prepared, self.events)
        except BaseException as exc:  # reported through wait(); the drives were quick-stopped (see _execute)
            self.error = exc
            # the run still has a result (cause: the exception): listeners get their 'finished' event
            self.result = getattr(exc, "execution_result", None)
            log.exception("streamer thread failed")
        finally:
            self._streamer._release()
        try:
            if self.result is not None:
                self._streamer._emit_finished(self.result, self.events)
        finally:
            self._done.set()

    @property
    def progress(self) -> Progress:
        return self._streamer.progress

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def stop(self, reason: str = "stop requested") -> None:
        self._streamer.stop(reason)

    def wait(self, timeout: float | None = None) -> ExecutionResult | None:
        """The result once the run has ended (None if still running after ``timeout`` s); re-raises an
        unexpected error of the streamer thread."""
        if not self._done.wait(timeout):
            return None
        if self.error is not None:
            raise self.error
        return self.result


class Streamer:
    """Streams trajectories to ``master``'s drives (see the module docstring for the cycle and policies).

    clock: monotonic seconds; defaults to (and must be) the master's clock, which stamps the supervision.
    sleep: blocking sleep (s); inject both for deterministic tests.
    settle_cycles: cycles repeating the last sample after the trajectory.
    stop_cycles: cycles of quick-stop frames + SYNC on a stop.
    overrun_threshold: lateness (fraction of the period) above which a cycle is an overrun.
    feedback_timeout: s without TPDO1 from a drive before its feedback counts as lost
        (default: the profile's ``streaming.feedback_timeout``).
    send_timeout: s a frame may wait for bus buffer space (default: one period).
    realtime / rt_priority: ask for SCHED_FIFO at this priority during a run.
    recorder: ``can.Listener`` or callable getting every frame sent and received during a run.
    on_event: callable getting every :class:`StreamEvent` (called in the streaming thread: keep it short).
    """

    def __init__(self, master: Cia402Master, *, clock: Clock | None = None, sleep: Sleep = time.sleep,
                 settle_cycles: int = 5, stop_cycles: int = 3, overrun_threshold: float = 0.1,
                 feedback_timeout: float | None = None, send_timeout: float | None = None, realtime: bool = True,
                 rt_priority: int = 80, recorder: can.Listener | Callable[[can.Message], None] | None = None,
                 on_event: Callable[[StreamEvent], None] | None = None):
        self.master = master
        self.profile = master.profile
        self.clock = clock or master.clock
        self.sleep = sleep
        self.settle_cycles = int(settle_cycles)
        self.stop_cycles = max(1, int(stop_cycles))
        self.overrun_threshold = float(overrun_threshold)
        #: None: the profile's ``streaming.feedback_timeout`` (0.1 s by default; ~3 periods on a real-time host)
        self.feedback_timeout = None if feedback_timeout is None else float(feedback_timeout)
        self.send_timeout = send_timeout
        self.realtime = realtime
        self.rt_priority = rt_priority
        self.recorder = recorder
        self.on_event = on_event
        self.node_ids = tuple(d.node_id for d in self.profile.drives)
        self._sync = can.Message(arbitration_id=Sync.COB_ID, data=b"", is_extended_id=False)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._stop_reason = ""
        self._cycle = 0
        self._total = 0
        self._running = False
        #: SYNC frames sent by this streamer so far (all runs)
        self.syncs_sent = 0
        #: calls of the recorder that raised (they are logged once and otherwise ignored)
        self.recorder_errors = 0

    # ------------------------------------------------------------------ public API

    @property
    def progress(self) -> Progress:
        return Progress(cycle=self._cycle, total=self._total, running=self._running)

    @property
    def busy(self) -> bool:
        return self._lock.locked()

    def stop(self, reason: str = "stop requested") -> bool:
        """Request a stop (thread-safe). The running cycle quick-stops all drives at its next cycle start.
        Returns False if nothing is streaming (then nothing is sent)."""
        self._stop_reason = reason
        self._stop.set()
        return self._running

    def check(self, trajectory) -> SampledTrajectory:
        """The checks that need no bus (shape, period, limits, bus load); raises :class:`SafetyError`."""
        traj = as_trajectory(trajectory)
        check_shape(traj, self.profile)
        check_limits(traj, to_counts(traj, self.profile), self.profile)
        check_bus_load(self.profile, traj.period)
        return traj

    def run(self, trajectory) -> ExecutionResult:
        """Check, then stream ``trajectory`` (a :class:`SampledTrajectory` or anything with ``q`` and
        ``period``) and block until it ends. Raises :class:`SafetyError` / :class:`DriveError` before any
        frame if a check fails; faults during motion end up in the result, not as exceptions."""
        self._acquire()
        try:
            prepared = self._prepare(trajectory)
            result = self._execute(prepared, None)
        finally:
            self._release()
        self._emit_finished(result, None)
        return result

    def start(self, trajectory) -> StreamRun:
        """Like :meth:`run`, but streams in a background thread; checks still happen here, before return."""
        self._acquire()
        try:
            prepared = self._prepare(trajectory)
            handle = StreamRun(self, prepared)
        except BaseException:
            self._release()
            raise
        handle._thread.start()
        return handle

    def feedback_cycles(self, period: float) -> int:
        """Cycles without TPDO1 from a drive after which its feedback counts as lost."""
        timeout = self.feedback_timeout if self.feedback_timeout is not None else self.profile.streaming.feedback_timeout
        return max(2, math.ceil(timeout / period - 1e-9))

    # ------------------------------------------------------------------ preparation

    def _acquire(self) -> None:
        if not self._lock.acquire(blocking=False):
            raise DriveError("a trajectory is already being streamed to these drives; stop it or wait for it")
        self._stop.clear()
        self._stop_reason = ""

    def _release(self) -> None:
        self._running = False
        self._lock.release()

    def _prepare(self, trajectory) -> PreparedTrajectory:
        traj = as_trajectory(trajectory)
        check_shape(traj, self.profile)
        counts = to_counts(traj, self.profile)
        check_limits(traj, counts, self.profile)
        load = check_bus_load(self.profile, traj.period)
        monitor = self.master.monitor
        for drive in self.master.drives:
            hb = monitor.heartbeats[drive.node_id]
            if hb.state != NmtState.OPERATIONAL:
                raise DriveError(f"{drive.who} is not NMT operational (last heartbeat state {hb.state!r}); boot first")
            sw = drive.statusword()
            if Statusword.state(sw) is not Cia402State.OPERATION_ENABLED:
                raise DriveError(f"{drive.who} is not enabled: {Statusword.describe(sw)}; enable the drives first")
        actual = self.master.actual_positions_counts()
        check_start(traj, counts, actual, self.profile)
        return PreparedTrajectory(traj, counts, build_payloads(counts), load, actual)

    # ------------------------------------------------------------------ the cycle

    def _emit(self, events: "queue.Queue[StreamEvent] | None", event: StreamEvent) -> None:
        if events is not None:
            events.put(event)
        if self.on_event is not None:
            try:
                self.on_event(event)
            except Exception:  # a broken observer must not stop a stop
                log.exception("stream event callback failed")

    def _record(self, msg: can.Message) -> None:
        """Hand one frame to the recorder; a failing recorder must stop neither the frames, nor the quick
        stop, nor (as a notifier listener) the reception: its errors are counted and logged once."""
        rec = self.recorder
        try:
            (rec.on_message_received if hasattr(rec, "on_message_received") else rec)(msg)
        except Exception:
            self.recorder_errors += 1
            if self.recorder_errors == 1:
                log.exception("frame recorder failed (further failures not logged)")

    def _record_sent(self, msg: can.Message) -> None:
        self._record(can.Message(timestamp=time.time(), arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                                 is_extended_id=False, is_rx=False))

    def _send(self, msg: can.Message) -> None:
        self.master.bus.send(msg, self._send_timeout)
        if self.recorder is not None:
            self._record_sent(msg)

    def _execute(self, prep: PreparedTrajectory, events: "queue.Queue[StreamEvent] | None") -> ExecutionResult:
        master, monitor = self.master, self.master.monitor
        clock, sleep = self.clock, self.sleep
        period = prep.trajectory.period
        self._send_timeout = period if self.send_timeout is None else self.send_timeout
        n = prep.n_samples
        total = n + self.settle_cycles
        dof = len(self.node_ids)
        feedback = [monitor.feedback[nid] for nid in self.node_ids]
        heartbeats = [monitor.heartbeats[nid] for nid in self.node_ids]
        emcys = [monitor.emcys[nid] for nid in self.node_ids]
        rx_before = sum(f.count for f in feedback) + sum(h.count for h in heartbeats) + sum(e.count for e in emcys)
        counts_per_rad = [abs(d.counts_per_rad) for d in self.profile.drives]
        targets = prep.counts.tolist()
        payloads = memoryview(prep.payloads)
        row_bytes = dof * RPDO1_STRUCT.size
        # one RPDO1 message per drive, refilled in place every cycle (every backend copies on send)
        rpdos = [_rpdo1(nid, Controlword.ENABLE_OPERATION, 0) for nid in self.node_ids]
        offsets = [j * RPDO1_STRUCT.size for j in range(dof)]
        size = RPDO1_STRUCT.size
        sync = self._sync
        send = self._send
        send_lock = master.network.send_lock
        threshold = self.overrun_threshold * period
        feedback_limit = self.feedback_cycles(period)
        lateness = np.zeros(total + 1)
        seen = [f.count for f in feedback]
        missing = [0] * dof
        peak = [0.0] * dof
        frames_sent = 0
        overruns = 0
        latched = -1  # index of the sample latched by the last SYNC sent
        cause: DriveFault | None = None
        error: BaseException | None = None

        rt, rt_note, rt_restore = _realtime_on(self.rt_priority) if self.realtime else (False, "realtime off", None)
        listener = self._record if self.recorder is not None else None
        if listener is not None:
            master.add_listener(listener)
        self._cycle, self._total, self._running = 0, total, True
        monitor.arm()
        self._emit(events, StreamEvent("started", 0, f"streaming {n} samples every {period * 1e3:g} ms "
                                       f"({rt_note}; bus load {prep.bus_load.load:.1%})"))
        k = 0
        try:
            deadline = clock()
            while True:
                now = clock()
                if now < deadline:
                    sleep(deadline - now)
                    now = clock()
                late = now - deadline
                lateness[k] = late
                if late > threshold:
                    overruns += 1
                    deadline = now  # re-anchor: never a catch-up burst
                # -- supervision: flags from the notifier thread, feedback of the previous SYNC
                if self._stop.is_set():
                    cause = DriveFault("stop_requested", None, None, self._stop_reason or "stop requested", now)
                    break
                cause = monitor.check(now)
                if cause is not None:
                    break
                if k > 0:
                    tgt = targets[latched]
                    for j in range(dof):
                        f = feedback[j]
                        c = f.count
                        if c != seen[j]:
                            seen[j] = c
                            missing[j] = 0
                            err = abs(f.position - tgt[j]) / counts_per_rad[j]
                            if err > peak[j]:
                                peak[j] = err
                            sw = f.statusword
                            if sw & ENABLED_MASK != ENABLED_PATTERN:
                                nid = self.node_ids[j]
                                cause = DriveFault("not_enabled", nid, sw,
                                                   f"node {nid} ({self.profile.joint_names[j]}) left operation "
                                                   f"enabled: {Statusword.describe(sw)}", now)
                                break
                        else:
                            missing[j] += 1
                            if missing[j] >= feedback_limit:
                                nid = self.node_ids[j]
                                cause = DriveFault("feedback_lost", nid, None,
                                                   f"node {nid} ({self.profile.joint_names[j]}): no TPDO1 for "
                                                   f"{missing[j]} SYNCs ({missing[j] * period:.3f} s)", now)
                                break
                    if cause is not None:
                        break
                if k == total:
                    break
                # -- send: targets first, then the SYNC that latches them
                sample = k if k < n else n - 1
                base = sample * row_bytes
                try:
                    with send_lock:
                        for j in range(dof):
                            msg = rpdos[j]
                            o = base + offsets[j]
                            msg.data[:] = payloads[o:o + size]
                            send(msg)
                            frames_sent += 1
                        send(sync)
                        frames_sent += 1
                except can.CanError as exc:
                    cause = DriveFault("bus_error", None, None,
                                       f"sending cycle {k} (sample {sample}) failed: {type(exc).__name__}: {exc}", clock())
                    break
                self.syncs_sent += 1
                latched = sample
                k += 1
                self._cycle = k
                deadline += period
        except BaseException as exc:  # a bug, a failing injected sleep, KeyboardInterrupt: stop, then re-raise
            error = exc
            cause = DriveFault("internal_error", None, None,
                               f"streamer interrupted at cycle {k}: {type(exc).__name__}: {exc}", self.clock())
        finally:
            monitor.disarm()
            stopped: tuple[int, ...] = ()
            unconfirmed: tuple[int, ...] = ()
            send_errors = 0
            if cause is not None:
                self._emit(events, StreamEvent("fault" if cause.kind != "stop_requested" else "stopped", k,
                                               cause.message, cause))
                hold = targets[latched] if latched >= 0 else prep.actual_counts.tolist()
                answers_before = {f.node_id: f.count for f in feedback}
                qs_sent, send_errors = self._quick_stop_all(hold, period)
                frames_sent += qs_sent
                stopped, unconfirmed = self._confirm_stop(answers_before)
            if listener is not None:
                master.remove_listener(listener)
            if rt_restore is not None:
                rt_restore()
            self._running = False

        cycles = k
        p50, p90, p99, pmax = lateness_percentiles(lateness[: k + 1])
        rx_after = sum(f.count for f in feedback) + sum(h.count for h in heartbeats) + sum(e.count for e in emcys)
        final = tuple(float(d.to_rad(f.position)) if f.count else float("nan")
                      for d, f in zip(self.profile.drives, feedback))
        stats = RunStats(
            cycles=cycles, samples_sent=min(cycles, n), n_samples=n, overruns=overruns,
            lateness_p50=p50, lateness_p90=p90, lateness_p99=p99, lateness_max=pmax,
            frames_sent=frames_sent, frames_received=rx_after - rx_before, send_errors=send_errors,
            peak_following_error=tuple(peak), final_positions=final, realtime=rt, realtime_note=rt_note,
            period=period, stop_cause=None if cause is None else cause.to_dict(),
        )
        result = ExecutionResult(completed=cause is None and cycles == total, stats=stats, cause=cause,
                                 stopped_nodes=stopped, unconfirmed_nodes=unconfirmed)
        if error is not None:
            log.error("%s; drives quick-stopped: %s, unconfirmed: %s", cause.message, stopped, unconfirmed)
            try:
                error.execution_result = result  # so a background run can still report how it ended
            except AttributeError:  # pragma: no cover - exceptions without a __dict__
                pass
            raise error
        return result

    def _emit_finished(self, result: ExecutionResult, events: "queue.Queue[StreamEvent] | None") -> None:
        """The 'finished' event, emitted after the streamer is free again (a listener may start the next run)."""
        self._emit(events, StreamEvent("finished", result.stats.cycles,
                                       "completed" if result.completed else result.cause.message,
                                       result.cause, result))

    # ------------------------------------------------------------------ stopping

    def _quick_stop_all(self, hold: list[int], period: float) -> tuple[int, int]:
        """RPDO1 quick stop (hold target) to every drive, then SYNC, for ``stop_cycles`` cycles.
        Every frame is attempted even if others fail. Returns (frames sent, send errors)."""
        msgs = [_rpdo1(nid, Controlword.QUICK_STOP, int(t)) for nid, t in zip(self.node_ids, hold)]
        sent = errors = 0
        deadline = self.clock()
        for _ in range(self.stop_cycles):
            with self.master.network.send_lock:
                for msg in msgs + [self._sync]:
                    try:
                        self._send(msg)
                        sent += 1
                    except Exception as exc:  # noqa: BLE001 - every frame is attempted, whatever the bus says
                        errors += 1
                        log.error("quick stop frame 0x%03X not sent: %s", msg.arbitration_id, exc)
            self.syncs_sent += 1
            deadline += period
            now = self.clock()
            if now < deadline:
                self.sleep(deadline - now)
        return sent, errors

    def _confirm_stop(self, answers_before: dict[int, int]) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """Which drives show a stopped state in a TPDO1 received after the quick stop frames went out
        (``answers_before``: TPDO1 counts before); SDO quick stop and statusword read for the others."""
        monitor = self.master.monitor
        stopped, unconfirmed = [], []
        for drive in self.master.drives:
            f = monitor.feedback[drive.node_id]
            if f.count > answers_before[drive.node_id] and Statusword.state(f.statusword) in STOPPED_STATES:
                stopped.append(drive.node_id)
                continue
            try:
                drive.quick_stop()
                if Statusword.state(drive.statusword()) in STOPPED_STATES:
                    stopped.append(drive.node_id)
                    continue
            except DriveError as exc:
                log.error("%s", exc)
            unconfirmed.append(drive.node_id)
        return tuple(stopped), tuple(unconfirmed)
