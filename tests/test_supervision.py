"""Drives that supervise the master (drivers.sim.supervision) and a master whose liveness dies with it
(drivers.master): heartbeat only from tick(), SYNC / RPDO / heartbeat loss on the drives with the
standard EMCY codes and fault reaction, optional objects a drive's EDS lacks.

Everything on a python-can virtual bus with the real canopen stack and a ManualClock shared by the
master and the simulated drives (paced by Lockstep), except the SIGKILL test, which needs two
processes on a python-can-remote bus on 127.0.0.1.
"""
from __future__ import annotations

import itertools
import logging
import re
import signal
import subprocess
import sys
import textwrap
import time

import can
import numpy as np
import pytest

from drivers.bus import RemoteBusServer, open_bus
from drivers.cia402_objects import (
    DEFAULT_EDS,
    RPDO1_STRUCT,
    Cia402State,
    Controlword,
    EmcyCode,
    Sync,
    rpdo1_cob_id,
)
from drivers.master import Cia402Master
from drivers.sim.arm import SimArm
from drivers.sim.clock import Lockstep, ManualClock

_channels = itertools.count()
WAIT = 5.0  # s, generous real-time bound for frames to be handled
SYNC_TIMEOUT = 0.1  # s, the master's sync_timeout in these tests -> 0x1400 sub 5 = 100 ms


class Rig:
    """A booted, enabled master + SimArm on one virtual bus and one manual clock; the test runs the
    servo cycle by hand (RPDO1, SYNC, master tick each optional) to stop one of them."""

    def __init__(self, profile, *, sync_timeout=SYNC_TIMEOUT, eds=DEFAULT_EDS):
        channel = f"test-supervision-{next(_channels)}"
        self.profile = profile
        self.clock = ManualClock(20.0)
        self.pacer = Lockstep(self.clock)
        self.arm = SimArm(profile, can.Bus(interface="virtual", channel=channel), clock=self.clock, eds_path=eds)
        self.master = Cia402Master(can.Bus(interface="virtual", channel=channel), profile, eds=eds, clock=self.clock,
                                   sleep=self.pacer, heartbeat="tick", timeout=5.0, sdo_timeout=1.0,
                                   sync_timeout=sync_timeout)
        self.pacer.attach_master(self.master)
        self.master.connect()
        self.arm.start()
        self.pacer.attach_arm(self.arm)
        self.holds = {}

    def boot_and_enable(self) -> "Rig":
        self.master.boot()
        self.master.enable()
        self.holds = {d.node_id: d.position_counts for d in self.arm}
        self.master.monitor.arm()  # as a streamer run does: EMCYs from now on
        return self

    def cycle(self, *, rpdo=True, sync=True, tick_master=True) -> None:
        """One servo period: RPDO1 (hold position) to every drive, SYNC, wait until each drive has
        handled its SYNC, then advance the clock by the period and tick drives (and master)."""
        before = {d.node_id: d.sync_count for d in self.arm}
        if rpdo:
            for node, counts in self.holds.items():
                self.master.network.send_message(rpdo1_cob_id(node), RPDO1_STRUCT.pack(Controlword.ENABLE_OPERATION, counts))
        if sync:
            self.master.network.send_message(Sync.COB_ID, b"")
            for d in self.arm:
                assert d.wait_until(lambda s, n=before[d.node_id]: s.sync_count > n, WAIT)
        elif rpdo:
            time.sleep(0.002)  # let the notifier hand the RPDOs over before time moves on
        self.clock.advance(self.profile.servo_period)
        self.arm.tick()
        if tick_master:
            self.master.tick()

    def close(self) -> None:
        self.master.close()
        self.arm.close()
        self.master.bus.shutdown()


@pytest.fixture
def rig(ur10):
    r = Rig(ur10)
    yield r
    r.close()


def _heartbeats(observer: can.BusABC, window: float = 0.2) -> list[bytes]:
    """0x77F payloads the observer receives until the bus is quiet for ``window`` s (real time)."""
    out = []
    while (m := observer.recv(window)) is not None:
        if m.arbitration_id == 0x77F:
            out.append(bytes(m.data))
    return out


# --------------------------------------------------------------------------- liveness that dies with the loop

def test_gateway_heartbeat_is_sent_only_by_tick(ur10):
    channel = f"test-supervision-{next(_channels)}"
    clock = ManualClock(0.0)
    observer = can.Bus(interface="virtual", channel=channel)
    master = Cia402Master(can.Bus(interface="virtual", channel=channel), ur10, clock=clock)
    try:
        master.connect()
        assert _heartbeats(observer) == [b"\x05"]  # connect sends the first one, state OPERATIONAL
        clock.advance(20 * ur10.streaming.heartbeat_period)  # due many times over, but nobody ticks
        assert _heartbeats(observer, 0.5) == []
        master.tick()
        master.tick()
        assert _heartbeats(observer) == [b"\x05"]  # one when due, not a burst for the missed ones
        assert master.network.bus._periodic_tasks == []  # never a task of the bus
        master.close()
        clock.advance(20 * ur10.streaming.heartbeat_period)
        master.tick()
        assert _heartbeats(observer, 0.5) == []  # a closed master is silent
    finally:
        master.close()
        master.bus.shutdown()
        observer.shutdown()


def test_periodic_heartbeat_mode_is_refused(ur10):
    bus = can.Bus(interface="virtual", channel=f"test-supervision-{next(_channels)}")
    try:
        with pytest.raises(ValueError, match="tick"):
            Cia402Master(bus, ur10, heartbeat="periodic")
    finally:
        bus.shutdown()


_GATEWAY = textwrap.dedent("""
    import sys, time
    from drivers.bus import open_bus
    from drivers.master import Cia402Master
    from vsgate.profile import load_profile
    from vsgate.streaming.servo_loop import ServoLoop
    master = Cia402Master(open_bus(sys.argv[1]), load_profile("ur10")).connect()
    loop = ServoLoop(master, realtime=False).start()  # stopped (no drives): SYNC and heartbeat only
    print("up", flush=True)
    time.sleep(60)
""")


def test_a_killed_gateway_goes_silent_on_a_remote_bus():
    """The measured bug: with the heartbeat a python-can periodic task, python-can-remote kept sending
    0x77F after the gateway was SIGKILLed, so the drives never noticed. Now the servo loop sends SYNC and
    the heartbeat: both stop with the process."""
    with RemoteBusServer(f"killed-{next(_channels)}") as server:
        observer = open_bus(server.spec)
        proc = subprocess.Popen([sys.executable, "-c", _GATEWAY, server.spec], stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "up"
            deadline = time.monotonic() + WAIT
            seen = 0
            while seen < 3 and time.monotonic() < deadline:
                m = observer.recv(0.5)
                seen += m is not None and m.arbitration_id == 0x77F
            assert seen == 3  # alive: heartbeats every 0.1 s across the process boundary
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            _heartbeats(observer, 0.3)  # what was on its way
            silent = []
            end = time.monotonic() + 1.5  # 15 heartbeat periods, 375 servo periods
            while time.monotonic() < end:
                m = observer.recv(0.1)
                if m is not None and m.arbitration_id in (0x77F, 0x80):
                    silent.append(m)
            assert silent == []  # no heartbeat, no SYNC
        finally:
            if proc.poll() is None:
                proc.kill()
            observer.shutdown()


# --------------------------------------------------------------------------- what the master writes

def test_boot_writes_the_supervision_and_stop_objects(rig, ur10):
    rig.boot_and_enable()
    for j, d in enumerate(rig.arm):
        r = d.read_object
        assert r(0x1006) == 4000  # µs, the servo period
        assert r(0x1400, 5) == 100  # ms, the RPDO1 deadline = sync_timeout
        assert (r(0x605A), r(0x605E), r(0x6007), r(0x1029, 1)) == (2, 2, 1, 0)
        assert r(0x6085) == round(ur10.acceleration_limits[j] * abs(ur10.drives[j].counts_per_rad))


def test_without_sync_timeout_a_pause_of_sync_and_rpdo_is_not_a_fault(ur10):
    r = Rig(ur10, sync_timeout=None)
    try:
        r.boot_and_enable()
        assert all((d.read_object(0x1006), d.read_object(0x1400, 5)) == (0, 0) for d in r.arm)
        for _ in range(5):
            r.cycle()
        for _ in range(100):  # 0.4 s without SYNC or RPDO, as between two motions of today's streamer
            r.cycle(rpdo=False, sync=False)
        assert all(d.state is Cia402State.OPERATION_ENABLED and d.fault_code == 0 for d in r.arm)
    finally:
        r.close()


# --------------------------------------------------------------------------- drives that supervise the master

def _stopped_with(rig, code):
    """Every drive reached fault reaction / fault with EMCY ``code``, the master's monitor heard it."""
    for d in rig.arm:
        assert d.state in (Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT), (d.name, d.state)
        assert d.fault_code == code and (code, 0x11 if code >> 8 in (0x81, 0x82) else 0x21) in d.emcy_log
    emcys = rig.master.monitor.emcys
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline and any(emcys[d.node_id].code != code for d in rig.arm):
        time.sleep(0.01)
    assert all(emcys[d.node_id].code == code for d in rig.arm)  # and the master heard each EMCY


def test_rpdos_that_stop_fault_the_drives_with_emcy_8250(rig):
    rig.boot_and_enable()
    for _ in range(10):
        rig.cycle()
    deadline_cycles = round(SYNC_TIMEOUT / rig.profile.servo_period)
    for k in range(deadline_cycles - 2):  # SYNC goes on, RPDO1 stopped: 96 ms after the last one, nothing
        rig.cycle(rpdo=False)
    assert all(d.state is Cia402State.OPERATION_ENABLED for d in rig.arm)
    for _ in range(3):
        rig.cycle(rpdo=False)
    assert all(d.wait_until(lambda s: s.fault_code == EmcyCode.RPDO_TIMEOUT, WAIT) for d in rig.arm)
    for _ in range(200):  # the quick stop ramp at 0x6085, then fault (0x605E = 2)
        rig.cycle(rpdo=False)
    assert all(d.wait_until(lambda s: s.state is Cia402State.FAULT, WAIT) for d in rig.arm)
    _stopped_with(rig, EmcyCode.RPDO_TIMEOUT)


def test_sync_that_stops_faults_the_drives_with_the_sync_loss_code(rig):
    rig.boot_and_enable()
    for _ in range(10):
        rig.cycle()
    rig.clock.advance(0.001)  # a SYNC late by a quarter period (5 ms after the last) is tolerated...
    rig.arm.tick()
    assert all(d.state is Cia402State.OPERATION_ENABLED for d in rig.arm)
    rig.cycle(sync=False)  # ...a missing one is not (9 ms > 1.5 × 0x1006 = 6 ms)
    assert all(d.wait_until(lambda s: s.fault_code == EmcyCode.SYNC_LOST, WAIT) for d in rig.arm)
    _stopped_with(rig, EmcyCode.SYNC_LOST)


def test_a_master_that_stops_ticking_faults_the_drives_with_emcy_8130(rig, ur10):
    rig.boot_and_enable()
    for _ in range(10):
        rig.cycle()
    timeout_cycles = round(ur10.streaming.heartbeat_timeout / ur10.servo_period)
    for _ in range(timeout_cycles - round(ur10.streaming.heartbeat_period / ur10.servo_period)):
        rig.cycle(tick_master=False)  # SYNC and RPDO go on: a loop that still streams but no longer ticks
    assert all(d.state is Cia402State.OPERATION_ENABLED for d in rig.arm)
    for _ in range(30):
        rig.cycle(tick_master=False)
    assert all(d.wait_until(lambda s: s.fault_code == EmcyCode.HEARTBEAT, WAIT) for d in rig.arm)
    # 0x1029 = 0: communication error -> pre-operational (no more PDOs; SDO and EMCY still answer)
    assert all(d.nmt_state == "PRE-OPERATIONAL" for d in rig.arm)
    _stopped_with(rig, EmcyCode.HEARTBEAT)


# --------------------------------------------------------------------------- optional objects a drive lacks

TRIMMED = ("1006", "1029", "605A", "6085")


def _trimmed_eds(tmp_path) -> str:
    """vsgate_servo.eds without the objects in TRIMMED (sections, sub-sections, OptionalObjects rows)."""
    text = DEFAULT_EDS.read_text()
    sections = re.split(r"\n(?=\[)", text)
    kept = [s for s in sections if not re.match(rf"\[({'|'.join(TRIMMED)})(sub\w+)?\]", s, re.IGNORECASE)]
    out = "\n".join(kept)
    listed = re.search(r"\[OptionalObjects\]\n(.*?)\n\n", out, re.S).group(1).splitlines()[1:]
    objects = [row.split("=")[1] for row in listed if row.split("=")[1][2:].upper() not in TRIMMED]
    table = "[OptionalObjects]\nSupportedObjects=%d\n%s\n" % (
        len(objects), "\n".join(f"{i + 1}={o}" for i, o in enumerate(objects)))
    out = re.sub(r"\[OptionalObjects\]\n.*?\n\n", table + "\n", out, flags=re.S)
    path = tmp_path / "trimmed_servo.eds"
    path.write_text(out)
    return str(path)


def test_a_drive_lacking_optional_objects_boots_with_a_warning_naming_each(ur10, tmp_path, caplog):
    eds = _trimmed_eds(tmp_path)
    r = Rig(ur10, eds=eds)
    try:
        with caplog.at_level(logging.WARNING, logger="drivers.cia402"):
            r.boot_and_enable()
        node1 = [m for m in caplog.messages if m.startswith("node 1 ")]
        for obj in ("0x1006", "0x1029 sub 1", "0x605A", "0x6085"):
            assert any(f"has no {obj} " in m for m in node1), (obj, node1)
        assert len(node1) == 4  # and nothing else is missing
        assert all(d.state is Cia402State.OPERATION_ENABLED for d in r.arm)
        for _ in range(5):
            r.cycle()
        # the drive without 0x605A / 0x6085 still quick-stops, on its built-in ramp
        r.master.quick_stop_sdo()
        for _ in range(300):
            r.cycle(rpdo=False)
        assert all(d.state is Cia402State.SWITCH_ON_DISABLED for d in r.arm)
        assert np.all(np.abs(r.arm.positions() - ur10.home) < 0.05)
    finally:
        r.close()
