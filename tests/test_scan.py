"""``vsgate scan`` (drivers.scan + vsgate.commands.scan) against simulated drives on a virtual bus in this
process: the nodes with their NMT state and identity, a silent drive listed as not answering, the refusal
when another master is active (nothing sent), and that a scan sends no NMT, no SDO download, no controlword."""
from __future__ import annotations

import itertools
import json
import threading

import can
import canopen
import pytest

from drivers.cia402_objects import DEFAULT_EDS
from drivers.scan import parse_node_ids, scan_bus
from drivers.sim.arm import SimArm
from drivers.sim.clock import ManualClock
from sim_helpers import drain_frames
from vsgate import cli
from vsgate.errors import RequestError
from vsgate.profile import load_profile

_channels = itertools.count()


@pytest.fixture
def drives():
    """ur10's six simulated drives on a fresh virtual channel (booted, not ticking: no heartbeat), and an
    observer bus on the same channel that records every frame."""
    channel = f"test-scan-{next(_channels)}"
    arm = SimArm(load_profile("ur10"), can.Bus(interface="virtual", channel=channel), clock=ManualClock(10.0))
    observer = can.Bus(interface="virtual", channel=channel)
    arm.start()
    assert sum(1 for m in iter(lambda: observer.recv(1.0), None) if m.arbitration_id > 0x700) == 6  # boot-ups
    yield channel, arm, observer
    arm.close()
    observer.shutdown()


def _eds_identity():
    od = canopen.import_od(str(DEFAULT_EDS), 1)
    return [od[0x1018][s].default for s in (1, 2, 3, 4)], od[0x1000].default, od[0x6502].default


def test_scan_lists_the_six_drives_with_their_identity(drives, capsys):
    channel, arm, observer = drives
    (vendor, product, revision, serial), device_type, modes = _eds_identity()
    assert cli.main(["scan", "--can", f"virtual:{channel}", "--listen", "0.2"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert f"CAN bus virtual:{channel}@1000000: listened 0.2 s" in lines[0] and "probed ids 1-127" in lines[0]
    rows = {int(line.split()[0]): line for line in lines[2:-1]}
    assert sorted(rows) == [1, 2, 3, 4, 5, 6]
    for node, row in rows.items():
        cells = row.split()
        assert cells[1:4] == ["not", "heard", "yes"]  # no heartbeat produced (0x1017 = 0), answers SDO
        assert f"0x{device_type:08X} (402)" in row
        assert f"0x{vendor:08X}  0x{product:08X}  0x{revision:08X}  0x{serial:08X}" in row
        assert ("csp" in row) == bool(modes >> 7 & 1)
        assert cells[cells.index("csp") + 1] == str(arm.drive(node).position_counts)  # 0x6064, signed counts
    assert lines[-1] == "6 node(s) answer SDO"
    sent = [m for m in drain_frames(observer) if 0x600 < m.arbitration_id < 0x680]
    assert {m.data[0] for m in sent} <= {0x40}  # SDO upload requests only: nothing was written
    assert not [m for m in drain_frames(observer) if m.arbitration_id in (0x000, 0x080)]


def test_scan_sees_heartbeats_and_lists_a_silent_drive_as_not_answering(capsys):
    channel = f"test-scan-{next(_channels)}"
    arm = SimArm(load_profile("ur10"), can.Bus(interface="virtual", channel=channel), producer_heartbeat_ms=50)
    observer = can.Bus(interface="virtual", channel=channel)
    try:
        arm.start()
        arm.start_realtime(0.005)  # the drives' heartbeat producers run on their own thread
        arm.drive(3).go_silent()
        assert cli.main(["scan", "--can", f"virtual:{channel}", "--nodes", "1-7", "--json", "--listen", "0.5"]) == 1
        scan = json.loads(capsys.readouterr().out)
    finally:
        arm.close()
        observer.shutdown()
    nodes = {n["node_id"]: n for n in scan["nodes"]}
    assert sorted(nodes) == [1, 2, 3, 4, 5, 6, 7] and scan["probed"] == [1, 2, 3, 4, 5, 6, 7]
    for i in (1, 2, 4, 5, 6):
        assert nodes[i]["answers_sdo"] and nodes[i]["nmt_state"] == "pre-operational"
        assert nodes[i]["device_profile"] == 402 and nodes[i]["identity"]["product_code"] == _eds_identity()[0][1]
        assert nodes[i]["drive_modes"] == ["csp"]
        assert nodes[i]["position_actual_counts"] == arm.drive(i).position_counts
        assert nodes[i]["units"] == {"0x608F": None, "0x6091": None, "0x6092": None, "0x60A8": None}
        assert nodes[i]["absent"]["0x608F sub 1"] == "SDO abort 0x06020000"  # object does not exist
    for i in (3, 7):  # the silent drive is as absent as an id with no drive
        assert not nodes[i]["answers_sdo"] and nodes[i]["nmt_state"] == "not heard" and nodes[i]["identity"] is None


def test_the_table_names_a_node_that_does_not_answer(drives, capsys):
    channel, arm, observer = drives
    arm.drive(2).go_silent()
    assert cli.main(["scan", "--can", f"virtual:{channel}", "--nodes", "1-3", "--listen", "0.1"]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert lines[3].split()[:4] == ["2", "not", "heard", "no"] and "(no heartbeat either)" in lines[3]
    assert lines[-1] == "2 node(s) answer SDO, 1 listed do not"


def test_scan_refuses_while_another_master_is_active_and_sends_nothing(drives, capsys):
    channel, arm, observer = drives
    other = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()

    def master():  # another master's SYNC every 10 ms
        while not stop.wait(0.01):
            other.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))

    thread = threading.Thread(target=master, daemon=True)
    thread.start()
    try:
        assert cli.main(["scan", "--can", f"virtual:{channel}", "--listen", "0.3"]) == 10
    finally:
        stop.set()
        thread.join(2.0)
        other.shutdown()
    err = capsys.readouterr().err
    assert "vsgate scan: error: another master is active on CAN bus virtual:" in err and "SYNC (COB-ID 0x080)" in err
    assert not [m for m in drain_frames(observer) if m.arbitration_id != 0x80]  # not one frame of ours


def test_scan_bus_returns_dataclasses(drives):
    channel, arm, observer = drives
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        result = scan_bus(bus, (1, 6, 9), listen=0.05, list_all=False)
    finally:
        bus.shutdown()
    assert [n.node_id for n in result.nodes] == [1, 6]  # 9 has no drive and is not listed without list_all
    node = result.node(6)
    assert node.answers_sdo and node.device_profile == 402 and node.drive_modes == ("csp",)
    assert node.identity.product_code == _eds_identity()[0][1]


@pytest.mark.parametrize("text,ids", [("1-6", (1, 2, 3, 4, 5, 6)), ("3", (3,)), ("1,3,5-7", (1, 3, 5, 6, 7)),
                                      ("127", (127,))])
def test_node_ids(text, ids):
    assert parse_node_ids(text) == ids


@pytest.mark.parametrize("text,named", [("0-3", "'0-3' must be ids in [1, 127]"), ("6-1", "low to high"),
                                        ("a", "'a' is not a node id"), ("1-128", "[1, 127]"), ("", "'' is not")])
def test_node_id_errors(text, named):
    with pytest.raises(RequestError) as exc:
        parse_node_ids(text)
    assert named in str(exc.value)


def test_scan_option_errors(capsys):
    assert cli.main(["scan", "--can", "virtual:x", "--nodes", "0-3"]) == 2
    assert "vsgate scan: error: --nodes '0-3'" in capsys.readouterr().err
    assert cli.main(["scan", "--can", "nosuchcan:0"]) == 2
    assert "is not a python-can interface" in capsys.readouterr().err
