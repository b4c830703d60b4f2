"""Issue #18 item 8, one master per bus: serve, replay and demo listen (sending nothing) for another master
before they configure anything, and refuse to start naming what they saw; the running gateway is not
disturbed (its drives stay enabled, its next motion completes). Real python-can buses (virtual in-process,
python-can-remote across processes), real canopen master, simulated drives."""
from __future__ import annotations

import io
import os
import secrets
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest

from drivers.bus import RemoteBusServer, free_loopback_port, open_bus
from drivers.bus_guard import OtherMasterActive, ensure_no_other_master, listen, listen_window
from gateway_helpers import joint_request, profile, settled_q, wait_end  # noqa: F401 - fixtures
from vsgate.gateway.client import Client
from vsgate.gateway.config import free_port, loopback_endpoint
from vsgate.gateway.motion_control.loop_motion import open_drive_side
from vsgate.recording.reader import write_plan_npz
from vsgate.streaming.session import DriveSession


class Sniffer:
    """Every frame on a bus from now on (its own bus, receiving only)."""

    def __init__(self, spec: str):
        self.bus = open_bus(spec)
        self.frames: list[can.Message] = []
        self.notifier = can.Notifier(self.bus, [self.frames.append], 0.05)

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()


def periodic_sender(spec: str, cob_id: int, period: float, stop: threading.Event) -> threading.Thread:
    def run():
        bus = open_bus(spec)
        try:
            while not stop.wait(period):
                bus.send(can.Message(arbitration_id=cob_id, data=b"" if cob_id == 0x080 else b"\x05",
                                     is_extended_id=False))
        finally:
            bus.shutdown()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


# --------------------------------------------------------------------------- the guard itself

def test_the_listen_window_covers_sync_and_heartbeat_periods(profile):
    window = listen_window(profile)
    assert window >= 3 * profile.servo_period and window >= 1.5 * profile.streaming.heartbeat_period


@pytest.mark.parametrize("cob_id, named", [(0x080, "SYNC (COB-ID 0x080)"), (0x77F, "COB-ID 0x77F")])
def test_a_sync_or_a_gateway_heartbeat_is_another_master_and_the_guard_sends_nothing(profile, cob_id, named):
    spec = f"virtual:guard-{secrets.token_hex(4)}"
    stop = threading.Event()
    sniffer = Sniffer(spec)
    sender = periodic_sender(spec, cob_id, 0.01, stop)
    bus = open_bus(spec)
    try:
        time.sleep(0.05)
        with pytest.raises(OtherMasterActive) as refused:
            ensure_no_other_master(bus, profile, f"CAN bus {spec}")
        assert named in str(refused.value) and spec in str(refused.value)
        assert "another master is active" in str(refused.value) and refused.value.exit_code == 10
    finally:
        stop.set()
        sender.join(2)
        bus.shutdown()
        sniffer.close()
    assert {m.arbitration_id for m in sniffer.frames} == {cob_id}  # only the other master's frames


def test_the_drives_own_traffic_and_a_foreign_device_are_not_another_master(profile):
    spec = f"virtual:guard-{secrets.token_hex(4)}"
    stop = threading.Event()
    senders = [periodic_sender(spec, 0x701, 0.02, stop),  # a drive of the profile: heartbeat
               periodic_sender(spec, 0x181, 0.02, stop),  # its TPDO1
               periodic_sender(spec, 0x720, 0.02, stop)]  # node 32, not in the profile (an I/O module)
    bus = open_bus(spec)
    try:
        time.sleep(0.05)
        traffic = ensure_no_other_master(bus, profile, spec)
        assert not traffic.other_master and traffic.frames > 0
        assert traffic.foreign_heartbeats == {32}
    finally:
        stop.set()
        for s in senders:
            s.join(2)
        bus.shutdown()


def test_an_sdo_request_to_one_of_the_drives_is_another_master(profile):
    spec = f"virtual:guard-{secrets.token_hex(4)}"
    stop = threading.Event()
    sender = periodic_sender(spec, 0x603, 0.02, stop)
    bus = open_bus(spec)
    try:
        time.sleep(0.05)
        traffic = listen(bus, tuple(d.node_id for d in profile.drives), listen_window(profile))
        assert traffic.other_master and "SDO request to node 3 (COB-ID 0x603)" in traffic.describe()
    finally:
        stop.set()
        sender.join(2)
        bus.shutdown()


# --------------------------------------------------------------------------- a second master, in-process

def rest_to_rest(q0, delta: float = 0.05, n: int = 250) -> np.ndarray:
    """A quintic from rest at ``q0`` to rest at ``q0 + delta`` (rad), ``n`` samples."""
    s = np.linspace(0.0, 1.0, n)
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    return np.asarray(q0)[None, :] + delta * s[:, None]


def master_frames(frames: list[can.Message], node_ids) -> list[can.Message]:
    """NMT and SDO requests: what a second master configuring the drives would have sent."""
    return [m for m in frames if m.arbitration_id == 0x000 or m.arbitration_id in {0x600 + n for n in node_ids}]


def test_a_second_drive_side_on_the_bus_is_refused_and_the_gateway_is_not_disturbed(profile, make_gateway_rig, tmp_path):
    from vsgate.commands import replay

    nodes = [d.node_id for d in profile.drives]
    with make_gateway_rig(profile) as (gw, client, motion), client.subscribe("events") as events:
        spec = motion.session.bus_spec
        sniffer = Sniffer(spec)
        try:
            with pytest.raises(OtherMasterActive) as refused:
                DriveSession(profile, spec).open()
            assert "SYNC (COB-ID 0x080)" in str(refused.value) and "0x77F" in str(refused.value)
            with pytest.raises(OtherMasterActive):  # the gateway's own way in (serve, demo)
                open_drive_side(profile, spec)
            # replay: its own error line and exit code, before anything is sent
            q0 = settled_q(client)
            npz = write_plan_npz(tmp_path / "p.npz", rest_to_rest(q0), profile.servo_period)
            err = io.StringIO()
            code = replay.main([str(npz), "--profile", "ur10", "--can", spec, "--no-record"], err=err,
                               out=io.StringIO(), stdin=io.StringIO())
            assert code == 10 and "another master is active on CAN bus " + spec in err.getvalue(), err.getvalue()
        finally:
            sniffer.close()
        assert master_frames(sniffer.frames, nodes) == []  # no NMT, no SDO: nobody touched the drives
        state = client.next_state(5.0)
        assert state["enabled"] is True and state["fault"] is None and state["status"] == "enabled"
        assert all(e["event"] != "fault" for e in events.drain())  # nothing faulted meanwhile
        q0 = settled_q(client)
        accepted = client.execute(request=joint_request(q0, q0 + 0.1))
        assert wait_end(events, accepted["execution_id"])["event"] == "finished"


# --------------------------------------------------------------------------- across processes, as deployed

def test_a_second_serve_and_a_replay_on_the_bus_are_refused_the_first_gateway_moves_on(tmp_path):
    """Target: refused within 10 s; the first gateway's drives stay enabled and its next motion completes.
    The first serve runs with --enable-at-start (its ready line says so)."""
    from test_gateway_cli import ENV, read_line

    from test_drive_reboot import _start, _stop

    zenoh_port = free_port()
    procs: list[subprocess.Popen] = []
    with RemoteBusServer(channel="one-master", port=free_loopback_port()) as server:
        try:
            procs.append(_start(["sim-drives", "--profile", "ur10", "--can", server.spec, "--model", "kinematic"], ENV))
            assert "ready" in read_line(procs[-1], 60)
            first = _start(["serve", "--profile", "ur10", "--can", server.spec, "--listen", loopback_endpoint(zenoh_port),
                            "--plan-processes", "0", "--no-record", "--enable-at-start"], ENV)
            procs.append(first)
            line = read_line(first, 90)
            assert "ready on" in line and "drives enabled (--enable-at-start)" in line, line
            with Client("ur10", connect=[loopback_endpoint(zenoh_port)], timeout=30) as client, \
                    client.subscribe("events") as events:
                client.wait_alive()
                assert client.next_state(5.0)["enabled"] is True
                sniffer = Sniffer(server.spec)
                # niced: the refused processes' start-up (imports) must not starve the first gateway's servo loop
                # of CPU on this 2-core machine (a heartbeat gap is not what this test is about)
                second = subprocess.run([sys.executable, "-m", "vsgate.cli", "serve", "--profile", "ur10", "--can",
                                         server.spec, "--listen", loopback_endpoint(free_port()), "--plan-processes",
                                         "0", "--no-record"], capture_output=True, text=True, env=ENV, timeout=60,
                                        preexec_fn=lambda: os.nice(19))
                assert second.returncode == 10, second.stderr
                assert "another master is active" in second.stderr and "0x080" in second.stderr
                q0 = settled_q(client)
                npz = write_plan_npz(tmp_path / "p.npz", rest_to_rest(q0), 0.004)
                rep = subprocess.run([sys.executable, "-m", "vsgate.cli", "replay", str(npz), "--profile", "ur10",
                                      "--can", server.spec, "--no-record", "--no-override-input"],
                                     capture_output=True, text=True, env=ENV, timeout=60,
                                     preexec_fn=lambda: os.nice(19))
                assert rep.returncode == 10 and "another master is active" in rep.stderr, rep.stderr
                sniffer.close()
                assert master_frames(sniffer.frames, range(1, 7)) == []  # no NMT, no SDO reached the drives
                state = client.next_state(5.0)
                assert state["enabled"] is True and state["fault"] is None, (state["cause"], events.drain())
                accepted = client.execute(request=joint_request(settled_q(client), q0 + 0.1))
                end = wait_end(events, accepted["execution_id"])
                assert end["event"] == "finished", (end.get("kind"), end.get("message"))
                assert all(e.get("event") != "fault" for e in events.drain())
        finally:
            for p in reversed(procs):
                _stop(p)
