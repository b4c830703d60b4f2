"""CiA 402 master side: protocol object encodings, and boot / configuration / state machine against the
drive-side simulated drives (drivers.sim.drive) on a python-can virtual bus with the real canopen stack."""
from __future__ import annotations

import time

import pytest

from drivers.cia402_objects import (
    DEFAULT_EDS,
    FOREIGN_EDS,
    GATEWAY_NODE_ID,
    RPDO1_STRUCT,
    RPDO1_MAPPING,
    TPDO1_MAPPING,
    Cia402State,
    ConsumerHeartbeatTime,
    FollowingErrorWindow,
    InterpolationTimePeriod,
    ProducerHeartbeatTime,
    Statusword,
    pdo_bytes,
)
from vsgate.errors import DriveError


# --------------------------------------------------------------------------- pure encodings

@pytest.mark.parametrize("sw,state", [
    (0x0000, Cia402State.NOT_READY_TO_SWITCH_ON),
    (0x0250, Cia402State.SWITCH_ON_DISABLED),
    (0x0231, Cia402State.READY_TO_SWITCH_ON),
    (0x0233, Cia402State.SWITCHED_ON),
    (0x0237, Cia402State.OPERATION_ENABLED),
    (0x1637, Cia402State.OPERATION_ENABLED),  # with target reached + CSP following bits
    (0x0217, Cia402State.QUICK_STOP_ACTIVE),
    (0x021F, Cia402State.FAULT_REACTION_ACTIVE),
    (0x0218, Cia402State.FAULT),
    (0x0238, Cia402State.FAULT),  # fault pattern wins whatever bit 5 says
])
def test_statusword_decodes_every_state(sw, state):
    assert Statusword.state(sw) is state


def test_statusword_undefined_pattern_and_description():
    assert Statusword.state(0x0001) is None
    assert Statusword.describe(0x0218) == "fault (statusword 0x0218)"
    assert Statusword.FOLLOWING_ERROR_BIT == 0x2000 and Statusword.FAULT_BIT == 0x0008


@pytest.mark.parametrize("period,value,exponent", [(0.004, 4, -3), (0.001, 1, -3), (0.0025, 25, -4),
                                                   (0.01, 10, -3), (0.2, 200, -3), (1.0, 100, -2)])
def test_interpolation_time_period_encoding(period, value, exponent):
    itp = InterpolationTimePeriod.from_seconds(period)
    assert (itp.value, itp.exponent) == (value, exponent)
    assert itp.seconds == pytest.approx(period)


def test_interpolation_time_period_unrepresentable_is_an_error():
    with pytest.raises(DriveError, match="0x60C2"):
        InterpolationTimePeriod.from_seconds(1e-7)


def test_heartbeat_and_window_encodings():
    assert ProducerHeartbeatTime.encode(0.1) == 100
    # 0x1016: node 127 in bits 16-23, 500 ms in bits 0-15
    assert ConsumerHeartbeatTime.encode(GATEWAY_NODE_ID, 0.5) == 0x007F01F4
    with pytest.raises(DriveError, match="0x1017"):
        ProducerHeartbeatTime.encode(100.0)
    assert FollowingErrorWindow.encode(0.1, -1000.0) == 100  # direction -1: window is a magnitude


def test_pdo_layout_is_6_bytes_each():
    assert [e.mapping_value for e in RPDO1_MAPPING] == [0x60400010, 0x607A0020]
    assert [e.mapping_value for e in TPDO1_MAPPING] == [0x60410010, 0x60640020]
    assert pdo_bytes(RPDO1_MAPPING) == pdo_bytes(TPDO1_MAPPING) == 6


# --------------------------------------------------------------------------- against the simulated drives

import dataclasses  # noqa: E402
import itertools  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import can  # noqa: E402

from drivers.cia402 import Cia402Drive  # noqa: E402
from drivers.master import Cia402Master  # noqa: E402
from drivers.sim.arm import SimArm  # noqa: E402
from drivers.sim.clock import Lockstep, ManualClock  # noqa: E402
from vsgate.profile import load_profile  # noqa: E402

_channels = itertools.count()


def open_pair(master_profile, sim_profile=None, *, start_arm=True, connect_first=True, timeout=5.0,
              eds=DEFAULT_EDS, sync_timeout=None):
    channel = f"test-cia402-{next(_channels)}"
    clock = ManualClock(50.0)
    ticker = Lockstep(clock)  # the master's sleep: advances the shared clock, ticks drives and gateway
    arm = SimArm(sim_profile or master_profile, can.Bus(interface="virtual", channel=channel), clock=clock,
                 eds_path=eds)
    arm.network.NOTIFIER_CYCLE = 0.1
    master = Cia402Master(can.Bus(interface="virtual", channel=channel), master_profile, eds=eds, clock=clock,
                          sleep=ticker, heartbeat="tick", timeout=timeout, sdo_timeout=1.0, sync_timeout=sync_timeout)
    ticker.attach_master(master)
    if connect_first:
        master.connect()
    if start_arm:
        arm.start()
        ticker.attach_arm(arm)
    master.connect()
    return clock, ticker, arm, master


def close_pair(arm, master):
    master.close()
    arm.close()
    master.bus.shutdown()


def narrowed(profile):
    """ur10 with other limits and window than the simulated drives are commissioned with."""
    limits = profile.position_limits.copy()
    limits[:, 0] += 0.5
    limits[:, 1] -= 0.25
    st = dataclasses.replace(profile.streaming, following_error_window=0.05, heartbeat_period=0.05,
                             heartbeat_timeout=0.3)
    return dataclasses.replace(profile, position_limits=limits, velocity_limits=profile.velocity_limits * 0.5,
                               streaming=st)


def test_boot_writes_the_csp_configuration_by_sdo():
    base = load_profile("ur10")
    profile = narrowed(base)
    clock, ticker, arm, master = open_pair(profile, base)
    try:
        master.boot()
        vmax = profile.max_velocity_counts()
        for j, (d, m) in enumerate(zip(arm.drives, profile.drives)):
            r = d.read_object
            assert (r(0x1400, 1) & 0x7FF, r(0x1400, 2)) == (0x200 + m.node_id, 1)
            assert [r(0x1600, 0), r(0x1600, 1), r(0x1600, 2)] == [2, 0x60400010, 0x607A0020]
            assert (r(0x1800, 1) & 0x7FF, r(0x1800, 2)) == (0x180 + m.node_id, 1)
            assert [r(0x1A00, 0), r(0x1A00, 1), r(0x1A00, 2)] == [2, 0x60410010, 0x60640020]
            assert r(0x1401, 1) & (1 << 31)  # the second RPDO is disabled
            assert (r(0x1801, 1), r(0x1801, 2)) == (0x280 + m.node_id, 1)  # TPDO2: 0x60F4, every SYNC
            assert [r(0x1A01, 0), r(0x1A01, 1)] == [1, 0x60F40020]
            # 0x6072 max torque: the drive's peak torque (default 1.25 x the joint torque limit) in per mille of
            # 0x6076 (mN·m at the motor) x gear
            assert m.peak_torque == pytest.approx(1.25 * profile.torque_limits[j])
            assert r(0x6072) == math.ceil(1000 * m.peak_torque / m.gear_ratio / r(0x6076) * 1000 - 1e-9)
            assert master.drives[j].maps_following_error
            assert r(0x6060) == 8 and r(0x6061) == 8
            assert (r(0x60C2, 1), r(0x60C2, 2)) == (4, -3)
            assert r(0x6065) == round(0.05 * abs(m.counts_per_rad))
            lo, hi = sorted(int(c) for c in m.to_counts(profile.position_limits[j]))
            assert (r(0x607D, 1), r(0x607D, 2)) == (lo, hi)
            if m.direction < 0:  # the lower joint limit is the upper count limit
                assert hi == int(m.to_counts(profile.position_limits[j, 0]))
            assert r(0x607F) == vmax[j]
            assert r(0x1017) == 50
            assert r(0x1016, 1) == (127 << 16) | 300
            assert r(0x6007) == 1  # abort connection option: fault
            assert d.nmt_state == "OPERATIONAL"
        # a drive whose abort connection option was changed gets it back at the next boot
        master.drives[0]._sdo_write(0x6007, None, 3, "test")
        assert arm.drives[0].read_object(0x6007) == 3
        master.boot()
        assert arm.drives[0].read_object(0x6007) == 1
    finally:
        close_pair(arm, master)


def test_boot_of_drives_that_booted_before_the_master_listened():
    profile = load_profile("ur10")
    clock, ticker, arm, master = open_pair(profile, connect_first=False)
    try:
        # the drives' boot-up messages went unheard and 0x1017 = 0: the master resets communication
        master.boot()
        assert all(d.nmt_state == "OPERATIONAL" for d in arm.drives)
    finally:
        close_pair(arm, master)


def test_boot_timeout_names_the_missing_node():
    profile = load_profile("ur10")
    clock, ticker, arm, master = open_pair(profile, start_arm=False, timeout=0.3)
    try:
        with pytest.raises(DriveError, match=r"node 1 \(shoulder_pan_joint\): no boot-up or heartbeat within 0.3 s"):
            master.boot()
    finally:
        close_pair(arm, master)


def test_enable_walks_the_state_machine_and_resets_a_fault():
    profile = load_profile("ur10")
    clock, ticker, arm, master = open_pair(profile)
    try:
        master.boot()
        master.enable()
        d = arm.drive(2)
        assert [t.number for t in d.transitions][-3:] == [2, 3, 4]
        assert all(x.state is Cia402State.OPERATION_ENABLED for x in arm.drives)
        d.inject_fault(0x5530)
        assert d.state is Cia402State.FAULT
        before = len(d.transitions)
        master.enable()
        # fault reset (15), shutdown (2), switch on (3), enable operation (4)
        assert [t.number for t in d.transitions][before:] == [15, 2, 3, 4]
        assert d.state is Cia402State.OPERATION_ENABLED and d.fault_code == 0
        master.disable()
        assert all(x.state is Cia402State.SWITCH_ON_DISABLED for x in arm.drives)
    finally:
        close_pair(arm, master)


def test_stuck_transition_names_node_state_and_statusword():
    profile = load_profile("ur10")
    clock, ticker, arm, master = open_pair(profile)
    try:
        master.boot()
        master.enable()
        sim = arm.drive(4)
        # make the axis move, then fault it: it stays in FAULT REACTION ACTIVE while the (manual) clock stands
        mapping = profile.drives[3]
        pos = sim.position_counts
        for k in range(1, 6):
            master.network.send_message(0x204, RPDO1_STRUCT.pack(0x0F, pos + 20000 * k))
            master.network.send_message(0x80, b"")
        assert sim.wait_until(lambda s: s.sync_count >= 5, 2.0)
        sim.inject_fault(0x2310)
        assert sim.state is Cia402State.FAULT_REACTION_ACTIVE
        drive = Cia402Drive(master.drives[3].node, mapping, "wrist_1_joint", master.monitor.heartbeats[4], timeout=0.2)
        with pytest.raises(DriveError) as exc:
            drive.enable()
        msg = str(exc.value)
        assert "node 4 (wrist_1_joint)" in msg and "stuck in fault reaction active" in msg
        assert f"statusword 0x{sim.statusword:04X}" in msg
    finally:
        close_pair(arm, master)



def test_foreign_eds_on_master_and_simulator_boot_enable_and_csp_motion(caplog):
    """ros2_canopen's CiA 402 example EDS (drivers/eds/, written by ROS-Industrial, not derived from
    ours) on both sides: it lacks 0x607F, 0x6007, 0x1006, 0x60F4, 0x6077 and RPDO sub 5 and has
    0x605E read-only. The master warns once per object and drive, naming it; boot, enable and a
    CSP ramp work."""
    profile = load_profile("ur10")
    clock, ticker, arm, master = open_pair(profile, eds=FOREIGN_EDS, sync_timeout=0.1)
    try:
        with caplog.at_level("WARNING", logger="drivers.cia402"):
            master.boot()
        warned = caplog.text
        for missing in ("0x607F max profile velocity", "0x6007 abort connection option code",
                        "0x1006 communication cycle period", "0x1400 sub 5 RPDO1 event timer"):
            assert warned.count(f"the object dictionary has no {missing}") == profile.dof, missing
        assert "0x605E" not in warned  # read-only, but already the quick stop ramp we ask for
        assert all(d.nmt_state == "OPERATIONAL" for d in arm.drives)
        master.enable()
        assert all(d.state is Cia402State.OPERATION_ENABLED for d in arm.drives)
        sim, node = arm.drive(3), 3
        start = sim.position_counts
        targets = [start + 2000 * k for k in range(1, 31)]
        for k, target in enumerate(targets, start=1):
            syncs = sim.sync_count
            master.network.send_message(0x200 + node, RPDO1_STRUCT.pack(0x0F, target))
            master.network.send_message(0x80, b"")
            assert sim.wait_until(lambda s: s.sync_count > syncs, 2.0)
            clock.advance(profile.servo_period)
        assert sim.latched_targets[-len(targets):] == targets
        # TPDO1 answers every SYNC (the last answer may still be on its way to the master's notifier thread)
        deadline = time.monotonic() + 10
        while master.monitor.feedback[node].count < len(targets) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert master.monitor.feedback[node].count >= len(targets)
        assert start + 2000 * 20 < master.drives[node - 1].position_actual() <= targets[-1]
        assert sim.state is Cia402State.OPERATION_ENABLED
    finally:
        close_pair(arm, master)



# --------------------------------------------------------------------------- gateway-side supervision (pure)

from drivers.cia402_monitor import FaultMonitor  # noqa: E402


def _monitor():
    clock = ManualClock(10.0)
    return clock, FaultMonitor((1, 2), heartbeat_timeout=0.5, clock=clock, joint_names=("a", "b"))


def _emcy(code, register=0x01):
    """An 8-byte EMCY payload: error code (u16 LE), error register, 5 vendor bytes."""
    return bytearray(code.to_bytes(2, "little") + bytes([register]) + bytes(5))


def test_monitor_heartbeat_timeout_boundary_and_nmt_state():
    clock, mon = _monitor()
    for n in (1, 2):
        mon.heartbeats[n].on_heartbeat(0x700 + n, bytearray([0x05]), 0.0)
    mon.arm()
    clock.advance(0.5)
    mon.heartbeats[1].on_heartbeat(0x701, bytearray([0x05]), 0.0)
    assert mon.check(clock()) is None  # exactly the timeout: not yet lost
    clock.advance(0.001)
    fault = mon.check(clock())
    assert (fault.kind, fault.node_id) == ("heartbeat_lost", 2) and "node 2 (b)" in fault.message
    mon.heartbeats[2].on_heartbeat(0x702, bytearray([0x7F]), 0.0)  # back, but pre-operational
    fault = mon.check(clock())
    assert (fault.kind, fault.node_id, fault.code) == ("nmt_state", 2, 0x7F)


def test_monitor_emcy_latch_reset_and_priority():
    clock, mon = _monitor()
    for n in (1, 2):
        mon.heartbeats[n].on_heartbeat(0x700 + n, bytearray([0x05]), 0.0)
    mon.arm()
    mon.emcys[2].on_emcy(0x82, _emcy(0x0000), 0.0)  # error reset: not a fault
    assert mon.check(clock()) is None
    # node 1: statusword with fault bit and following error bit; node 2: EMCY
    mon.feedback[1].on_tpdo(0x181, bytearray(RPDO1_STRUCT.pack(0x2008, 5)), 0.0)
    mon.emcys[2].on_emcy(0x82, _emcy(0x2310), 0.0)
    mon.emcys[2].on_emcy(0x82, _emcy(0x4310), 0.0)  # the first one stays latched
    fault = mon.check(clock())
    assert (fault.kind, fault.node_id) == ("following_error", 1)  # node order first, bit 13 before bit 3
    mon.feedback[1].clear()
    fault = mon.check(clock())
    assert (fault.kind, fault.node_id, fault.code) == ("emcy", 2, 0x2310)
    mon.arm()  # a new run forgets what was latched before
    assert mon.check(clock()) is None
