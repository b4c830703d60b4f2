"""``vsgate check`` (drivers.profile_check + vsgate.commands.check) against simulated drives on a virtual bus
in this process: a good profile passes and lists every write; a profile naming another EDS for a joint is
refused naming node and object; a silent drive is refused; another master stops the check before it sends;
and the check leaves the drives as they were (only SDO uploads on the bus)."""
from __future__ import annotations

import itertools
import json
import shutil
import threading

import can
import pytest

from drivers.cia402_objects import Cia402State
from drivers.sim.arm import SimArm
from drivers.sim.clock import ManualClock
from sim_helpers import drain_frames, profile_copy
from vsgate import cli
from vsgate.profile import load_profile

ROS2_EDS = "drivers/eds/ros2_canopen_cia402_slave.eds"
_channels = itertools.count()


@pytest.fixture
def drives():
    """ur10's six simulated drives (booted: pre-operational, switch on disabled, not ticking) on a fresh
    virtual channel, and an observer bus on it that records every frame from then on."""
    channel = f"test-check-{next(_channels)}"
    arm = SimArm(load_profile("ur10"), can.Bus(interface="virtual", channel=channel), clock=ManualClock(10.0))
    arm.start()
    observer = can.Bus(interface="virtual", channel=channel)
    yield channel, arm, observer
    arm.close()
    observer.shutdown()


def _assert_untouched(arm, observer):
    """Only SDO upload requests (client command specifier 2 initiate, 3 segment, 4 abort) went to the drives,
    and they are as they booted."""
    frames = drain_frames(observer)
    requests = [m for m in frames if 0x600 < m.arbitration_id < 0x680]
    assert requests and {m.data[0] >> 5 for m in requests} <= {2, 3, 4}
    assert not [m for m in frames if m.arbitration_id in (0x000, 0x080, 0x77F) or 0x200 < m.arbitration_id < 0x280]
    for d in arm.drives:
        assert d.nmt_state == "PRE-OPERATIONAL" and d.state is Cia402State.SWITCH_ON_DISABLED
        assert d.read_object(0x6060) != 8  # the check planned CSP, nothing wrote it


def test_check_of_a_good_profile_exits_0_and_prints_the_writes(drives, capsys):
    channel, arm, observer = drives
    profile = load_profile("ur10")
    assert cli.main(["check", "--profile", "ur10", "--can", f"virtual:{channel}"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith(f"profile ur10 against CAN bus virtual:{channel}@1000000 (read only")
    for j, (name, m) in enumerate(zip(profile.joint_names, profile.drives)):
        block = out.split(f"joint {j} {name}, node {m.node_id}: ")[1].split("\njoint ")[0]
        assert block.startswith("ok\n") and "  identity: ok (0x1000 0x00020192;" in block and "  units: ok" in block
        assert "0x6060 modes of operation (CSP) = 8 (cyclic synchronous position): write" in block
        window = round(profile.streaming.following_error_window * abs(m.counts_per_rad))
        assert f"0x6065 following error window = {window} (0.1 rad at the joint): write" in block
        lo, hi = sorted(int(c) for c in m.to_counts(profile.position_limits[j]))
        assert f"0x607D sub 1 min position limit = {lo} " in block and f"0x607D sub 2 max position limit = {hi} " in block
        assert "0x1016 sub 1 consumer heartbeat time (watching the gateway, node 127)" in block
    assert out.rstrip().endswith("all 6 joints would be configured")
    _assert_untouched(arm, observer)


def test_check_json(drives, capsys):
    channel, arm, observer = drives
    assert cli.main(["check", "--profile", "ur10", "--can", f"virtual:{channel}", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] and [j["node_id"] for j in report["joints"]] == [1, 2, 3, 4, 5, 6]
    for joint in report["joints"]:
        modes = [e for e in joint["entries"] if e["where"] == "0x6060"]
        assert [(e["value"], e["status"]) for e in modes] == [(8, "write")]
        assert joint["identity"]["problems"] == [] and joint["units"]["problems"] == []


def test_check_of_a_profile_naming_another_eds_is_refused_naming_node_and_object(drives, tmp_path, capsys):
    channel, arm, observer = drives
    shutil.copy(ROS2_EDS, tmp_path / "other.eds")

    def edit(data):
        data["joints"][2]["drive"]["eds"] = "other.eds"  # the elbow's drive is a vsgate_servo.eds drive

    path = profile_copy(tmp_path, edit)
    assert cli.main(["check", "--profile", path, "--can", f"virtual:{channel}"]) == 1
    out = capsys.readouterr().out
    assert "joint 2 elbow_joint, node 3: REFUSED" in out
    problems = out.split("joint 2 elbow_joint, node 3: REFUSED")[1].split("\njoint ")[0].split("  problems:")[1]
    assert ("0x1018 sub 1 vendor id is 0x00000000 but other.eds [DeviceInfo] VendorNumber is 0x00000555"
            in problems)
    for j, name in enumerate(load_profile("ur10").joint_names):
        if j != 2:
            assert f"joint {j} {name}, node {j + 1}: ok" in out
    assert out.rstrip().endswith("1 of 6 joints refused: node 3 (elbow_joint)")
    _assert_untouched(arm, observer)


def test_check_refuses_a_drive_that_does_not_answer(drives, capsys):
    channel, arm, observer = drives
    arm.drive(5).go_silent()
    assert cli.main(["check", "--profile", "ur10", "--can", f"virtual:{channel}", "--timeout", "0.5"]) == 1
    out = capsys.readouterr().out
    assert "joint 4 wrist_2_joint, node 5: REFUSED\n  - node 5 (wrist_2_joint): does not answer SDO" in out
    assert out.rstrip().endswith("1 of 6 joints refused: node 5 (wrist_2_joint)")


def test_check_refuses_while_another_master_is_active_and_sends_nothing(drives, capsys):
    channel, arm, observer = drives
    other = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()

    def heartbeat():  # a running gateway's heartbeat (node 127) every 20 ms
        while not stop.wait(0.02):
            other.send(can.Message(arbitration_id=0x77F, data=b"\x05", is_extended_id=False))

    thread = threading.Thread(target=heartbeat, daemon=True)
    thread.start()
    try:
        assert cli.main(["check", "--profile", "ur10", "--can", f"virtual:{channel}", "--listen", "0.3"]) == 10
    finally:
        stop.set()
        thread.join(2.0)
        other.shutdown()
    assert "vsgate check: error: another master is active on CAN bus virtual:" in capsys.readouterr().err
    assert not [m for m in drain_frames(observer) if m.arbitration_id != 0x77F]
