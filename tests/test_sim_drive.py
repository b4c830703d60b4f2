"""Simulated CiA 402 drives (drivers.sim.drive) against a real canopen master.

The master is a plain ``canopen.Network`` with ``RemoteNode``s built from the
drives' EDS, on a python-can virtual bus (unique channel per test); the
drives run on a :class:`ManualClock`, so heartbeat timing is driven by the
test, never by wall-clock time. Waiting for a frame uses generous timeouts;
"no frame" is proven by ordering (a later frame arrives, the earlier did not).
"""
from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import uuid

import canopen
import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.bus import RemoteBusServer, open_bus
from drivers.cia402_objects import (
    DEFAULT_EDS,
    GATEWAY_NODE_ID,
    Cia402State,
    EmcyCode,
    InterpolationTimePeriod,
    StatuswordBit,
)
from drivers.sim.arm import SimArm
from drivers.sim.clock import ManualClock
from vsgate.profile import load_profile

WAIT = 5.0  # s, generous upper bound for a frame to arrive


class FrameLog:
    """Frames the master receives on given COB-IDs, with a wait."""

    def __init__(self, network: canopen.Network, cob_ids):
        self.frames: list[tuple[int, bytes]] = []
        self._cond = threading.Condition()
        for cob in cob_ids:
            network.subscribe(cob, self._on)

    def _on(self, can_id, data, timestamp):
        with self._cond:
            self.frames.append((can_id, bytes(data)))
            self._cond.notify_all()

    def of(self, cob: int) -> list[bytes]:
        with self._cond:
            return [d for c, d in self.frames if c == cob]

    def wait_count(self, cob: int, n: int, timeout: float = WAIT) -> list[bytes]:
        with self._cond:
            self._cond.wait_for(lambda: len([1 for c, _ in self.frames if c == cob]) >= n, timeout)
        got = self.of(cob)
        assert len(got) >= n, f"expected {n} frames on 0x{cob:03X}, got {len(got)}"
        return got


class Rig:
    """A SimArm of the ur10 profile and a canopen master on one virtual bus."""

    def __init__(self, profile, channel: str, **arm_kwargs):
        self.profile = profile
        self.clock = ManualClock(100.0)
        self.master = canopen.Network(open_bus(f"virtual:{channel}"))
        self.master.NOTIFIER_CYCLE = 0.05  # quick teardown
        self.master.connect()
        ids = [m.node_id for m in profile.drives]
        cobs = [0x700 + i for i in ids] + [0x180 + i for i in ids] + [0x280 + i for i in ids] + [0x80 + i for i in ids]
        self.log = FrameLog(self.master, cobs)
        self.nodes = {i: self.master.add_node(i, str(DEFAULT_EDS)) for i in ids}
        self.arm = SimArm(profile, open_bus(f"virtual:{channel}"), clock=self.clock, **arm_kwargs)
        self.arm.start()
        for i in ids:
            self.log.wait_count(0x700 + i, 1)

    def close(self):
        self.arm.close()
        self.master.disconnect()

    def barrier(self, node_id: int = 1) -> None:
        """An SDO round trip: every frame sent before it has been processed by the drives."""
        self.nodes[node_id].sdo[0x1000].raw

    def start_nmt(self, node_id: int) -> None:
        self.nodes[node_id].nmt.state = "OPERATIONAL"
        assert self.arm.drive(node_id).wait_until(lambda d: d.nmt_state == "OPERATIONAL", WAIT)

    def sync(self, node_id: int = 1) -> bytes:
        """One SYNC; returns the TPDO1 answer of ``node_id``."""
        before = len(self.log.of(0x180 + node_id))
        self.master.sync.transmit()
        return self.log.wait_count(0x180 + node_id, before + 1)[before]

    def enable_csp(self, node_id: int = 1):
        """Mode 8, state machine to operation enabled (SDO), PDO config read, NMT operational."""
        n = self.nodes[node_id]
        n.sdo[0x6060].raw = 8
        for cw in (0x06, 0x07, 0x0F):
            n.sdo[0x6040].raw = cw
        assert n.sdo[0x6041].raw & 0x6F == 0x27
        n.tpdo.read()
        n.rpdo.read()
        n.nmt.state = "OPERATIONAL"
        drive = self.arm.drive(node_id)
        assert drive.wait_until(lambda d: d.nmt_state == "OPERATIONAL", WAIT)
        return n

    def send_target(self, node_id: int, counts: int, controlword: int = 0x0F):
        n = self.nodes[node_id]
        n.rpdo[1]["Controlword"].raw = controlword
        n.rpdo[1]["Target position"].raw = counts
        n.rpdo[1].transmit()


_counter = itertools.count()


@pytest.fixture(scope="module")
def profile():
    return load_profile("ur10")


@pytest.fixture
def rig(profile):
    r = Rig(profile, f"simdrive-{os.getpid()}-{next(_counter)}-{uuid.uuid4().hex[:6]}")
    yield r
    r.close()


def tpdo1(data: bytes) -> tuple[int, int]:
    """(statusword, position actual) from a default TPDO1 payload."""
    assert len(data) == 6
    return int.from_bytes(data[:2], "little"), int.from_bytes(data[2:6], "little", signed=True)


def emcy_code(data: bytes) -> int:
    return int.from_bytes(data[:2], "little")


# ============================================================================ EDS

U8, I8, U16, I16, U32, I32 = 0x05, 0x02, 0x06, 0x03, 0x07, 0x04
EDS_OBJECTS = [  # index, sub, data type, access, PDO-mappable, default (None: not checked)
    (0x1000, 0, U32, "ro", False, 0x00020192), (0x1001, 0, U8, "ro", True, 0),
    (0x1005, 0, U32, "rw", False, 0x80), (0x1014, 0, U32, "rw", False, 0x80 + 3),
    (0x1016, 1, U32, "rw", False, 0), (0x1017, 0, U16, "rw", False, 0),
    (0x1400, 1, U32, "rw", False, 0x200 + 3), (0x1400, 2, U8, "rw", False, 1),
    (0x1600, 0, U8, "rw", False, 2), (0x1600, 1, U32, "rw", False, 0x60400010), (0x1600, 2, U32, "rw", False, 0x607A0020),
    (0x1401, 1, U32, "rw", False, 0x80000000 | (0x300 + 3)),
    (0x1800, 1, U32, "rw", False, 0x180 + 3), (0x1800, 2, U8, "rw", False, 1),
    (0x1A00, 0, U8, "rw", False, 2), (0x1A00, 1, U32, "rw", False, 0x60410010), (0x1A00, 2, U32, "rw", False, 0x60640020),
    (0x1801, 1, U32, "rw", False, 0x80000000 | (0x280 + 3)),
    (0x603F, 0, U16, "ro", True, 0), (0x6040, 0, U16, "rww", True, 0), (0x6041, 0, U16, "ro", True, None),
    (0x605A, 0, I16, "rw", False, 2), (0x6060, 0, I8, "rww", True, 0), (0x6061, 0, I8, "ro", True, None),
    (0x6062, 0, I32, "ro", True, None), (0x6064, 0, I32, "ro", True, None), (0x6065, 0, U32, "rw", False, None),
    (0x6066, 0, U16, "rw", False, None), (0x606C, 0, I32, "ro", True, None), (0x6077, 0, I16, "ro", True, None),
    (0x607A, 0, I32, "rww", True, None), (0x607D, 1, I32, "rw", False, None), (0x607D, 2, I32, "rw", False, None),
    (0x60C2, 1, U8, "rw", False, 4), (0x60C2, 2, I8, "rw", False, -3), (0x60F4, 0, I32, "ro", True, None),
]


def test_eds_declares_the_cia402_objects_right():
    od = canopen.import_od(str(DEFAULT_EDS), 3)
    for index, sub, dtype, access, mappable, default in EDS_OBJECTS:
        obj = od[index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
        where = f"0x{index:04X}:{sub}"
        assert (var.data_type, var.access_type, var.pdo_mappable) == (dtype, access, mappable), where
        if default is not None:
            assert var.default == default, where


def test_every_object_reads_back_by_sdo(rig):
    n, drive = rig.nodes[2], rig.arm.drive(2)
    count = 0
    for obj in n.object_dictionary.values():
        variables = [obj] if isinstance(obj, canopen.objectdictionary.ODVariable) else list(obj.values())
        for var in variables:
            sdo = n.sdo[var.index] if var.subindex == 0 and var is obj else n.sdo[var.index][var.subindex]
            assert sdo.raw == drive.read_object(var.index, var.subindex), f"0x{var.index:04X}:{var.subindex}"
            count += 1
    assert count >= 95
    assert n.sdo[0x1008].raw == "vsgate sim servo"  # segmented upload


# ============================================================================ boot, SDO

def test_every_drive_boots_pre_operational_at_home(rig, profile):
    for mapping, q in zip(profile.drives, profile.home):
        i = mapping.node_id
        assert rig.log.of(0x700 + i)[0] == b"\x00"  # boot-up
        drive = rig.arm.drive(i)
        assert drive.nmt_state == "PRE-OPERATIONAL"
        assert drive.state is Cia402State.SWITCH_ON_DISABLED
        n = rig.nodes[i]
        assert n.sdo[0x6041].raw == 0x0250
        assert n.sdo[0x6064].raw == int(mapping.to_counts(q))
        assert n.sdo[0x1000].raw == 0x00020192
    assert rig.arm.positions() == pytest.approx(profile.home, abs=1e-6)


def test_commissioning_values_come_from_the_profile(rig, profile):
    n, m = rig.nodes[2], profile.drives[1]  # direction -1: limits swapped into order
    lo, hi = sorted(int(c) for c in m.to_counts(profile.position_limits[1]))
    assert (n.sdo[0x607D][1].raw, n.sdo[0x607D][2].raw) == (lo, hi)
    assert n.sdo[0x6065].raw == round(0.1 * abs(m.counts_per_rad))
    assert (n.sdo[0x60C2][1].raw, n.sdo[0x60C2][2].raw) == (4, -3)
    assert n.sdo[0x6085].raw == round(profile.acceleration_limits[1] * abs(m.counts_per_rad))


RW_OBJECTS = [
    (0x1005, None, 0x80), (0x1014, None, 0x81), (0x1016, 1, (GATEWAY_NODE_ID << 16) | 300), (0x1017, None, 250),
    (0x6007, None, 3), (0x605A, None, 6), (0x605E, None, 1), (0x6060, None, 8), (0x6065, None, 12345),
    (0x6066, None, 20), (0x6067, None, 77), (0x607A, None, -4242), (0x607D, 1, -1000), (0x607D, 2, 1000),
    (0x6085, None, 500000), (0x60C2, 1, 2), (0x60C2, 2, -3), (0x1400, 2, 1), (0x1800, 2, 1), (0x1800, 5, 0),
]


@pytest.mark.parametrize("index,sub,value", RW_OBJECTS, ids=lambda v: hex(v) if isinstance(v, int) else str(v))
def test_sdo_write_read_back(rig, index, sub, value):
    n = rig.nodes[1]
    var = n.sdo[index] if sub is None else n.sdo[index][sub]
    var.raw = value
    assert var.raw == value
    assert rig.arm.drive(1).read_object(index, sub or 0) == value


RO_OBJECTS = [0x1000, 0x1001, 0x603F, 0x6041, 0x6061, 0x6062, 0x6064, 0x606C, 0x6077, 0x60F4, 0x6502]


@pytest.mark.parametrize("index", RO_OBJECTS, ids=hex)
def test_sdo_read_only_objects_refuse_writes(rig, index):
    n = rig.nodes[1]
    before = n.sdo[index].raw
    with pytest.raises(SdoAbortedError) as exc:
        n.sdo[index].raw = 1
    assert exc.value.code == 0x06010002
    assert n.sdo[index].raw == before


def test_sdo_refuses_bad_values(rig):
    n = rig.nodes[1]
    for index, sub, value, code in [
        (0x6060, None, 1, 0x06090030),      # profile position mode not supported
        (0x605A, None, 9, 0x06090031),      # above EDS high limit
        (0x60C2, 1, 0, 0x06090032),         # zero interpolation period
        (0x1016, 1, (1 << 16) | 100, 0x06090030),  # drive 1 cannot monitor itself
        (0x1005, None, 0x40000080, 0x06090030),  # would make the drive a SYNC producer
    ]:
        var = n.sdo[index] if sub is None else n.sdo[index][sub]
        with pytest.raises(SdoAbortedError) as exc:
            var.raw = value
        assert exc.value.code == code, (hex(index), hex(exc.value.code))
    with pytest.raises(SdoAbortedError) as exc:
        n.sdo.upload(0x2000, 0)
    assert exc.value.code == 0x06020000
    assert n.sdo[0x6061].raw == 0  # mode display unchanged


def test_interpolation_period_encoding():
    encode = InterpolationTimePeriod.from_seconds
    assert encode(0.004) == InterpolationTimePeriod(4, -3)
    assert encode(0.0025) == InterpolationTimePeriod(25, -4)
    assert encode(0.001) == InterpolationTimePeriod(1, -3)


# ============================================================================ state machine

def sw(n) -> int:
    return n.sdo[0x6041].raw


def test_state_machine_walks_every_transition(rig):
    n, drive = rig.nodes[1], rig.arm.drive(1)
    n.sdo[0x6060].raw = 8
    cw = lambda v: setattr(n.sdo[0x6040], "raw", v)  # noqa: E731

    assert sw(n) == 0x0250                       # switch on disabled (0x0040 / 0x004F)
    cw(0x06); assert sw(n) == 0x0231             # 2 shutdown -> ready to switch on
    cw(0x07); assert sw(n) == 0x0233             # 3 switch on -> switched on
    cw(0x0F); assert sw(n) == 0x1637             # 4 -> operation enabled, CSP following, target reached
    cw(0x07); assert sw(n) == 0x0233             # 5 disable operation -> switched on
    cw(0x06); assert sw(n) == 0x0231             # 6 shutdown -> ready to switch on
    cw(0x00); assert sw(n) == 0x0250             # 7 disable voltage -> switch on disabled
    cw(0x06); cw(0x02); assert sw(n) == 0x0250   # 7 quick stop from ready to switch on
    cw(0x06); cw(0x0F); assert sw(n) == 0x1637   # 3+4 switch on + enable operation
    cw(0x06); assert sw(n) == 0x0231             # 8 shutdown from operation enabled
    cw(0x0F); cw(0x00); assert sw(n) == 0x0250   # 9 disable voltage from operation enabled
    cw(0x06); cw(0x07); cw(0x00); assert sw(n) == 0x0250  # 10 disable voltage from switched on
    cw(0x06); cw(0x07); cw(0x02); assert sw(n) == 0x0250  # 10 quick stop from switched on
    cw(0x06); cw(0x0F); cw(0x02)                 # 11 quick stop -> quick stop active
    assert sw(n) == 0x0617                       # 0x0007/0x006F, stop finished (bit 10)
    rig.master.sync.transmit()                   # 12 automatic (0x605A = 2) once at standstill
    assert sw(n) == 0x0250
    n.sdo[0x605A].raw = 6                        # stay in quick stop active
    cw(0x06); cw(0x0F); cw(0x02); rig.master.sync.transmit()
    assert sw(n) == 0x0617
    cw(0x0F); assert sw(n) == 0x1637             # 16 enable operation -> operation enabled
    cw(0x02); cw(0x00); assert sw(n) == 0x0250   # 12 disable voltage from quick stop active
    cw(0x06); cw(0x0F)
    drive.inject_fault(0x2310)                   # 13 + 14 at standstill
    assert sw(n) == 0x0218                       # fault 0x0008/0x004F
    assert n.sdo[0x603F].raw == 0x2310 and n.sdo[0x1001].raw == 0x03
    cw(0x06); cw(0x0F); assert sw(n) == 0x0218   # commands ignored in fault
    cw(0x80); assert sw(n) == 0x0250             # 15 fault reset (rising edge of bit 7)
    assert n.sdo[0x603F].raw == 0 and n.sdo[0x1001].raw == 0

    numbers = [t.number for t in drive.transitions]
    assert set(numbers) >= {1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16}
    for sword in (0x0250, 0x0231, 0x0233, 0x1637, 0x0617, 0x021F, 0x0218):
        assert Cia402State.from_statusword(sword).pattern == sword & Cia402State.from_statusword(sword).mask


def test_fault_reset_bit_outside_fault_does_not_hide_the_command(rig):
    n = rig.nodes[1]
    n.sdo[0x6040].raw = 0x06
    n.sdo[0x6040].raw = 0x87  # switch on with bit 7 rising: no fault to reset, so it is "switch on"
    assert sw(n) == 0x0233


def test_fault_reset_needs_a_rising_edge(rig):
    n, drive = rig.nodes[1], rig.arm.drive(1)
    n.sdo[0x6040].raw = 0x80
    drive.inject_fault(0x4310)
    assert drive.state is Cia402State.FAULT
    n.sdo[0x6040].raw = 0x80          # bit 7 still high: no edge
    assert drive.state is Cia402State.FAULT
    n.sdo[0x6040].raw = 0x00
    n.sdo[0x6040].raw = 0x80
    assert drive.state is Cia402State.SWITCH_ON_DISABLED
    codes = [c for c, _ in drive.emcy_log]
    assert codes == [0x4310, 0x0000]  # fault, then error reset
    got = [emcy_code(d) for d in rig.log.wait_count(0x81, 2)]
    assert got == [0x4310, 0x0000]


# ============================================================================ CSP

def test_csp_latches_every_target_and_answers_every_sync(rig):
    n = rig.enable_csp(1)
    drive = rig.arm.drive(1)
    p0 = drive.position_counts
    sent, answers = [], []
    for k in range(60):
        target = p0 + 400 * min(k + 1, 40)  # ramp 400 counts/cycle for 40 cycles, then hold
        rig.send_target(1, target)
        sent.append(target)
        answers.append(tpdo1(rig.sync(1)))
    assert drive.latched_targets == sent
    assert len(rig.log.of(0x181)) == 60 and drive.missed_setpoints == 0
    positions = [p for _, p in answers]
    for (word, p), target in zip(answers[:40], sent[:40]):
        assert word & 0x6F == 0x27 and word & StatuswordBit.CSP_FOLLOWING_TARGET
        assert p0 < p < target  # actual trails a rising target
    assert all(b >= a for a, b in zip(positions, positions[1:]))  # no overshoot back and forth
    assert abs(positions[-1] - sent[-1]) < abs(positions[39] - sent[39])  # converging once held
    assert n.sdo[0x6062].raw == sent[-1]
    assert n.sdo[0x60F4].raw == sent[-1] - drive.position_counts


def test_csp_without_new_target_holds_and_counts_missed(rig):
    rig.enable_csp(1)
    drive = rig.arm.drive(1)
    p0 = drive.position_counts
    rig.send_target(1, p0 + 100)
    rig.sync()
    rig.sync()  # no RPDO in between
    log = drive.latch_log
    assert [(t.counts, t.fresh) for t in log] == [(p0 + 100, True), (p0 + 100, False)]
    assert drive.missed_setpoints == 1


def test_no_motion_without_csp_mode(rig):
    n = rig.nodes[1]
    for cw in (0x06, 0x07, 0x0F):
        n.sdo[0x6040].raw = cw
    n.tpdo.read(); n.rpdo.read()
    n.nmt.state = "OPERATIONAL"
    drive = rig.arm.drive(1)
    drive.wait_until(lambda d: d.nmt_state == "OPERATIONAL")
    p0 = drive.position_counts
    rig.send_target(1, p0 + 5000)
    word, p = tpdo1(rig.sync())
    assert p == p0 and drive.latched_targets == []
    assert word == 0x0637  # operation enabled, not following (bit 12 clear)


def test_pdos_only_in_operational(rig):
    n, drive = rig.nodes[1], rig.arm.drive(1)
    n.sdo[0x6060].raw = 8
    for cw in (0x06, 0x07, 0x0F):
        n.sdo[0x6040].raw = cw
    n.tpdo.read()
    n.rpdo.read()
    p0 = drive.position_counts
    rig.send_target(1, p0 + 100)  # pre-operational: RPDO ignored
    rig.master.sync.transmit()    # SYNC still runs the drive cycle, but no TPDO answers it
    rig.barrier()
    assert rig.log.of(0x181) == []
    assert drive.latched_targets == [p0] and drive.latch_log[0].fresh is False
    rig.start_nmt(1)
    rig.send_target(1, p0 + 100)
    assert tpdo1(rig.sync())[0] & 0x6F == 0x27
    assert drive.latched_targets == [p0, p0 + 100]


def test_reads_from_another_thread_are_consistent(rig):
    rig.enable_csp(1)
    drive = rig.arm.drive(1)
    p0 = drive.position_counts
    stop, problems, seen = threading.Event(), [], []

    def reader():
        last = 0
        while not stop.is_set():
            log, word, pos = drive.latch_log, drive.statusword, drive.position_counts
            if len(log) < last or any(b.sync_count <= a.sync_count for a, b in zip(log, log[1:])):
                problems.append(("latch log", len(log), last))
            if Cia402State.from_statusword(word) is not Cia402State.OPERATION_ENABLED:
                problems.append(("statusword", hex(word)))
            if not p0 <= pos <= p0 + 100 * 80:
                problems.append(("position", pos))
            last = len(log)
            seen.append(last)

    t = threading.Thread(target=reader)
    t.start()
    try:
        for k in range(80):
            rig.send_target(1, p0 + 100 * (k + 1))
            rig.sync()
    finally:
        stop.set()
        t.join(WAIT)
    assert problems == [] and len(seen) > 0
    assert drive.latched_targets == [p0 + 100 * (k + 1) for k in range(80)]


# ============================================================================ faults

def test_following_error_faults_with_emcy_8611(rig):
    n = rig.enable_csp(1)
    drive = rig.arm.drive(1)
    n.sdo[0x6065].raw = 200  # counts
    p0 = drive.position_counts
    rig.send_target(1, p0 + 150)
    word, _ = tpdo1(rig.sync())
    assert word & 0x6F == 0x27 and not word & StatuswordBit.CSP_FOLLOWING_ERROR
    rig.send_target(1, p0 + 5000)  # step far beyond the window
    word, _ = tpdo1(rig.sync())
    assert word & StatuswordBit.CSP_FOLLOWING_ERROR
    assert Cia402State.from_statusword(word) in (Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT)
    emcy = rig.log.wait_count(0x81, 1)[0]
    assert emcy_code(emcy) == EmcyCode.FOLLOWING_ERROR and emcy[2] & 0x01
    assert n.sdo[0x603F].raw == EmcyCode.FOLLOWING_ERROR
    for _ in range(50):  # fault reaction ramps the axis to standstill
        if drive.state is Cia402State.FAULT:
            break
        rig.sync()
    assert drive.state is Cia402State.FAULT and drive.velocity_counts == 0.0
    n.sdo[0x6040].raw = 0x00
    n.sdo[0x6040].raw = 0x80
    assert sw(n) == 0x0250  # bit 13 cleared with the fault


def test_following_error_time_out_delays_the_fault(rig):
    n = rig.enable_csp(1)
    drive = rig.arm.drive(1)
    n.sdo[0x6065].raw = 200
    n.sdo[0x6066].raw = 10  # ms: with a 4 ms period the error must persist for 3 SYNCs
    p0 = drive.position_counts
    states = []
    for _ in range(4):
        rig.send_target(1, p0 + 100000)
        states.append(Cia402State.from_statusword(tpdo1(rig.sync())[0]))
    assert states[:2] == [Cia402State.OPERATION_ENABLED] * 2
    assert states[2] in (Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT)


def test_target_outside_software_limits_faults_and_does_not_move(rig):
    n = rig.enable_csp(1)
    drive = rig.arm.drive(1)
    p0 = drive.position_counts
    n.sdo[0x607D][2].raw = p0 + 500
    rig.send_target(1, p0 + 400)
    rig.sync()
    p1 = drive.position_counts
    rig.send_target(1, p0 + 600)
    word, p = tpdo1(rig.sync())
    assert word & StatuswordBit.INTERNAL_LIMIT_ACTIVE
    assert emcy_code(rig.log.wait_count(0x81, 1)[0]) == EmcyCode.REFERENCE_LIMIT
    assert drive.refused_targets == [p0 + 600]
    assert drive.latched_targets == [p0 + 400]
    for _ in range(20):
        rig.sync()
    assert drive.state is Cia402State.FAULT
    assert drive.position_counts <= p0 + 500  # never went past the limit
    assert drive.position_counts >= p1


def test_target_step_faster_than_max_profile_velocity_faults(rig, profile):
    n = rig.enable_csp(1)
    drive = rig.arm.drive(1)
    vmax = n.sdo[0x607F].raw  # counts/s, from the profile's joint velocity limit
    assert vmax == pytest.approx(profile.velocity_limits[0] * abs(profile.drives[0].counts_per_rad), abs=1)
    step = int(vmax * 0.004)  # the most one 4 ms period may move
    n.sdo[0x6065].raw = 0xFFFFFFFF  # following error check off: only the speed check acts
    p0 = drive.position_counts
    targets = [p0 + 50000, p0 + 50000 + step, p0 + 50000 + 2 * step]  # first step from actual is exempt
    for t in targets:
        rig.send_target(1, t)
        rig.sync()
    assert drive.latched_targets == targets and drive.state is Cia402State.OPERATION_ENABLED
    rig.send_target(1, targets[-1] + step + 2)  # 2 counts too far
    word, _ = tpdo1(rig.sync())
    assert word & StatuswordBit.INTERNAL_LIMIT_ACTIVE
    assert emcy_code(rig.log.wait_count(0x81, 1)[0]) == EmcyCode.VELOCITY
    assert drive.speed_violations == [(targets[-1], targets[-1] + step + 2)]
    assert drive.latched_targets == targets


def test_heartbeat_loss_quick_stops_then_faults(rig):
    n = rig.enable_csp(1)
    drive = rig.arm.drive(1)
    n.sdo[0x1016][1].raw = (GATEWAY_NODE_ID << 16) | 500  # watch node 127, 500 ms
    hb = lambda: rig.master.send_message(0x700 + GATEWAY_NODE_ID, b"\x05")  # noqa: E731
    hb()
    rig.sync()  # frames are ordered: the heartbeat has been processed once the TPDO is back
    p0 = drive.position_counts
    for k in range(30):  # move at 20000 counts/cycle, gateway heartbeat every 0.1 s (clock)
        if k % 5 == 0:
            hb()
        rig.clock.advance(0.02)
        rig.send_target(1, p0 + 20000 * (k + 1))
        rig.sync()
    assert drive.state is Cia402State.OPERATION_ENABLED
    assert drive.velocity_counts > 0
    rig.clock.advance(0.3)   # about 0.4 s since the last heartbeat: still fine
    rig.arm.tick()
    assert drive.state is Cia402State.OPERATION_ENABLED
    rig.clock.advance(0.2)   # about 0.6 s > 0.5 s
    rig.arm.tick()
    assert drive.state is Cia402State.FAULT_REACTION_ACTIVE  # quick stop ramp
    assert emcy_code(rig.log.wait_count(0x81, 1)[0]) == EmcyCode.HEARTBEAT
    velocities = [drive.velocity_counts]
    for _ in range(200):
        if drive.state is Cia402State.FAULT:
            break
        rig.sync()
        velocities.append(drive.velocity_counts)
    assert drive.state is Cia402State.FAULT and n.sdo[0x603F].raw == EmcyCode.HEARTBEAT
    assert all(b <= a for a, b in zip(velocities, velocities[1:])) and velocities[-1] == 0.0
    assert len(velocities) > 2  # it decelerated over several cycles, not at once
    assert n.sdo[0x1001].raw & 0x10  # communication error bit


def test_heartbeat_loss_without_syncs_is_seen_by_tick(rig):
    n = rig.nodes[1]
    drive = rig.arm.drive(1)
    n.sdo[0x6007].raw = 3  # quick stop instead of fault
    n.sdo[0x1016][1].raw = (GATEWAY_NODE_ID << 16) | 200
    n.sdo[0x6060].raw = 8
    for cw in (0x06, 0x07, 0x0F):
        n.sdo[0x6040].raw = cw
    rig.master.send_message(0x700 + GATEWAY_NODE_ID, b"\x05")
    rig.barrier()  # heartbeat processed
    rig.clock.advance(0.3)
    rig.arm.tick()
    assert drive.state in (Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED)
    rig.clock.advance(0.1)
    rig.arm.tick()
    assert drive.state is Cia402State.SWITCH_ON_DISABLED  # 0x605A = 2: quick stop ends disabled
    assert emcy_code(rig.log.wait_count(0x81, 1)[0]) == EmcyCode.HEARTBEAT


def test_heartbeat_queued_behind_syncs_is_not_taken_for_lost(rig):
    """While SYNCs flow, the verdict is taken in frame order by the SYNC handler, not by tick()."""
    rig.enable_csp(1)
    n, drive = rig.nodes[1], rig.arm.drive(1)
    n.sdo[0x1016][1].raw = (GATEWAY_NODE_ID << 16) | 500
    rig.master.send_message(0x700 + GATEWAY_NODE_ID, b"\x05")
    rig.clock.advance(0.45)
    rig.sync()
    rig.clock.advance(0.15)  # 0.6 s since the heartbeat by the clock, but a SYNC 0.15 s ago
    rig.arm.tick()
    assert drive.state is Cia402State.OPERATION_ENABLED
    rig.master.send_message(0x700 + GATEWAY_NODE_ID, b"\x05")  # it was only late, e.g. queued
    rig.sync()
    assert drive.state is Cia402State.OPERATION_ENABLED
    rig.clock.advance(0.3)   # SYNCs stopped for longer than half the consumer time: tick decides
    rig.arm.tick()
    assert drive.state is Cia402State.OPERATION_ENABLED  # 0.3 s since the heartbeat
    rig.clock.advance(0.25)
    rig.arm.tick()
    assert drive.state in (Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT)


def test_heartbeat_monitoring_starts_with_first_heartbeat(rig):
    n, drive = rig.nodes[1], rig.arm.drive(1)
    n.sdo[0x1016][1].raw = (GATEWAY_NODE_ID << 16) | 100
    rig.clock.advance(10.0)
    rig.arm.tick()
    assert drive.state is Cia402State.SWITCH_ON_DISABLED and drive.emcy_log == []


def test_heartbeat_producer_follows_0x1017_on_the_clock(rig):
    n = rig.nodes[3]
    n.sdo[0x1017].raw = 100
    before = len(rig.log.of(0x703))
    rig.clock.advance(0.06)
    rig.arm.tick()
    rig.clock.advance(0.06)
    rig.arm.tick()            # 0.12 s: one heartbeat (due at 0.1)
    rig.clock.advance(0.03)
    rig.arm.tick()            # 0.15 s: none (next due at 0.2)
    rig.clock.advance(0.06)
    rig.arm.tick()            # 0.21 s: second
    frames = rig.log.wait_count(0x703, before + 2)
    assert n.sdo[0x1017].raw == 100  # SDO round trip after the ticks: no third heartbeat queued before it
    assert rig.log.of(0x703)[before:] == [b"\x7f", b"\x7f"]
    assert frames[before] == b"\x7f"


def test_rpdo_length_error_is_reported_and_ignored(rig):
    rig.enable_csp(1)
    drive = rig.arm.drive(1)
    p0 = drive.position_counts
    rig.master.send_message(0x201, b"\x0f\x00\x01")  # 3 bytes, mapping needs 6
    rig.sync()
    assert emcy_code(rig.log.wait_count(0x81, 1)[0]) == EmcyCode.PDO_LENGTH
    assert drive.latched_targets == [p0]  # held value, not a corrupted one
    assert drive.state is Cia402State.OPERATION_ENABLED


# ============================================================================ test hooks

def test_go_silent_stops_every_frame(rig):
    rig.enable_csp(1)
    n, drive = rig.nodes[1], rig.arm.drive(1)
    n.sdo[0x1017].raw = 100
    rig.start_nmt(2)
    drive.go_silent()
    rig.clock.advance(0.25)
    rig.arm.tick()
    before = len(rig.log.of(0x181))
    rig.sync(2)  # drive 2 answers this SYNC; drive 1's answer would have come first
    with pytest.raises(SdoCommunicationError):
        n.sdo[0x6041].raw
    assert len(rig.log.of(0x181)) == before
    assert rig.log.of(0x701) == [b"\x00"]  # only the boot-up, no heartbeat
    drive.go_silent(False)
    assert n.sdo[0x6041].raw & 0x6F == 0x27


def test_drop_frames_tx_count_and_rx_predicate(rig):
    rig.enable_csp(1)
    drive = rig.arm.drive(1)
    rig.enable_csp(2)
    before = len(rig.log.of(0x181))
    drive.drop_frames(1)              # the next frame drive 1 sends: its TPDO1
    rig.sync(2)
    rig.sync(1)
    assert len(rig.log.of(0x181)) == before + 1
    p0 = drive.position_counts
    drive.drop_frames(lambda cob, data: cob == 0x201, direction="rx")  # lose every RPDO1
    rig.send_target(1, p0 + 999)
    rig.sync(1)
    assert drive.latch_log[-1].fresh is False and drive.latched_targets[-1] != p0 + 999
    drive.clear_drops()
    rig.send_target(1, p0 + 999)
    rig.sync(1)
    assert drive.latched_targets[-1] == p0 + 999


# ============================================================================ PDO configuration by the master

def test_master_remaps_tpdo1_and_the_drive_follows(rig):
    n, drive = rig.nodes[1], rig.arm.drive(1)
    n.tpdo.read()
    n.rpdo.read()
    n.tpdo[1].clear()
    n.tpdo[1].add_variable(0x6041)
    n.tpdo[1].add_variable(0x606C)
    n.tpdo[1].trans_type = 2  # every 2nd SYNC
    n.tpdo[1].enabled = True
    n.tpdo[1].save()
    assert n.sdo[0x1A00][0].raw == 2 and n.sdo[0x1A00][2].raw == 0x606C0020
    n.sdo[0x6060].raw = 8
    for cw in (0x06, 0x07, 0x0F):
        n.sdo[0x6040].raw = cw
    rig.start_nmt(1)
    rig.start_nmt(2)
    p0 = drive.position_counts
    for k in range(4):
        rig.send_target(1, p0 + 1000 * (k + 1))
        rig.sync(2)  # drive 1 answers before drive 2 when it answers at all
    frames = rig.log.of(0x181)
    assert len(frames) == 2  # SYNC 2 and 4
    word = int.from_bytes(frames[-1][:2], "little")
    velocity = int.from_bytes(frames[-1][2:6], "little", signed=True)
    assert word & 0x6F == 0x27 and velocity > 0 and len(frames[-1]) == 6


def test_pdo_mapping_rules_are_enforced(rig):
    n = rig.nodes[1]
    with pytest.raises(SdoAbortedError) as exc:  # mapping changed while the PDO is valid
        n.sdo[0x1A00][0].raw = 0
    assert exc.value.code == 0x06010000
    n.sdo[0x1800][1].raw = 0x80000181  # disable
    n.sdo[0x1A00][0].raw = 0
    with pytest.raises(SdoAbortedError) as exc:
        n.sdo[0x1A00][1].raw = 0x60650020  # following error window is not PDO-mappable
    assert exc.value.code == 0x06040041
    with pytest.raises(SdoAbortedError) as exc:
        n.sdo[0x1A00][1].raw = 0x60410020  # statusword is 16 bits, not 32
    assert exc.value.code == 0x06040041
    with pytest.raises(SdoAbortedError) as exc:
        n.sdo[0x1600][1].raw = 0x60410010  # RPDO cannot write the read-only statusword
    assert exc.value.code == 0x06010000  # (RPDO1 still valid)
    for sub, val in enumerate([0x60640020, 0x606C0020, 0x60410010], start=1):
        n.sdo[0x1A00][sub].raw = val
    with pytest.raises(SdoAbortedError) as exc:
        n.sdo[0x1A00][0].raw = 3  # 80 bits > 64
    assert exc.value.code == 0x06040042
    n.sdo[0x1A00][0].raw = 2
    with pytest.raises(SdoAbortedError) as exc:
        n.sdo[0x1800][2].raw = 252  # RTR-only transmission not supported
    assert exc.value.code == 0x06090030
    n.sdo[0x1800][1].raw = 0x181
    with pytest.raises(SdoAbortedError) as exc:
        n.sdo[0x1800][1].raw = 0x191  # COB-ID change while valid
    assert exc.value.code == 0x06090030


def test_event_driven_tpdo_and_immediate_rpdo(rig):
    n, drive = rig.nodes[1], rig.arm.drive(1)
    n.tpdo.read()
    n.rpdo.read()
    n.tpdo[2].clear()
    n.tpdo[2].add_variable(0x6041)
    n.tpdo[2].trans_type = 255  # event driven: on change of the statusword
    n.tpdo[2].enabled = True
    n.tpdo[2].save()
    n.rpdo[1].trans_type = 255  # applied on reception, no SYNC needed
    n.rpdo[1].save()
    rig.start_nmt(1)
    assert rig.log.wait_count(0x281, 1)[0] == b"\x50\x02"  # current value on entering OPERATIONAL
    rig.send_target(1, drive.position_counts, controlword=0x06)
    frames = rig.log.wait_count(0x281, 2)
    assert int.from_bytes(frames[-1], "little") == 0x0231  # ready to switch on, no SYNC sent
    rig.send_target(1, drive.position_counts, controlword=0x07)
    assert int.from_bytes(rig.log.wait_count(0x281, 3)[-1], "little") == 0x0233
    rig.send_target(1, drive.position_counts, controlword=0x07)  # no change: no TPDO
    rig.barrier()
    assert len(rig.log.of(0x281)) == 3 and drive.sync_count == 0


def test_sync_and_emcy_cob_ids_follow_their_objects(rig):
    rig.enable_csp(1)
    n, drive = rig.nodes[1], rig.arm.drive(1)
    n.sdo[0x1005].raw = 0x90
    rig.master.sync.transmit()  # old SYNC COB-ID: ignored
    rig.master.send_message(0x90, b"")
    rig.log.wait_count(0x181, 1)
    rig.barrier()
    assert drive.sync_count == 1 and len(rig.log.of(0x181)) == 1
    n.sdo[0x1014].raw = 0x80000081  # EMCY disabled
    drive.inject_fault(0x5000)
    rig.barrier()
    assert rig.log.of(0x81) == [] and drive.emcy_log == [(0x5000, 0x01)]
    assert n.sdo[0x603F].raw == 0x5000  # the fault is still visible by SDO


# ============================================================================ NMT

def test_nmt_stop_silences_sdo_but_not_heartbeat(rig):
    n, drive = rig.nodes[1], rig.arm.drive(1)
    n.sdo[0x1017].raw = 100
    n.nmt.state = "STOPPED"
    assert drive.wait_until(lambda d: d.nmt_state == "STOPPED")
    with pytest.raises(SdoCommunicationError):
        n.sdo[0x6041].raw
    rig.clock.advance(0.15)
    rig.arm.tick()
    assert rig.log.wait_count(0x701, 2)[-1] == b"\x04"
    n.nmt.state = "PRE-OPERATIONAL"
    assert drive.wait_until(lambda d: d.nmt_state == "PRE-OPERATIONAL")
    assert n.sdo[0x6041].raw == 0x0250


def test_nmt_resets_restore_parameters_and_boot_again(rig, profile):
    n, drive = rig.nodes[1], rig.arm.drive(1)
    window = n.sdo[0x6065].raw
    n.sdo[0x1017].raw = 300
    n.sdo[0x6065].raw = 7
    n.nmt.send_command(0x82)  # reset communication: 0x1017 back, 0x6065 kept
    rig.log.wait_count(0x701, 2)
    assert drive.wait_until(lambda d: d.nmt_state == "PRE-OPERATIONAL")
    assert n.sdo[0x1017].raw == 0 and n.sdo[0x6065].raw == 7
    n.nmt.send_command(0x81)  # reset node: application parameters back to commissioning values
    rig.log.wait_count(0x701, 3)
    assert n.sdo[0x6065].raw == window
    assert drive.state is Cia402State.SWITCH_ON_DISABLED


def test_leaving_operational_while_enabled_faults(rig):
    n = rig.enable_csp(1)
    drive = rig.arm.drive(1)
    n.nmt.state = "PRE-OPERATIONAL"
    assert drive.wait_until(lambda d: d.state is Cia402State.FAULT)
    assert emcy_code(rig.log.wait_count(0x81, 1)[0]) == 0x8100


# ============================================================================ command line

@pytest.mark.parametrize("argv,named", [
    (["--initial", "0,1"], "--initial: expected 6"),
    (["--initial", "0,1,2,x,4,5"], "--initial[3]"),
    (["--initial", "9,0,0,0,0,0"], "outside its limits"),
    (["--can", "remote:ws://10.1.2.3:5000"], "not loopback"),
    (["--can", "virtual"], "INTERFACE:CHANNEL"),
    (["--serve-bus", "70000"], "--serve-bus"),
])
def test_sim_drives_command_rejects_bad_arguments(argv, named, capsys):
    from vsgate.cli import main

    assert main(["sim-drives", "--profile", "ur10", *argv]) == 2
    assert named in capsys.readouterr().err


def test_sim_drives_command_serves_its_own_loopback_bus(profile):
    from drivers.bus import free_loopback_port

    port = free_loopback_port()
    proc = subprocess.Popen([sys.executable, "-m", "vsgate.cli", "sim-drives", "--profile", "ur10",
                             "--serve-bus", str(port), "--heartbeat-ms", "50"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == f"vsgate sim-drives: ready: ur10 drives 1,2,3,4,5,6 on remote:ws://127.0.0.1:{port}", \
            (line, proc.stderr.read() if proc.poll() is not None else "")
        master = canopen.Network(open_bus(f"remote:ws://127.0.0.1:{port}"))
        master.NOTIFIER_CYCLE = 0.05
        master.connect()
        try:
            n = master.add_node(6, str(DEFAULT_EDS))
            assert n.nmt.wait_for_heartbeat(WAIT) == "PRE-OPERATIONAL"  # 0x1017 preset to 50 ms
            assert n.sdo[0x6064].raw == int(profile.drives[5].to_counts(profile.home[5]))
        finally:
            master.disconnect()
    finally:
        proc.terminate()
        assert proc.wait(10) == 0


def test_sim_drives_command_survives_its_bus_server_dying_and_comes_back_on_a_new_one(profile):
    """The remote bus server dies: `vsgate sim-drives` says so once, keeps running, reconnects to a new
    server on the same port and its drives answer there (boot-up, heartbeat, SDO)."""
    channel = f"dies-{uuid.uuid4().hex[:8]}"
    server = RemoteBusServer(channel).start()
    proc = subprocess.Popen([sys.executable, "-m", "vsgate.cli", "sim-drives", "--profile", "ur10",
                             "--can", server.spec, "--heartbeat-ms", "50"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    replacement = None
    try:
        assert proc.stdout.readline().startswith("vsgate sim-drives: ready")
        server.stop()
        lost = proc.stdout.readline()
        assert lost.startswith(f"vsgate sim-drives: bus lost: {server.spec}"), lost
        assert proc.poll() is None
        replacement = RemoteBusServer(channel, port=server.port).start()
        master = canopen.Network(open_bus(replacement.spec))
        master.NOTIFIER_CYCLE = 0.05
        master.connect()
        try:
            n = master.add_node(6, str(DEFAULT_EDS))
            # boot-up ("INITIALISING" to canopen) or, if that came before we listened, the 50 ms heartbeat
            assert n.nmt.wait_for_heartbeat(30.0) in ("INITIALISING", "PRE-OPERATIONAL")
            assert n.sdo[0x6064].raw == int(profile.drives[5].to_counts(profile.home[5]))
        finally:
            master.disconnect()
        assert proc.stdout.readline().strip() == f"vsgate sim-drives: bus back: {server.spec}"
    finally:
        proc.terminate()
        try:
            assert proc.wait(10) == 0, proc.stderr.read()
        finally:
            if proc.poll() is None:
                proc.kill()
            if replacement is not None:
                replacement.stop()


# ============================================================================ across processes

def test_remote_bus_sim_drives_subprocess_boots_and_follows(profile):
    with RemoteBusServer(f"xproc-{uuid.uuid4().hex[:8]}") as server:
        master = canopen.Network(open_bus(server.spec))
        master.connect()
        log = FrameLog(master, [0x701, 0x181, 0x81])
        proc = subprocess.Popen(
            [sys.executable, "-m", "vsgate.cli", "sim-drives", "--profile", "ur10", "--can", server.spec,
             "--initial", "0.5,-1.9,1.9,-1.5708,-1.5708,0"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        try:
            line = proc.stdout.readline()
            assert line.startswith("vsgate sim-drives: ready"), (line, proc.stderr.read() if proc.poll() else "")
            log.wait_count(0x701, 1)
            n = master.add_node(1, str(DEFAULT_EDS))
            n.nmt.send_command(0x81)  # reset node: boot it from here
            log.wait_count(0x701, 2)
            assert n.sdo[0x6064].raw == int(profile.drives[0].to_counts(0.5))
            n.sdo[0x6060].raw = 8
            for cw in (0x06, 0x07, 0x0F):
                n.sdo[0x6040].raw = cw
            n.tpdo.read()
            n.rpdo.read()
            n.nmt.state = "OPERATIONAL"
            p0 = n.sdo[0x6064].raw
            for k in range(5):
                n.rpdo[1]["Controlword"].raw = 0x0F
                n.rpdo[1]["Target position"].raw = p0 + 100 * (k + 1)
                n.rpdo[1].transmit()
                master.sync.transmit()
                frames = log.wait_count(0x181, k + 1)
            word, p = tpdo1(frames[-1])
            assert word & 0x6F == 0x27 and p0 < p < p0 + 500
        finally:
            proc.terminate()
            assert proc.wait(10) == 0
            master.disconnect()


# ============================================================================ motor model

def test_tracking_axis_matches_fine_integration_and_trails_without_overshoot():
    from drivers.sim.motor import TrackingAxis

    omega, dt = 2 * 3.141592653589793 * 25, 0.004
    exact = TrackingAxis(0.0, omega)
    x, v, h = 0.0, 0.0, dt / 4000
    for k in range(50):
        demand = 1000.0 * min(k + 1, 30)  # ramp, then hold
        exact.track(demand, dt)
        for _ in range(4000):  # semi-implicit Euler on x'' = w^2 (r - x) - 2 w x'
            v += h * (omega * omega * (demand - x) - 2 * omega * v)
            x += h * v
        assert exact.state.position == pytest.approx(x, rel=1e-3, abs=1.0)
        assert exact.state.position <= demand + 1e-9  # never ahead of the demand
    v = 1000.0 / dt
    steady_lag = 2 * v / omega - v * dt / 2  # 2 v / w behind the ramp; the held demand leads it by v dt / 2
    probe = TrackingAxis(0.0, omega)
    for k in range(30):
        probe.track(1000.0 * (k + 1), dt)
    assert 30000.0 - probe.state.position == pytest.approx(steady_lag, rel=0.1)


def test_decelerate_stops_in_v_squared_over_2a():
    from drivers.sim.motor import TrackingAxis

    axis = TrackingAxis(0.0, 100.0)
    axis.state.velocity = 1000.0
    steps = 0
    while not axis.decelerate(5000.0, 0.004):
        steps += 1
        assert axis.state.velocity > 0
    assert axis.state.position == pytest.approx(1000.0 ** 2 / (2 * 5000.0))
    assert steps == 49 and axis.state.velocity == 0.0
