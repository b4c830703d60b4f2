"""CSP streamer end to end: the master (drivers.master) and streamer (vsgate.streaming.streamer) against six simulated
CiA 402 drives (drivers.sim.drive.SimArm) on a python-can virtual bus, real canopen stack on both sides.

Determinism: master, streamer and simulated drives share one ManualClock. The streamer's injected sleep
(:class:`Lockstep`) waits until every drive has answered the last SYNC with its TPDO1, then advances the
clock by the requested time and ticks the clock-driven services (drive heartbeats, gateway heartbeat).
No assertion depends on wall-clock time.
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
from drivers.master import Cia402Master
from drivers.sim.state_machine import DriveState
from drivers.sim.clock import Lockstep, ManualClock
from drivers.sim.drive import SimArm
from vsgate.errors import DriveError, SafetyError
from vsgate.profile import load_profile
from vsgate.planner.samples import SampledTrajectory
from vsgate.streaming.session import DriveSession
from vsgate.streaming.streamer import Streamer

_channels = itertools.count()
STOPPED_SIM_STATES = (DriveState.QUICK_STOP_ACTIVE, DriveState.SWITCH_ON_DISABLED,
                      DriveState.FAULT_REACTION_ACTIVE, DriveState.FAULT)


@dataclasses.dataclass
class Rig:
    profile: object
    clock: ManualClock
    lockstep: Lockstep
    arm: SimArm
    master: Cia402Master
    streamer: Streamer
    sent: list
    session: DriveSession

    def drive(self, node_id: int):
        return self.arm.drive(node_id)

    def quintic(self, delta, duration: float = 0.4, start=None) -> SampledTrajectory:
        """Rest-to-rest quintic from the actual positions (or ``start``) by ``delta`` (rad per joint)."""
        q0 = self.master.actual_positions() if start is None else np.asarray(start, dtype=float)
        period = self.profile.servo_period
        n = int(round(duration / period)) + 1
        s = np.linspace(0.0, 1.0, n)
        s = 10 * s**3 - 15 * s**4 + 6 * s**5
        return SampledTrajectory(q0 + np.outer(s, np.broadcast_to(delta, (self.profile.dof,))), period)

    def expected_counts(self, traj: SampledTrajectory) -> np.ndarray:
        return np.stack([d.to_counts(traj.q[:, j]) for j, d in enumerate(self.profile.drives)], axis=1)

    def latched(self, node_id: int) -> list[int]:
        return list(self.drive(node_id).latched_targets)

    def sent_frames(self) -> list[can.Message]:
        return [m for m in self.sent if not m.is_rx]


def make_rig(profile=None, **streamer_kwargs) -> Rig:
    profile = profile or load_profile("ur10")
    lockstep = Lockstep(1000.0)
    sent: list = []
    session = DriveSession(profile, f"virtual:test-streamer-{next(_channels)}", lockstep, sim_drives=True,
                           sdo_timeout=1.0, streamer_options={"recorder": sent.append, **streamer_kwargs}).open()
    return Rig(profile, lockstep.clock, lockstep, session.arm, session.master, session.streamer, sent, session)


def close_rig(rig: Rig) -> None:
    rig.session.close(disable=False)


@pytest.fixture
def rig():
    r = make_rig()
    yield r
    close_rig(r)


def assert_all_stopped(rig: Rig, result) -> None:
    for d in rig.arm:
        assert d.state in STOPPED_SIM_STATES, f"node {d.node_id} still {d.state}"
    assert set(result.stopped_nodes) | set(result.unconfirmed_nodes) == set(rig.streamer.node_ids)


def assert_quick_stop_follows(rig: Rig, setpoint_cycles: int) -> None:
    """After exactly ``setpoint_cycles`` cycles of setpoints (6 RPDO1 + SYNC each), the next frames are a quick stop
    (controlword 0x0002) to every drive, then SYNC; no setpoint with controlword 0x000F follows."""
    sent = rig.sent_frames()
    dof = rig.profile.dof
    head, tail = sent[: setpoint_cycles * (dof + 1)], sent[setpoint_cycles * (dof + 1):]
    assert sum(m.arbitration_id == 0x80 for m in head) == setpoint_cycles
    assert all(RPDO1_STRUCT.unpack(bytes(m.data))[0] == Controlword.ENABLE_OPERATION for m in head if m.arbitration_id != 0x80)
    first = tail[: dof + 1]
    assert [m.arbitration_id for m in first] == [0x200 + n for n in rig.streamer.node_ids] + [0x80]
    assert all(RPDO1_STRUCT.unpack(bytes(m.data))[0] == Controlword.QUICK_STOP for m in first[:dof])
    assert not any(m.arbitration_id != 0x80 and RPDO1_STRUCT.unpack(bytes(m.data))[0] != Controlword.QUICK_STOP
                   for m in tail)


# --------------------------------------------------------------------------- streaming

def test_every_drive_latches_every_setpoint_in_order_one_per_sync(rig):
    traj = rig.quintic([0.2, -0.15, 0.1, 0.3, -0.3, 0.25])
    expected = rig.expected_counts(traj)
    result = rig.streamer.run(traj)
    assert result.completed and result.cause is None and result.stats.stop_cause is None
    n, settle = traj.n_samples, rig.streamer.settle_cycles
    st = result.stats
    assert st.cycles == n + settle and st.samples_sent == n and st.overruns == 0
    assert st.frames_sent == (n + settle) * 7
    assert st.frames_received >= (n + settle) * 6  # one TPDO1 per drive per SYNC (+ heartbeats)
    for j, node in enumerate(rig.streamer.node_ids):
        log = rig.drive(node).latch_log
        assert [e.counts for e in log] == expected[:, j].tolist() + [expected[-1, j]] * settle
        assert [e.sync_count for e in log] == list(range(log[0].sync_count, log[0].sync_count + n + settle))
        assert all(e.fresh for e in log)
        assert rig.drive(node).refused_targets == []
    # following error: the sim lags (25 Hz loop) but stays far inside the 0.1 rad window
    assert all(0.0 < e < 0.05 for e in st.peak_following_error)
    np.testing.assert_allclose(st.final_positions, traj.q[-1], atol=2e-3)
    # frame order within every cycle: six RPDO1 (joint order) then the SYNC that latches them
    ids = [m.arbitration_id for m in rig.sent_frames()]
    assert ids == ([0x200 + n for n in rig.streamer.node_ids] + [0x80]) * (n + settle)


def test_streamer_is_reusable_and_drives_stay_enabled(rig):
    r1 = rig.streamer.run(rig.quintic([0.1] * 6, duration=0.2))
    r2 = rig.streamer.run(rig.quintic([-0.1] * 6, duration=0.2))
    assert r1.completed and r2.completed
    assert all(d.state is DriveState.OPERATION_ENABLED for d in rig.arm)


def test_overrun_counts_and_never_skips_a_sample(rig):
    traj = rig.quintic([0.2] * 6)
    period = traj.period
    rig.lockstep.at(30, lambda: rig.clock.advance(3 * period))  # the machine stalls for 3 cycles
    result = rig.streamer.run(traj)
    assert result.completed
    assert result.stats.overruns == 1  # re-anchored: no catch-up cycles that are late too
    assert result.stats.lateness_max == pytest.approx(3 * period)
    expected = rig.expected_counts(traj)
    for j, node in enumerate(rig.streamer.node_ids):
        assert rig.latched(node)[: traj.n_samples] == expected[:, j].tolist()


def test_background_run_reports_progress_and_events(rig):
    traj = rig.quintic([0.1] * 6, duration=0.2)
    seen = []
    progress_mid = []
    rig.lockstep.at(25, lambda: progress_mid.append(rig.streamer.progress))
    handle = rig.streamer.start(traj)
    result = handle.wait(30.0)
    assert result is not None and result.completed
    while not handle.events.empty():
        seen.append(handle.events.get_nowait().kind)
    assert seen == ["started", "finished"]
    assert progress_mid[0].cycle == 25 and progress_mid[0].running
    assert 0.0 < progress_mid[0].fraction < 1.0
    assert not rig.streamer.busy


def test_finished_event_comes_when_the_streamer_is_free_again(rig):
    busy_at_finish = []
    rig.streamer.on_event = lambda e: busy_at_finish.append(rig.streamer.busy) if e.kind == "finished" else None
    assert rig.streamer.run(rig.quintic([0.05] * 6, duration=0.1)).completed
    handle = rig.streamer.start(rig.quintic([-0.05] * 6, duration=0.1))
    assert handle.wait(30.0).completed
    assert busy_at_finish == [False, False]


def test_second_run_while_streaming_is_refused(rig):
    traj = rig.quintic([0.1] * 6, duration=0.2)
    errors = []

    def try_second():
        try:
            rig.streamer.run(traj)
        except DriveError as exc:
            errors.append(str(exc))

    rig.lockstep.at(5, try_second)
    assert rig.streamer.run(traj).completed
    assert errors and "already being streamed" in errors[0]


# --------------------------------------------------------------------------- faults during motion

def test_emcy_quick_stops_all_drives_within_one_cycle_and_reset_recovers(rig):
    def fault():
        rig.drive(3).inject_fault(0x2310)
        assert rig.master.monitor.emcys[3].count or _wait(lambda: rig.master.monitor.emcys[3].count > 0)

    rig.lockstep.at(20, fault)
    result = rig.streamer.run(rig.quintic([0.2] * 6))
    assert not result.completed
    assert (result.cause.kind, result.cause.node_id, result.cause.code) == ("emcy", 3, 0x2310)
    assert result.stats.stop_cause == result.cause.to_dict()
    assert "node 3" in result.cause.message and "0x2310" in result.cause.message
    assert result.stats.samples_sent == 20
    assert_quick_stop_follows(rig, 20)
    assert_all_stopped(rig, result)
    for node in rig.streamer.node_ids:
        assert len(rig.latched(node)) == 20  # nothing latched after the fault
    assert rig.drive(3).state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE)
    # recovery: fault reset + re-enable, then a new trajectory runs
    rig.master.enable()
    assert all(d.state is DriveState.OPERATION_ENABLED for d in rig.arm)
    assert rig.streamer.run(rig.quintic([-0.1] * 6, duration=0.2)).completed


def test_statusword_fault_bit_without_emcy_stops_the_arm(rig):
    rig.drive(2).drop_frames(lambda cid, data: cid == 0x82)  # its EMCY never reaches the gateway
    rig.lockstep.at(15, lambda: rig.drive(2).inject_fault(0x4310))
    result = rig.streamer.run(rig.quintic([0.2] * 6))
    assert result.cause.kind == "fault_bit" and result.cause.node_id == 2
    assert Statusword.state(result.cause.code) in (Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT)
    # the TPDO1 showing the fault answers SYNC 16: seen at the start of cycle 16
    assert result.stats.samples_sent == 16
    assert_quick_stop_follows(rig, 16)
    assert_all_stopped(rig, result)
    rig.drive(2).clear_drops()
    rig.master.enable()
    assert rig.streamer.run(rig.quintic([0.05] * 6, duration=0.1)).completed


def test_following_error_bit_stops_the_arm():
    base = load_profile("ur10")
    profile = dataclasses.replace(base, streaming=dataclasses.replace(base.streaming, following_error_window=0.002))
    rig = make_rig(profile)
    try:
        rig.drive(3).drop_frames(lambda cid, data: cid == 0x83)  # keep the EMCY 0x8611 away: bit 13 must do it
        delta = np.zeros(6)
        delta[2] = 0.3  # only the elbow (node 3) moves
        result = rig.streamer.run(rig.quintic(delta))
        assert result.cause.kind == "following_error" and result.cause.node_id == 3
        assert result.cause.code & Statusword.FOLLOWING_ERROR_BIT
        assert 0 < result.stats.samples_sent < 101
        assert_quick_stop_follows(rig, result.stats.samples_sent)
        assert_all_stopped(rig, result)
    finally:
        close_rig(rig)


def test_drive_leaving_operation_enabled_without_emcy_stops_the_arm(rig):
    # someone disables drive 2 (controlword 0x0000 by SDO): no fault bit, no EMCY, just another state
    rig.lockstep.at(18, lambda: rig.master.drives[1].write_controlword(0x0000))
    result = rig.streamer.run(rig.quintic([0.2] * 6))
    assert result.cause.kind == "not_enabled" and result.cause.node_id == 2
    assert Statusword.state(result.cause.code) is Cia402State.SWITCH_ON_DISABLED
    assert "switch on disabled" in result.cause.message
    assert result.stats.samples_sent == 19  # the TPDO1 answering SYNC 19 shows it
    assert_quick_stop_follows(rig, 19)
    assert_all_stopped(rig, result)


def test_heartbeat_loss_stops_the_arm(rig):
    rig.lockstep.at(10, lambda: rig.drive(4).drop_frames(lambda cid, data: cid == 0x704))
    traj = rig.quintic([0.3] * 6, duration=1.0)
    result = rig.streamer.run(traj)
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
    result = rig.streamer.run(rig.quintic([0.2] * 6))
    assert result.cause.kind == "feedback_lost" and result.cause.node_id == 5
    limit = rig.streamer.feedback_cycles(rig.profile.servo_period)
    assert limit == round(rig.profile.streaming.feedback_timeout / rig.profile.servo_period)
    assert result.stats.samples_sent == 10 + limit
    assert_quick_stop_follows(rig, 10 + limit)
    # the silent drive still receives: it quick-stops too, it just cannot confirm
    assert_all_stopped(rig, result)
    assert 5 in result.unconfirmed_nodes
    rig.drive(5).go_silent(False)
    rig.lockstep.skip.clear()
    rig.lockstep.attach_streamer(rig.streamer)  # drive 5 answered fewer SYNCs than the others: count from here
    rig.master.enable()
    assert rig.streamer.run(rig.quintic([0.05] * 6, duration=0.1)).completed


def test_bus_send_error_stops_the_arm(rig):
    """A receiver on the bus stalls (its queue is full): python-can's send times out with CanOperationError."""
    stall = {}

    def stall_bus():
        # no clock-driven sends from this thread while stalled: the simulated drives send without a timeout
        rig.lockstep.ticking = False
        rig.lockstep.skip.update(rig.streamer.node_ids)  # answers are stuck behind the stalled receiver
        stall["bus"] = can.Bus(interface="virtual", channel=rig.master.bus.channel_id, rx_queue_size=1)

    def release():  # the stalled receiver goes away (drained, then shut down) during the quick stop
        bus = stall.pop("bus", None)
        if bus is not None:
            while bus.recv(0) is not None:
                pass
            bus.shutdown()
        rig.lockstep.ticking = True

    rig.lockstep.at(12, stall_bus)
    rig.lockstep.at(13, release)
    rig.lockstep.at(14, release)
    result = rig.streamer.run(rig.quintic([0.2] * 6))
    release()
    assert result.cause.kind == "bus_error" and "CanOperationError" in result.cause.message
    assert result.stats.samples_sent == 12
    assert result.stats.send_errors >= 1
    for node in rig.streamer.node_ids:  # the quick stop reached every drive anyway
        assert len(rig.latched(node)) == 12
    rig.lockstep.skip.clear()
    assert rig.arm.drives[0].wait_until(lambda d: d.state in STOPPED_SIM_STATES, 5.0)
    for d in rig.arm:
        assert d.state in STOPPED_SIM_STATES


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the notifier sees the dead bus
def test_dead_bus_is_reported_and_the_drives_stop_by_their_heartbeat_consumer(rig):
    """The gateway's bus adapter dies: nothing can be sent, not even the quick stop. The streamer reports
    the bus error and every drive as unconfirmed; the drives, missing the gateway heartbeat (0x1016), fault
    by themselves (0x6007 = 1, written at boot)."""
    def die():
        rig.lockstep.skip.update(rig.streamer.node_ids)  # no answers can come any more
        rig.master.bus.shutdown()

    rig.lockstep.at(10, die)
    result = rig.streamer.run(rig.quintic([0.2] * 6))
    assert result.cause.kind == "bus_error" and "closed bus" in result.cause.message
    assert result.stats.samples_sent == 10
    assert set(result.unconfirmed_nodes) == set(rig.streamer.node_ids) and result.stopped_nodes == ()
    assert result.stats.send_errors == rig.streamer.stop_cycles * 7
    for _ in range(int(rig.profile.streaming.heartbeat_timeout / 0.01) + 5):
        rig.clock.advance(0.01)
        rig.arm.tick()
    for d in rig.arm:
        assert d.state in (DriveState.FAULT_REACTION_ACTIVE, DriveState.FAULT), d.state
        assert any(code == 0x8130 for code, _ in d.emcy_log)  # EMCY heartbeat lost
    for node in rig.streamer.node_ids:
        assert len(rig.latched(node)) == 10


def test_stop_request_quick_stops_every_drive(rig):
    rig.lockstep.at(7, lambda: rig.streamer.stop("operator pressed stop"))
    result = rig.streamer.run(rig.quintic([0.2] * 6))
    assert result.cause.kind == "stop_requested" and result.cause.message == "operator pressed stop"
    assert result.stats.samples_sent == 7
    assert_quick_stop_follows(rig, 7)
    assert_all_stopped(rig, result)
    assert result.unconfirmed_nodes == ()
    rig.master.enable()
    assert rig.streamer.run(rig.quintic([0.05] * 6, duration=0.1)).completed


def test_exception_inside_the_cycle_quick_stops_then_propagates(rig):
    def boom():
        raise KeyboardInterrupt  # e.g. Ctrl-C while the streamer sleeps in the main thread

    rig.lockstep.at(11, boom)
    with pytest.raises(KeyboardInterrupt):
        rig.streamer.run(rig.quintic([0.2] * 6))
    assert_quick_stop_follows(rig, 11)
    for d in rig.arm:
        assert d.state in STOPPED_SIM_STATES
    assert not rig.streamer.busy
    rig.master.enable()
    assert rig.streamer.run(rig.quintic([0.05] * 6, duration=0.1)).completed


def test_exception_in_a_background_run_still_ends_with_a_finished_event(rig):
    def boom():
        raise RuntimeError("bug in a cycle")

    ends = []
    rig.streamer.on_event = lambda e: ends.append(e) if e.kind == "finished" else None
    rig.lockstep.at(11, boom)
    handle = rig.streamer.start(rig.quintic([0.2] * 6))
    with pytest.raises(RuntimeError):
        handle.wait(30.0)
    # listeners (the gateway) learn how the run ended, with the cause, and the streamer is free again
    assert len(ends) == 1 and ends[0].result is not None
    assert not ends[0].result.completed and ends[0].result.cause is not None
    assert not rig.streamer.busy
    for d in rig.arm:
        assert d.state in STOPPED_SIM_STATES


def test_failing_recorder_does_not_stop_the_frames(rig):
    def broken(msg):
        raise OSError("disk full")

    rig.streamer.recorder = broken
    result = rig.streamer.run(rig.quintic([0.05] * 6, duration=0.1))
    assert result.completed
    # every frame sent and received was offered to it; reception went on (the run completed)
    assert rig.streamer.recorder_errors >= result.stats.frames_sent + 6 * (result.stats.cycles - 1)


def test_stop_from_another_thread_in_a_background_run(rig):
    rig.lockstep.at(9, lambda: threading.Thread(target=rig.streamer.stop).start() or time.sleep(0.05))
    handle = rig.streamer.start(rig.quintic([0.2] * 6))
    result = handle.wait(30.0)
    assert result.cause.kind == "stop_requested"
    kinds = []
    while not handle.events.empty():
        kinds.append(handle.events.get_nowait().kind)
    assert kinds == ["started", "stopped", "finished"]
    assert_all_stopped(rig, result)


# --------------------------------------------------------------------------- refused before the first frame

def _assert_nothing_sent(rig: Rig) -> None:
    assert rig.sent_frames() == []
    for d in rig.arm:
        assert d.latched_targets == [] and d.sync_count == 0


def test_position_limit_violation_is_refused_before_any_frame(rig):
    traj = rig.quintic([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    q = traj.q.copy()
    q[40:, 2] = rig.profile.position_limits[2, 1] + 0.01  # also a velocity jump, but the limit comes first
    with pytest.raises(SafetyError) as exc:
        rig.streamer.run(SampledTrajectory(q, traj.period))
    msg = str(exc.value)
    assert "sample 40" in msg and "t = 0.1600 s" in msg and "joint 2" in msg and "elbow" in msg
    assert "outside the limits" in msg
    _assert_nothing_sent(rig)


def test_velocity_violation_is_refused_before_any_frame(rig):
    vmax = rig.profile.velocity_limits[0]
    traj = rig.quintic([vmax * 0.6 / 1.875 * 1.02 * 2, 0, 0, 0, 0, 0], duration=0.6)  # peak 1.02·2 × 0.6 = 1.22 vmax
    with pytest.raises(SafetyError) as exc:
        rig.streamer.run(traj)
    msg = str(exc.value)
    assert "joint 0" in msg and "velocity" in msg and f"limit {vmax:g} rad/s" in msg
    _assert_nothing_sent(rig)


def test_velocity_just_inside_the_limit_is_accepted(rig):
    vmax = rig.profile.velocity_limits[0]
    duration = 0.6
    delta = 0.99 * vmax * duration / 1.875  # quintic peak velocity = 1.875 Δ / T
    assert rig.streamer.run(rig.quintic([delta, 0, 0, 0, 0, 0], duration=duration)).completed


def test_start_far_from_actual_is_refused_before_any_frame(rig):
    start = rig.master.actual_positions() + np.array([0, 0, 0, 0.05, 0, 0])
    with pytest.raises(SafetyError) as exc:
        rig.streamer.run(rig.quintic([0.1] * 6, start=start))
    msg = str(exc.value)
    assert "sample 0" in msg and "joint 3" in msg and "start_tolerance" in msg
    _assert_nothing_sent(rig)


def test_wrong_period_and_nan_are_refused(rig):
    traj = rig.quintic([0.1] * 6)
    with pytest.raises(SafetyError, match="servo period 4 ms"):
        rig.streamer.run(SampledTrajectory(traj.q, 0.002))
    q = traj.q.copy()
    q[3, 1] = np.nan
    with pytest.raises(SafetyError, match="sample 3 .*joint 1.*not a finite number"):
        rig.streamer.run(SampledTrajectory(q, traj.period))
    _assert_nothing_sent(rig)


def test_disabled_drive_is_refused(rig):
    rig.master.drives[1].disable()
    with pytest.raises(DriveError, match="node 2 .* not enabled: switch on disabled"):
        rig.streamer.run(rig.quintic([0.1] * 6))
    _assert_nothing_sent(rig)


def test_too_fast_servo_period_is_refused_by_the_bus_load_check():
    base = load_profile("ur10")
    rig = make_rig(dataclasses.replace(base, servo_period=0.001))
    try:
        with pytest.raises(SafetyError) as exc:
            rig.streamer.run(rig.quintic([0.01] * 6, duration=0.05))
        msg = str(exc.value)
        hand = 1435 / 1000 + 7 * 65 / (rig.profile.streaming.heartbeat_period * 1e6)  # bit per cycle / bit per ms
        assert f"bus load {hand:.1%}" in msg and "70%" in msg
        _assert_nothing_sent(rig)
    finally:
        close_rig(rig)


def _wait(predicate, timeout: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


# --------------------------------------------------------------------------- cross-process

def test_cross_process_stream_and_stop_over_remote_loopback_bus():
    """Streamer here, `vsgate sim-drives` in a subprocess, both on a python-can-remote server (virtual backend)
    bound to 127.0.0.1. Real clock and sleep: only outcomes are asserted, never timing."""
    import subprocess
    import sys

    from drivers.bus import RemoteBusServer, open_bus

    profile = load_profile("ur10")
    with RemoteBusServer(f"xproc-{next(_channels)}") as server:
        sim = subprocess.Popen([sys.executable, "-m", "vsgate.cli", "sim-drives", "--profile", "ur10",
                                "--can", server.spec], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        bus = None
        master = None
        try:
            ready = sim.stdout.readline()
            assert "ready" in ready, sim.stderr.read() if sim.poll() is not None else ready
            bus = open_bus(server.spec)
            master = Cia402Master(bus, profile, timeout=5.0)
            master.connect()
            master.boot()
            master.enable()
            streamer = Streamer(master, realtime=False, feedback_timeout=1.0)
            q0 = master.actual_positions()
            n = 76
            s = np.linspace(0.0, 1.0, n)
            s = 10 * s**3 - 15 * s**4 + 6 * s**5
            traj = SampledTrajectory(q0 + np.outer(s, np.full(6, 0.1)), profile.servo_period)
            result = streamer.run(traj)
            assert result.completed, result.cause
            st = result.stats
            assert st.cycles == n + streamer.settle_cycles and st.frames_sent == st.cycles * 7
            assert st.frames_received >= 6 * (st.cycles - 2)  # TPDO1 answers crossed the process boundary
            np.testing.assert_allclose(master.actual_positions(), traj.q[-1], atol=2e-3)
            # a stop request quick-stops the remote drives
            handle = streamer.start(SampledTrajectory(traj.q[::-1].copy(), traj.period))
            assert _wait(lambda: streamer.progress.cycle >= 10, 10.0)
            handle.stop("test stop")
            result = handle.wait(10.0)
            assert result.cause.kind == "stop_requested"
            states = {n: Statusword.state(sw) for n, sw in master.states().items()}
            assert all(st in (Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED) for st in states.values()), states
            master.enable()
            assert all(Statusword.state(sw) is Cia402State.OPERATION_ENABLED for sw in master.states().values())
            # the gateway heartbeat (python-can periodic task) crosses the remote bus too
            observer = open_bus(server.spec)
            try:
                deadline = time.monotonic() + 5.0
                seen = False
                while not seen and time.monotonic() < deadline:
                    m = observer.recv(0.5)
                    seen = m is not None and m.arbitration_id == 0x77F and bytes(m.data) == b"\x05"
                assert seen
            finally:
                observer.shutdown()
        finally:
            if master is not None:
                master.close()
            if bus is not None:
                bus.shutdown()
            sim.terminate()
            try:
                sim.wait(10)
            except subprocess.TimeoutExpired:
                sim.kill()
                sim.wait(5)


def test_realtime_scheduling_is_requested_reported_and_restored(rig):
    import os

    policy = os.sched_getscheduler(0)
    streamer = Streamer(rig.master, sleep=rig.lockstep, realtime=True)
    rig.lockstep.attach_streamer(streamer)
    result = streamer.run(rig.quintic([0.05] * 6, duration=0.1))
    assert result.completed
    note = result.stats.realtime_note
    if result.stats.realtime:
        assert note.startswith("SCHED_FIFO priority 80")
    else:  # the OS refused: said so, and the run went on with normal scheduling
        assert "refused" in note or "not available" in note
    assert os.sched_getscheduler(0) == policy


def test_recorder_gets_every_frame_sent_and_received(rig):
    traj = rig.quintic([0.05] * 6, duration=0.1)
    result = rig.streamer.run(traj)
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
    from vsgate.streaming.streamer import build_payloads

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
    result = rig.streamer.run(samples)
    assert result.completed, result.cause
    expected = rig.expected_counts(SampledTrajectory(samples.q, samples.period))
    for j, node in enumerate(rig.streamer.node_ids):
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
        rig.streamer.run(traj_with(step + 1))
    _assert_nothing_sent(rig)
    traj = traj_with(step)
    result = rig.streamer.run(traj)
    assert result.completed, result.cause
    assert rig.drive(m.node_id).speed_violations == []
    assert rig.latched(m.node_id)[:20] == rig.expected_counts(traj)[:, 0].tolist()


def test_check_without_bus_traffic_refuses_what_run_would(rig):
    traj = rig.quintic([0.1] * 6)
    assert rig.streamer.check(traj).n_samples == traj.n_samples
    q = traj.q.copy()
    q[50:, 4] += 0.2  # a jump: velocity far beyond the limit
    with pytest.raises(SafetyError, match="sample 50 .*joint 4"):
        rig.streamer.check(SampledTrajectory(q, traj.period))
    _assert_nothing_sent(rig)
