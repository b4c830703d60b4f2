"""The servo loop end to end: the master (drivers.master) and the loop (vsgate.streaming.servo_loop) against six
simulated CiA 402 drives (drivers.sim.arm.SimArm) on a python-can virtual bus, real canopen stack on both sides.

Determinism: master, loop and simulated drives share one ManualClock. The loop's injected sleep
(:class:`drivers.sim.clock.Lockstep`) waits until every drive has answered the last SYNC with its TPDO1, then
advances the clock by the requested time and ticks the drives' clock-driven services. The loop runs from the
rig's start to its end, holding between motions; every figure below is counted in cycles of a motion, from its
start. No assertion depends on wall-clock time.
"""
from __future__ import annotations

import dataclasses
import itertools
import threading
import time

import can
import numpy as np
import pytest

from drivers.cia402_objects import RPDO1_STRUCT, Cia402State, Controlword, Statusword
from drivers.sim.clock import Lockstep
from vsgate.errors import DriveError, SafetyError
from vsgate.planner.samples import SampledTrajectory
from vsgate.profile import load_profile
from vsgate.streaming.servo_loop import LoopState
from vsgate.streaming.session import DriveSession

_channels = itertools.count()
STOPPED_SIM_STATES = (Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED,
                      Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT)


@pytest.fixture
def rig(loop_rig):
    return loop_rig


def assert_all_stopped(rig, result) -> None:
    for d in rig.arm:
        assert d.state in STOPPED_SIM_STATES, f"node {d.node_id} still {d.state}"
    assert set(result.stopped_nodes) | set(result.unconfirmed_nodes) == set(rig.loop.node_ids)


def assert_quick_stop_follows(rig, setpoint_cycles: int) -> None:
    """After exactly ``setpoint_cycles`` cycles of setpoints (6 RPDO1 + SYNC each), the next frames are a quick stop
    (controlword 0x0002) to every drive, then SYNC; no setpoint with controlword 0x000F follows."""
    sent = rig.sent_frames()
    dof = rig.profile.dof
    head, tail = sent[: setpoint_cycles * (dof + 1)], sent[setpoint_cycles * (dof + 1):]
    assert sum(m.arbitration_id == 0x80 for m in head) == setpoint_cycles
    assert all(RPDO1_STRUCT.unpack(bytes(m.data))[0] == Controlword.ENABLE_OPERATION for m in head if m.arbitration_id != 0x80)
    first = tail[: dof + 1]
    assert [m.arbitration_id for m in first] == [0x200 + n for n in rig.loop.node_ids] + [0x80]
    assert all(RPDO1_STRUCT.unpack(bytes(m.data))[0] == Controlword.QUICK_STOP for m in first[:dof])
    assert not any(m.arbitration_id != 0x80 and RPDO1_STRUCT.unpack(bytes(m.data))[0] != Controlword.QUICK_STOP
                   for m in tail)


# --------------------------------------------------------------------------- streaming

def test_every_drive_latches_every_setpoint_in_order_one_per_sync(rig):
    traj = rig.quintic([0.2, -0.15, 0.1, 0.3, -0.3, 0.25])
    expected = rig.expected_counts(traj)
    result = rig.run(traj)
    assert result.completed and result.cause is None and result.stats.stop_cause is None
    n, settle = traj.n_samples, rig.loop.settle_cycles
    st = result.stats
    assert st.cycles == n + settle and st.samples_sent == n and st.overruns == 0
    assert st.frames_sent == (n + settle) * 7
    assert st.frames_received >= (n + settle) * 6  # one TPDO1 per drive per SYNC (+ heartbeats)
    for j, node in enumerate(rig.loop.node_ids):
        log = rig.latch_log(node)[: n + settle]  # the motion's cycles (the loop goes on holding after it)
        assert [e.counts for e in log] == expected[:, j].tolist() + [expected[-1, j]] * settle
        assert [e.sync_count for e in log] == list(range(log[0].sync_count, log[0].sync_count + n + settle))
        assert all(e.fresh for e in log)
        assert rig.drive(node).refused_targets == []
    # following error: the sim lags (25 Hz loop) but stays far inside the 0.1 rad window
    assert all(0.0 < e < 0.05 for e in st.peak_following_error)
    np.testing.assert_allclose(st.final_positions, traj.q[-1], atol=2e-3)
    # frame order within every cycle: six RPDO1 (joint order) then the SYNC that latches them
    ids = [m.arbitration_id for m in rig.sent_frames()]
    assert ids == ([0x200 + n for n in rig.loop.node_ids] + [0x80]) * (n + settle)


def test_the_loop_runs_motion_after_motion_and_the_drives_stay_enabled(rig):
    r1 = rig.run(rig.quintic([0.1] * 6, duration=0.2))
    r2 = rig.run(rig.quintic([-0.1] * 6, duration=0.2))
    assert r1.completed and r2.completed
    assert all(d.state is Cia402State.OPERATION_ENABLED for d in rig.arm)


def test_overrun_counts_and_never_skips_a_sample(rig):
    traj = rig.quintic([0.2] * 6)
    period = traj.period
    rig.lockstep.at(30, lambda: rig.clock.advance(3 * period))  # the machine stalls for 3 cycles
    result = rig.run(traj)
    assert result.completed
    assert result.stats.overruns == 1  # re-anchored: no catch-up cycles that are late too
    assert result.stats.lateness_max == pytest.approx(3 * period)
    expected = rig.expected_counts(traj)
    for j, node in enumerate(rig.loop.node_ids):
        assert rig.latched(node)[: traj.n_samples] == expected[:, j].tolist()


def test_background_run_reports_progress_and_events(rig):
    traj = rig.quintic([0.1] * 6, duration=0.2)
    seen = []
    progress_mid = []
    rig.lockstep.at(25, lambda: progress_mid.append(rig.loop.progress))
    handle = rig.submit(traj)
    result = handle.wait(30.0)
    assert result is not None and result.completed
    while not handle.events.empty():
        seen.append(handle.events.get_nowait().kind)
    assert seen == ["started", "finished"]
    assert progress_mid[0].cycle == 25 and progress_mid[0].running
    assert 0.0 < progress_mid[0].fraction < 1.0
    assert not rig.loop.busy


def test_finished_event_comes_when_the_loop_is_free_again(rig):
    busy_at_finish = []
    rig.loop.on_event = lambda e: busy_at_finish.append(rig.loop.busy) if e.kind == "finished" else None
    assert rig.run(rig.quintic([0.05] * 6, duration=0.1)).completed
    handle = rig.submit(rig.quintic([-0.05] * 6, duration=0.1))
    assert handle.wait(30.0).completed
    assert busy_at_finish == [False, False]


def test_a_motion_that_does_not_start_where_the_running_one_ends_is_refused(rig):
    traj = rig.quintic([0.1] * 6, duration=0.2)
    errors = []

    def try_second():
        try:
            rig.loop.submit(traj)
        except SafetyError as exc:
            errors.append(str(exc))

    rig.lockstep.at(5, try_second)
    assert rig.run(traj).completed
    assert errors and "start_tolerance" in errors[0]


def test_a_motion_that_starts_where_the_previous_one_ends_follows_with_no_gap_cycle(rig):
    first = rig.quintic([0.1, -0.1, 0.1, 0.1, -0.1, 0.1], duration=0.2)
    back = SampledTrajectory(first.q[::-1].copy(), first.period)
    runs = []
    rig.lockstep.at(5, lambda: runs.append(rig.loop.submit(back)))  # handed over while the first one moves
    r1 = rig.run(first)
    r2 = runs[0].wait(30.0)
    assert r1.completed and r2.completed
    n = first.n_samples
    assert r1.stats.cycles == n  # no settle cycles: the next motion took over right after the last sample
    assert r2.stats.cycles == n - 1 + rig.loop.settle_cycles  # its sample 0 (= the end of the first) not repeated
    expected = np.concatenate([rig.expected_counts(first), rig.expected_counts(back)[1:]])
    for j, node in enumerate(rig.loop.node_ids):
        log = rig.latch_log(node)
        assert [e.counts for e in log[: 2 * n - 1]] == expected[:, j].tolist()
        syncs = [e.sync_count for e in log[: 2 * n - 1]]
        assert syncs == list(range(syncs[0], syncs[0] + 2 * n - 1))  # one SYNC per setpoint, none in between


# --------------------------------------------------------------------------- faults during motion

def test_emcy_quick_stops_all_drives_within_one_cycle_and_reset_recovers(rig):
    def fault():
        rig.drive(3).inject_fault(0x2310)
        assert rig.master.monitor.emcys[3].count or _wait(lambda: rig.master.monitor.emcys[3].count > 0)

    rig.lockstep.at(20, fault)
    result = rig.run(rig.quintic([0.2] * 6))
    assert not result.completed
    assert (result.cause.kind, result.cause.node_id, result.cause.code) == ("emcy", 3, 0x2310)
    assert result.stats.stop_cause == result.cause.to_dict()
    assert "node 3" in result.cause.message and "0x2310" in result.cause.message
    assert result.stats.samples_sent == 20
    assert_quick_stop_follows(rig, 20)
    assert_all_stopped(rig, result)
    for node in rig.loop.node_ids:
        assert len(rig.latched(node)) == 20  # nothing latched after the fault
    assert rig.drive(3).state in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE)
    # recovery: fault reset + re-enable, then a new trajectory runs
    rig.loop.enable()
    assert all(d.state is Cia402State.OPERATION_ENABLED for d in rig.arm)
    assert rig.run(rig.quintic([-0.1] * 6, duration=0.2)).completed


def test_statusword_fault_bit_without_emcy_stops_the_arm(rig):
    rig.drive(2).drop_frames(lambda cid, data: cid == 0x82)  # its EMCY never reaches the gateway
    rig.lockstep.at(15, lambda: rig.drive(2).inject_fault(0x4310))
    result = rig.run(rig.quintic([0.2] * 6))
    assert result.cause.kind == "fault_bit" and result.cause.node_id == 2
    assert Statusword.state(result.cause.code) in (Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT)
    # the TPDO1 showing the fault answers SYNC 16: seen at the start of cycle 16
    assert result.stats.samples_sent == 16
    assert_quick_stop_follows(rig, 16)
    assert_all_stopped(rig, result)
    rig.drive(2).clear_drops()
    rig.loop.enable()
    assert rig.run(rig.quintic([0.05] * 6, duration=0.1)).completed


def test_following_error_bit_stops_the_arm(make_loop_rig):
    base = load_profile("ur10")
    profile = dataclasses.replace(base, streaming=dataclasses.replace(base.streaming, following_error_window=0.002))
    rig = make_loop_rig(profile)
    rig.drive(3).drop_frames(lambda cid, data: cid == 0x83)  # keep the EMCY 0x8611 away: bit 13 must do it
    delta = np.zeros(6)
    delta[2] = 0.3  # only the elbow (node 3) moves
    result = rig.run(rig.quintic(delta))
    assert result.cause.kind == "following_error" and result.cause.node_id == 3
    assert result.cause.code & Statusword.FOLLOWING_ERROR_BIT
    assert 0 < result.stats.samples_sent < 101
    assert_quick_stop_follows(rig, result.stats.samples_sent)
    assert_all_stopped(rig, result)


def test_drive_leaving_operation_enabled_without_emcy_stops_the_arm(rig):
    # someone disables drive 2 (controlword 0x0000 by SDO): no fault bit, no EMCY, just another state
    rig.lockstep.at(18, lambda: rig.master.drives[1].write_controlword(0x0000))
    result = rig.run(rig.quintic([0.2] * 6))
    assert result.cause.kind == "not_enabled" and result.cause.node_id == 2
    assert Statusword.state(result.cause.code) is Cia402State.SWITCH_ON_DISABLED
    assert "switch on disabled" in result.cause.message
    assert result.stats.samples_sent == 19  # the TPDO1 answering SYNC 19 shows it
    assert_quick_stop_follows(rig, 19)
    assert_all_stopped(rig, result)


def test_heartbeat_loss_stops_the_arm(rig):
    rig.lockstep.at(10, lambda: rig.drive(4).drop_frames(lambda cid, data: cid == 0x704))
    traj = rig.quintic([0.3] * 6, duration=1.0)
    result = rig.run(traj)
    assert result.cause.kind == "heartbeat_lost" and result.cause.node_id == 4
    timeout_cycles = rig.profile.streaming.heartbeat_timeout / traj.period
    hb_cycles = rig.profile.streaming.heartbeat_period / traj.period
    # the last heartbeat came at most one heartbeat period before the drop (cycle 10); detected once the
    # consumer time since then is over
    assert 10 - hb_cycles + timeout_cycles <= result.stats.samples_sent <= 10 + timeout_cycles + 1
    assert_quick_stop_follows(rig, result.stats.samples_sent)
    assert_all_stopped(rig, result)


def test_silent_drive_is_detected_by_missing_feedback(rig):
    def silence():
        rig.drive(5).go_silent()
        rig.lockstep.skip.add(5)

    rig.lockstep.at(10, silence)
    # a motion shorter than the following window: silence while the target moves beyond the window from the
    # last answer stops the arm before the timeout (tests/test_following_supervision.py)
    result = rig.run(rig.quintic([0.08] * 6))
    assert result.cause.kind == "feedback_lost" and result.cause.node_id == 5
    limit = rig.loop.feedback_cycles(rig.profile.servo_period)
    assert limit == round(rig.profile.streaming.feedback_timeout / rig.profile.servo_period)
    assert result.stats.samples_sent == 10 + limit
    assert_quick_stop_follows(rig, 10 + limit)
    # the silent drive still receives: it quick-stops too, it just cannot confirm
    assert_all_stopped(rig, result)
    assert 5 in result.unconfirmed_nodes
    rig.drive(5).go_silent(False)
    rig.lockstep.skip.clear()
    rig.lockstep.attach_loop(rig.loop)  # drive 5 answered fewer SYNCs than the others: count from here
    rig.loop.enable()
    assert rig.run(rig.quintic([0.05] * 6, duration=0.1)).completed


def test_bus_send_error_stops_the_arm(rig):
    """A receiver on the bus stalls (its queue is full): python-can's send times out with CanOperationError and
    the arm stops. Every frame the master sends has a timeout (the gateway heartbeat once had none: its send
    then held the servo loop's thread for ever, which hung this test under load)."""
    stall = {}

    def stall_bus():
        # no clock-driven sends from this thread while stalled: the simulated drives send without a timeout
        rig.lockstep.ticking = False
        rig.lockstep.skip.update(rig.loop.node_ids)  # answers are stuck behind the stalled receiver
        stall["bus"] = can.Bus(interface="virtual", channel=rig.master.bus.channel_id, rx_queue_size=1)

    def release():  # the stalled receiver goes away during the quick stop
        bus = stall.pop("bus", None)
        if bus is not None:
            # Unbounded first, then shut down. Draining and then shutting down raced: a sender that refilled
            # the one-frame queue between the two, and the next one blocked in put() on it, stayed blocked
            # for ever once shutdown() had taken the queue off the channel (the simulated drives send without
            # a timeout), which hung the run when other threads slowed this one down.
            rx = bus.queue
            with rx.not_full:
                rx.maxsize = 0
                rx.not_full.notify_all()
            bus.shutdown()
        rig.lockstep.ticking = True

    rig.lockstep.at(12, stall_bus)
    rig.lockstep.at(13, release)
    rig.lockstep.at(14, release)
    result = rig.run(rig.quintic([0.2] * 6))
    release()
    assert result.cause.kind == "bus_error" and "CanOperationError" in result.cause.message
    assert result.stats.samples_sent == 12
    assert result.stats.send_errors >= 1
    for node in rig.loop.node_ids:  # the quick stop reached every drive anyway
        assert len(rig.latched(node)) == 12
    rig.lockstep.skip.clear()
    assert rig.arm.drives[0].wait_until(lambda d: d.state in STOPPED_SIM_STATES, 5.0)
    for d in rig.arm:
        assert d.state in STOPPED_SIM_STATES


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the notifier sees the dead bus
def test_dead_bus_is_reported_and_the_drives_stop_by_their_heartbeat_consumer(rig):
    """The gateway's bus adapter dies: nothing can be sent, not even the quick stop. The loop reports the bus
    error and every drive as unconfirmed, and after ``stop_cycles`` failed cycles the bus as lost; the drives,
    missing the gateway heartbeat (0x1016), fault by themselves (0x6007 = 1, written at boot)."""
    events = []
    rig.loop.on_event = lambda e: events.append(e.kind)
    def die():
        rig.lockstep.skip.update(rig.loop.node_ids)  # no answers can come any more
        rig.master.bus.shutdown()

    rig.lockstep.at(10, die)
    result = rig.run(rig.quintic([0.2] * 6))
    assert result.cause.kind == "bus_error" and "closed bus" in result.cause.message
    assert result.stats.samples_sent == 10
    assert set(result.unconfirmed_nodes) == set(rig.loop.node_ids) and result.stopped_nodes == ()
    # the failed setpoint cycle stops at its first frame; the quick stop is then tried frame by frame
    assert result.stats.send_errors == 1 + (rig.loop.stop_cycles - 1) * 7
    assert rig.loop.state is LoopState.BUS_LOST and rig.loop.fault.kind == "bus_error"
    assert events[:2] == ["started", "fault"] and "bus_lost" in events
    for _ in range(int(rig.profile.streaming.heartbeat_timeout / 0.01) + 5):
        rig.clock.advance(0.01)
        rig.arm.tick()
    for d in rig.arm:
        assert d.state in (Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT), d.state
        assert any(code == 0x8130 for code, _ in d.emcy_log)  # EMCY heartbeat lost
    for node in rig.loop.node_ids:
        assert len(rig.latched(node)) == 10


def test_stop_request_quick_stops_every_drive(rig):
    rig.lockstep.at(7, lambda: rig.loop.stop("operator pressed stop"))
    result = rig.run(rig.quintic([0.2] * 6))
    assert result.cause.kind == "stop_requested" and result.cause.message == "operator pressed stop"
    assert result.stats.samples_sent == 7
    assert_quick_stop_follows(rig, 7)
    assert_all_stopped(rig, result)
    assert result.unconfirmed_nodes == ()
    rig.loop.enable()
    assert rig.run(rig.quintic([0.05] * 6, duration=0.1)).completed


def test_ctrl_c_in_the_waiting_thread_quick_stops_the_motion_then_propagates(rig):
    interrupted = []

    def wait_interrupted(self, timeout=None):  # Ctrl-C arrives while the caller waits for the result
        if not interrupted:
            interrupted.append(True)
            rig.lockstep.at(11, lambda: None)
            assert _wait(lambda: rig.loop.progress.cycle >= 11, 30.0)
            raise KeyboardInterrupt
        return original(self, timeout)

    from vsgate.streaming import motion_run

    original = motion_run.MotionRun.wait
    motion_run.MotionRun.wait = wait_interrupted
    try:
        rig.mark()
        with pytest.raises(KeyboardInterrupt):
            rig.loop.run(rig.quintic([0.2] * 6))
    finally:
        motion_run.MotionRun.wait = original
    for d in rig.arm:
        assert d.state in STOPPED_SIM_STATES
    assert not rig.loop.busy and rig.loop.state is LoopState.STOPPED
    rig.loop.enable()
    assert rig.run(rig.quintic([0.05] * 6, duration=0.1)).completed


def test_a_bug_in_the_loop_quick_stops_reports_and_then_the_loop_goes_silent(rig):
    def boom():
        raise RuntimeError("bug in a cycle")

    ends = []
    rig.loop.on_event = lambda e: ends.append(e) if e.kind in ("fault", "finished") else None
    rig.lockstep.at(11, boom)
    handle = rig.submit(rig.quintic([0.2] * 6))
    result = handle.wait(30.0)
    # listeners (the gateway) learn how the run ended, with the cause
    assert [e.kind for e in ends] == ["fault", "finished"]
    assert result is ends[1].result and not result.completed and result.cause.kind == "internal_error"
    assert "RuntimeError: bug in a cycle" in result.cause.message
    assert_quick_stop_follows(rig, 11)
    assert rig.loop.state is LoopState.CLOSED and not rig.loop.pacing and not rig.loop.busy
    syncs = rig.loop.syncs_sent
    for _ in range(20):  # nothing more goes out: the drives' own supervision is what is left
        rig.clock.advance(rig.profile.servo_period)
        rig.arm.tick()
    assert rig.loop.syncs_sent == syncs
    for d in rig.arm:  # the quick stop frames reach each drive through its own notifier thread: eventually
        assert d.wait_until(lambda s: s.state in STOPPED_SIM_STATES, 5.0), f"node {d.node_id} still {d.state}"


def test_failing_recorder_does_not_stop_the_frames(rig):
    def broken(msg):
        raise OSError("disk full")

    rig.loop.recorder = broken
    handle = rig.submit(rig.quintic([0.05] * 6, duration=0.1))
    result = handle.wait(30.0)
    assert result.completed
    # every frame sent and received was offered to it; reception went on (the run completed)
    assert handle.recorder_errors >= result.stats.frames_sent + 6 * (result.stats.cycles - 1)


def test_stop_from_another_thread_in_a_background_run(rig):
    rig.lockstep.at(9, lambda: threading.Thread(target=rig.loop.stop).start() or time.sleep(0.05))
    handle = rig.submit(rig.quintic([0.2] * 6))
    result = handle.wait(30.0)
    assert result.cause.kind == "stop_requested"
    kinds = []
    while not handle.events.empty():
        kinds.append(handle.events.get_nowait().kind)
    assert kinds == ["started", "stopped", "finished"]
    assert_all_stopped(rig, result)


# --------------------------------------------------------------------------- refused before the first frame

def _assert_nothing_sent(rig) -> None:
    """Refused before its first frame: nothing recorded, every drive latched only the held target since."""
    assert rig.sent_frames() == []
    assert rig.loop.state is LoopState.HOLDING and not rig.loop.busy
    for j, node in enumerate(rig.loop.node_ids):
        assert set(rig.latched(node)) <= {rig.loop.held[j]}


def test_position_limit_violation_is_refused_before_any_frame(rig):
    rig.mark()
    traj = rig.quintic([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    q = traj.q.copy()
    q[40:, 2] = rig.profile.position_limits[2, 1] + 0.01  # also a velocity jump, but the limit comes first
    with pytest.raises(SafetyError) as exc:
        rig.run(SampledTrajectory(q, traj.period))
    msg = str(exc.value)
    assert "sample 40" in msg and "t = 0.1600 s" in msg and "joint 2" in msg and "elbow" in msg
    assert "outside the limits" in msg
    _assert_nothing_sent(rig)


def test_velocity_violation_is_refused_before_any_frame(rig):
    rig.mark()
    vmax = rig.profile.velocity_limits[0]
    traj = rig.quintic([vmax * 0.6 / 1.875 * 1.02 * 2, 0, 0, 0, 0, 0], duration=0.6)  # peak 1.02·2 × 0.6 = 1.22 vmax
    with pytest.raises(SafetyError) as exc:
        rig.run(traj)
    msg = str(exc.value)
    assert "joint 0" in msg and "velocity" in msg and f"limit {vmax:g} rad/s" in msg
    _assert_nothing_sent(rig)


def test_velocity_just_inside_the_limit_is_accepted(rig):
    vmax = rig.profile.velocity_limits[0]
    duration = 0.6
    delta = 0.99 * vmax * duration / 1.875  # quintic peak velocity = 1.875 Δ / T
    assert rig.run(rig.quintic([delta, 0, 0, 0, 0, 0], duration=duration)).completed


def test_start_far_from_actual_is_refused_before_any_frame(rig):
    rig.mark()
    start = rig.master.actual_positions() + np.array([0, 0, 0, 0.05, 0, 0])
    with pytest.raises(SafetyError) as exc:
        rig.run(rig.quintic([0.1] * 6, start=start))
    msg = str(exc.value)
    assert "sample 0" in msg and "joint 3" in msg and "start_tolerance" in msg
    _assert_nothing_sent(rig)


def test_wrong_period_and_nan_are_refused(rig):
    rig.mark()
    traj = rig.quintic([0.1] * 6)
    with pytest.raises(SafetyError, match="servo period 4 ms"):
        rig.run(SampledTrajectory(traj.q, 0.002))
    q = traj.q.copy()
    q[3, 1] = np.nan
    with pytest.raises(SafetyError, match="sample 3 .*joint 1.*not a finite number"):
        rig.run(SampledTrajectory(q, traj.period))
    _assert_nothing_sent(rig)


def test_a_drive_disabled_while_idle_stops_the_loop_and_motions_are_refused(rig):
    events = []
    rig.loop.on_event = events.append
    rig.master.drives[1].disable()  # by SDO, behind the loop's back: the TPDO1 shows it in the next cycle
    assert rig.loop._wait_for(lambda: rig.loop.state is LoopState.STOPPED, 10.0)
    assert rig.loop.fault.kind == "not_enabled" and rig.loop.fault.node_id == 2
    assert [e.kind for e in events][:1] == ["fault"] and "switch on disabled" in events[0].message
    with pytest.raises(DriveError, match="not enabled: servo loop stopped .*node 2"):
        rig.run(rig.quintic([0.1] * 6))
    rig.loop.enable()
    assert rig.loop.fault is None and rig.run(rig.quintic([0.05] * 6, duration=0.1)).completed


def test_too_fast_servo_period_is_refused_by_the_bus_load_check_before_the_loop_starts():
    """The loop sends a full cycle every period, moving or not: a period over the bus-load budget is refused
    before the first SYNC, and the session releases everything it opened."""
    base = load_profile("ur10")
    profile = dataclasses.replace(base, servo_period=0.001)
    observer = can.Bus(interface="virtual", channel="test-loop-busload")
    try:
        with pytest.raises(SafetyError) as exc:
            DriveSession(profile, "virtual:test-loop-busload", Lockstep(0.0), sim_drives=True).open()
        msg = str(exc.value)
        hand = 2005 / 1000 + 7 * 65 / (profile.streaming.heartbeat_period * 1e6)  # bit per cycle / bit per ms
        assert f"bus load {hand:.1%}" in msg and "70%" in msg
        frames = []
        while (m := observer.recv(0)) is not None:
            frames.append(m)
        assert not any(m.arbitration_id == 0x80 for m in frames)  # not one SYNC
    finally:
        observer.shutdown()


def _wait(predicate, timeout: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


# --------------------------------------------------------------------------- cross-process

def test_cross_process_stream_and_stop_over_remote_loopback_bus():
    """The loop here, `vsgate sim-drives` in a subprocess, both on a python-can-remote server (virtual backend)
    bound to 127.0.0.1. Real clock and sleep: only outcomes are asserted, never timing."""
    import subprocess
    import sys

    from drivers.bus import RemoteBusServer, open_bus
    from vsgate.streaming.session import RealTime

    profile = load_profile("ur10")
    with RemoteBusServer(f"xproc-{next(_channels)}") as server:
        sim = subprocess.Popen([sys.executable, "-m", "vsgate.cli", "sim-drives", "--profile", "ur10",
                                "--can", server.spec], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        session = None
        try:
            ready = sim.stdout.readline()
            assert "ready" in ready, sim.stderr.read() if sim.poll() is not None else ready
            session = DriveSession(profile, server.spec, RealTime(), streamer_options={
                "realtime": False, "feedback_timeout": 1.0}).open()
            loop, master = session.loop, session.master
            q0 = master.actual_positions()
            n = 76
            s = np.linspace(0.0, 1.0, n)
            s = 10 * s**3 - 15 * s**4 + 6 * s**5
            traj = SampledTrajectory(q0 + np.outer(s, np.full(6, 0.1)), profile.servo_period)
            result = loop.run(traj)
            assert result.completed, result.cause
            st = result.stats
            # finished means arrived: at least the settle cycles, then as long as the drives' process took to
            # bring every joint into the position window (counted, not timed)
            assert st.cycles >= n + loop.settle_cycles and st.frames_sent == st.cycles * 7
            assert max(st.final_following_error) <= profile.streaming.position_window
            # TPDO1 answers crossed the process boundary (how many arrived within the run depends on how far
            # the drives' process lags on a loaded host: counted, not timed)
            assert st.frames_received >= 6, st
            # the drives arrive eventually, whatever their process's lag (a sequence; the bound only ends a broken run)
            assert _wait(lambda: np.allclose(master.actual_positions(), traj.q[-1], atol=2e-3), 30.0), \
                (master.actual_positions(), traj.q[-1])
            # a stop request quick-stops the remote drives
            handle = loop.submit(SampledTrajectory(traj.q[::-1].copy(), traj.period))
            assert _wait(lambda: loop.progress.cycle >= 10, 10.0)
            handle.stop("test stop")
            result = handle.wait(10.0)
            assert result.cause.kind == "stop_requested"
            states = {n: Statusword.state(sw) for n, sw in master.states().items()}
            assert all(st in (Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED) for st in states.values()), states
            loop.enable()
            assert all(Statusword.state(sw) is Cia402State.OPERATION_ENABLED for sw in master.states().values())
            # the gateway heartbeat and the idle SYNC (both from the loop) cross the remote bus too
            observer = open_bus(server.spec)
            try:
                deadline = time.monotonic() + 5.0
                seen = set()
                while seen != {0x77F, 0x80} and time.monotonic() < deadline:
                    m = observer.recv(0.5)
                    if m is not None and (m.arbitration_id, bytes(m.data)) in ((0x77F, b"\x05"), (0x80, b"")):
                        seen.add(m.arbitration_id)
                assert seen == {0x77F, 0x80}
            finally:
                observer.shutdown()
        finally:
            if session is not None:
                session.close()
            sim.terminate()
            try:
                sim.wait(10)
            except subprocess.TimeoutExpired:
                sim.kill()
                sim.wait(5)


def test_realtime_scheduling_is_requested_reported_and_restored(make_loop_rig):
    import os

    policy = os.sched_getscheduler(0)
    rig = make_loop_rig(realtime=True)
    result = rig.run(rig.quintic([0.05] * 6, duration=0.1))
    assert result.completed
    note = result.stats.realtime_note
    if result.stats.realtime:
        assert note.startswith("SCHED_FIFO priority 80")
    else:  # the OS refused: said so, and the loop went on with normal scheduling
        assert "refused" in note or "not available" in note
    assert os.sched_getscheduler(0) == policy  # only the loop thread asked for it


def test_recorder_gets_every_frame_sent_and_received(rig):
    traj = rig.quintic([0.05] * 6, duration=0.1)
    result = rig.run(traj)
    cycles = result.stats.cycles
    sent = [m for m in rig.sent if not m.is_rx]
    received = [m for m in rig.sent if m.is_rx]
    assert len(sent) == result.stats.frames_sent == cycles * 7
    tpdo = [m for m in received if 0x181 <= m.arbitration_id <= 0x186]
    assert len(tpdo) >= 6 * (cycles - 1)  # the answers to the last SYNC may come after the run
    assert all(m.timestamp > 0 for m in sent + received)
    # the recorded RPDO1 payloads are the setpoints in counts
    expected = rig.expected_counts(traj)
    node1 = [RPDO1_STRUCT.unpack(bytes(m.data))[1] for m in sent if m.arbitration_id == 0x201]
    assert node1[: traj.n_samples] == expected[:, 0].tolist()


def test_payload_buffer_holds_every_setpoint_as_6_byte_rpdo1():
    from vsgate.streaming.prepared import build_payloads

    counts = np.array([[1, -2, 3], [2**31 - 1, -(2**31), 0]], dtype=np.int64)
    buf = build_payloads(counts)
    assert len(buf) == counts.size * 6
    decoded = [RPDO1_STRUCT.unpack_from(buf, 6 * i) for i in range(counts.size)]
    assert [d[0] for d in decoded] == [Controlword.ENABLE_OPERATION] * counts.size
    assert [d[1] for d in decoded] == counts.ravel().tolist()
    with pytest.raises(SafetyError, match="INTEGER32"):
        build_payloads(np.array([[2**31]], dtype=np.int64))


def test_a_time_optimal_plan_streams_exactly(rig):
    """A trajectory from the planner (vsgate.plan) saturates velocity limits: it must pass the pre-motion
    checks (tolerance consistent with the planner's) and be latched exactly."""
    from vsgate.planner.planning import plan

    q0 = rig.master.actual_positions()
    q1 = q0 + np.array([0.4, -0.3, 0.3, 0.5, -0.5, 0.6])
    samples = plan({"profile": "ur10", "path": {"kind": "joint", "waypoints": [q0.tolist(), q1.tolist()]},
                    "grid": 300}).samples
    vel = np.abs(np.diff(samples.q, axis=0)) / samples.period
    assert (vel / rig.profile.velocity_limits).max() > 0.9  # it really is close to a velocity limit
    result = rig.run(samples)
    assert result.completed, result.cause
    expected = rig.expected_counts(SampledTrajectory(samples.q, samples.period))
    for j, node in enumerate(rig.loop.node_ids):
        assert rig.latched(node)[: len(samples.q)] == expected[:, j].tolist()
    assert all(d.refused_targets == [] and d.speed_violations == [] for d in rig.arm)


def test_velocity_check_boundary_agrees_with_the_drives_0x607F_guard(rig):
    """A step of exactly the largest admissible count change is accepted by us and by the drive (whose
    0x607F the master wrote with the same tolerance); one count more is refused before any frame."""
    from vsgate.streaming.checks import max_step_counts

    period = rig.profile.servo_period
    m = rig.profile.drives[0]
    step = int(np.floor(max_step_counts(rig.profile, period)[0]))
    actual = rig.master.actual_positions_counts()

    def traj_with(step_counts: int, n: int = 20) -> SampledTrajectory:
        counts = np.tile(actual, (n, 1))
        counts[1:, 0] = actual[0] + step_counts * np.arange(1, n)
        q = np.stack([d.to_rad(counts[:, j]) for j, d in enumerate(rig.profile.drives)], axis=1)
        return SampledTrajectory(q, period)

    with pytest.raises(SafetyError, match="joint 0 .*velocity"):
        rig.run(traj_with(step + 1))
    _assert_nothing_sent(rig)
    traj = traj_with(step)
    result = rig.run(traj)
    assert result.completed, result.cause
    assert rig.drive(m.node_id).speed_violations == []
    assert rig.latched(m.node_id)[:20] == rig.expected_counts(traj)[:, 0].tolist()


def test_check_without_bus_traffic_refuses_what_run_would(rig):
    rig.mark()
    traj = rig.quintic([0.1] * 6)
    assert rig.loop.check(traj).n_samples == traj.n_samples
    q = traj.q.copy()
    q[50:, 4] += 0.2  # a jump: velocity far beyond the limit
    with pytest.raises(SafetyError, match="sample 50 .*joint 4"):
        rig.loop.check(SampledTrajectory(q, traj.period))
    _assert_nothing_sent(rig)


# --------------------------------------------------------------------------- never wedged

@pytest.mark.parametrize("error", [can.CanOperationError("bus off"), BrokenPipeError(32, "Broken pipe"),
                                   ConnectionResetError(104, "reset by peer"), OSError(19, "No such device")])
def test_any_send_error_is_a_fault_event_then_bus_lost_and_the_session_comes_back(error, make_loop_rig):
    """Whatever the transport raises on send (python-can's CanError, a remote bus's BrokenPipeError, an OSError
    of a vanished adapter): the motion ends as a bus_error fault, published at once; after stop_cycles failed
    cycles the loop is bus_lost and silent; reopening the session boots the drives again and enable + a motion
    work, without a new process."""
    rig = make_loop_rig()
    events = []
    rig.loop.on_event = lambda e: events.append((e.kind, None if e.fault is None else e.fault.kind))
    real_send = rig.master.bus.send

    def broken(msg, timeout=None):
        raise error

    def break_bus():
        rig.master.bus.send = broken
        # nothing reaches the drives from now on: the pacing need not wait (feedback_timeout per drive and
        # cycle of real time) for answers that cannot come
        rig.lockstep.skip.update(rig.loop.node_ids)

    rig.lockstep.at(15, break_bus)
    result = rig.run(rig.quintic([0.2] * 6))
    assert result.cause.kind == "bus_error" and type(error).__name__ in result.cause.message
    assert result.stats.samples_sent == 15 and set(result.unconfirmed_nodes) == set(rig.loop.node_ids)
    assert ("fault", "bus_error") in events and ("bus_lost", "bus_error") in events
    assert events.index(("fault", "bus_error")) < events.index(("bus_lost", "bus_error"))
    assert rig.loop.state is LoopState.BUS_LOST and rig.loop.fault.kind == "bus_error"
    with pytest.raises(DriveError, match="bus_lost"):
        rig.loop.enable()
    rig.master.bus.send = real_send
    rig.lockstep.skip.clear()
    rig.session.reopen()  # a new bus, master and loop; the drives (which saw the master go silent) reboot
    loop = rig.session.loop
    assert loop is not rig.loop and loop.state is LoopState.STOPPED
    loop.enable()
    rig.loop, rig.master = loop, rig.session.master
    assert rig.run(rig.quintic([0.05] * 6, duration=0.1)).completed


def test_holding_between_motions_sends_the_held_target_every_period(rig):
    """Idle: every period one RPDO1 per drive with 'enable operation' and the last target, then SYNC, and the
    drives latch it (fresh) on every SYNC: supervised, never a jump."""
    traj = rig.quintic([0.1, -0.1, 0.05, 0.1, -0.1, 0.1], duration=0.2)
    assert rig.run(traj).completed
    held = rig.expected_counts(traj)[-1]
    assert rig.loop.held == held.tolist() and rig.loop.state is LoopState.HOLDING
    syncs = rig.loop.syncs_sent
    assert _wait(lambda: rig.loop.syncs_sent >= syncs + 30, 30.0)
    for j, node in enumerate(rig.loop.node_ids):
        log = [e for e in rig.drive(node).latch_log if e.sync_count > syncs]
        assert len(log) >= 25 and all(e.counts == held[j] and e.fresh for e in log)
        numbers = [e.sync_count for e in log]
        assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))  # one latch per SYNC, none missed
    assert all(d.state is Cia402State.OPERATION_ENABLED for d in rig.arm)


def test_the_heartbeat_and_sync_come_from_the_loop_and_stop_with_it(rig):
    observer = can.Bus(interface="virtual", channel=rig.master.bus.channel_id)
    try:
        assert _wait(lambda: rig.loop.syncs_sent > 50, 30.0)
        seen = set()
        deadline = time.monotonic() + 10
        while seen != {0x77F, 0x80} and time.monotonic() < deadline:
            m = observer.recv(0.1)
            if m is not None:
                seen.add(m.arbitration_id) if m.arbitration_id in (0x77F, 0x80) else None
        assert seen == {0x77F, 0x80}
        assert rig.master.network.bus._periodic_tasks == []  # neither is a periodic task of the bus
        rig.loop.close()  # the loop ends (as if it hung or died): nothing more, although the master is alive
        while observer.recv(0) is not None:
            pass
        for _ in range(200):
            rig.clock.advance(rig.profile.servo_period)
            rig.arm.tick()
            rig.master.tick()  # a master that still ticks is not enough for the drives: SYNC and RPDO stop
        frames = []
        while (m := observer.recv(0)) is not None:
            frames.append(m.arbitration_id)
        assert 0x80 not in frames and not any(0x201 <= f <= 0x27F for f in frames)
        for d in rig.arm:  # the drives' own supervision (RPDO deadline / SYNC window) stopped them
            assert d.state in STOPPED_SIM_STATES, d.state
            assert {code for code, _ in d.emcy_log} & {0x8250, 0x8700}
    finally:
        observer.shutdown()


def test_when_every_drive_goes_silent_the_fault_names_them_all(rig):
    def silence():
        for d in rig.arm:
            d.go_silent()
        rig.lockstep.skip.update(rig.loop.node_ids)

    rig.lockstep.at(10, silence)
    result = rig.run(rig.quintic([0.08] * 6))  # within the following window (see the test above)
    assert result.cause.kind == "feedback_lost" and result.cause.message.startswith("nodes 1, 2, 3, 4, 5, 6:")
    assert rig.loop.silent_nodes() == list(rig.loop.node_ids)
    assert set(result.unconfirmed_nodes) == set(rig.loop.node_ids)  # nobody could confirm, SDO neither


def test_enable_starts_drives_that_fell_to_pre_operational(rig):
    """A lost gateway heartbeat makes a drive's error behaviour (0x1029) drop it to NMT pre-operational, where
    no PDO flows: enable must start it again (NMT start) before the state machine, not fail forever."""
    from drivers.cia402_objects import NmtCommand, NmtState

    rig.master.network.nmt.send_command(NmtCommand.ENTER_PRE_OPERATIONAL)  # broadcast to every drive
    assert rig.loop._wait_for(lambda: rig.loop.state is LoopState.STOPPED, 30.0)
    assert rig.loop.fault is not None and rig.loop.fault.kind in ("emcy", "nmt_state", "feedback_lost")
    assert all(d.nmt_state != "OPERATIONAL" for d in rig.arm)
    rig.loop.enable()
    assert all(h.state == NmtState.OPERATIONAL for h in rig.master.monitor.heartbeats.values())
    assert rig.loop.state is LoopState.HOLDING and rig.loop.fault is None
    assert rig.run(rig.quintic([0.05] * 6, duration=0.1)).completed
