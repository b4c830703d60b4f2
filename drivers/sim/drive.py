"""Simulated CiA 402 servo drives on a CAN bus, for tests and the demo.

:class:`SimDrive` is one drive: a canopen ``LocalNode`` with the EDS
``drivers/vsgate_servo.eds`` plus everything ``LocalNode`` leaves out.
:class:`SimArm` is the six (or however many) drives of a profile on one
``canopen.Network`` (one bus, one notifier thread).

What a drive does (units: counts, counts/s, counts/s² at the drive; s):

NMT slave (CiA 301)
    Boot-up message when started and after reset node / reset communication,
    then PRE-OPERATIONAL. Commands start (OPERATIONAL), stop (STOPPED: only
    NMT and heartbeat, no SDO/PDO/EMCY/SYNC), enter pre-operational, reset
    node (application parameters 0x2000-0x9FFF back to EDS defaults plus the
    profile's commissioning values, then reset communication) and reset
    communication (0x1000-0x1FFF back to defaults, boot-up). PDOs only in
    OPERATIONAL. Heartbeat producer per 0x1017 (ms), driven by :meth:`tick`.
SDO server
    canopen's ``SdoServer``; writes are range-checked against the EDS limits
    and take effect: 0x1005 (SYNC COB-ID), 0x1014 (EMCY COB-ID, bit 31 =
    disabled), 0x1016 (consumer heartbeat), 0x1017, PDO parameters (see
    :mod:`drivers.sim.pdo`: RPDO/TPDO follow the written mapping, transmission
    types 0-240/254/255), 0x6040, 0x6060 (0 or 8 only, else abort 0x06090030),
    0x6065/0x6066/0x6067, 0x607D, 0x607F, 0x6085, 0x60C2.
    TPDOs: types 1-240 every n-th SYNC, 0 on SYNC when the data changed,
    254/255 whenever the mapped data changes (and on the event timer, sub 5).
    RPDOs: types 0-240 buffered until the next SYNC, 254/255 applied at once.
Not supported
    Node guarding (RTR), SDO block transfer (canopen's ``SdoServer`` aborts
    it), the SYNC counter byte and SYNC start value, PDO inhibit times,
    LSS, modes other than CSP, the halt bit, 0x1029 error behaviour (a lost
    heartbeat does not change the NMT state).
CiA 402 state machine
    :mod:`drivers.sim.state_machine`, driven by 0x6040 written by SDO or RPDO
    (a synchronous RPDO is applied at the next SYNC, as CiA 301 says). On
    entering operation enabled the drive sets 0x607A and the demand to the
    actual position, so a stale target never moves the axis. Halt (bit 8) is
    ignored.
Cyclic synchronous position (0x6060 = 8)
    On each SYNC in operation enabled: latch 0x607A (the last value received
    since the previous SYNC; if none arrived, the held value, counted in
    :attr:`SimDrive.missed_setpoints`), check it against 0x607D, advance the
    motor model (:mod:`drivers.sim.motor`, critically damped loop with
    natural frequency ``2π·tracking_bandwidth_hz``) by one interpolation period
    0x60C2, check the following error, then send the synchronous TPDOs
    (default TPDO1 = 0x6041 + 0x6064) as the answer to that SYNC.
Faults (EMCY via canopen's ``EmcyProducer``, 0x603F and 0x1001 set)
    * |demand − actual| > 0x6065 for longer than 0x6066 ms → EMCY 0x8611,
      statusword bit 13. 0x6065 = 0xFFFFFFFF switches the check off.
    * target outside 0x607D → EMCY 0x8612 (reference limit), statusword bit 11,
      the target is not latched and the axis does not move towards it.
    * step between two consecutive latched targets faster than 0x607F max
      profile velocity (counts/s, + 1 count for rounding; the first target
      after enabling is exempt) → EMCY 0x8400 (velocity), bit 11, not latched;
      listed in :attr:`SimDrive.speed_violations`.
    * consumer heartbeat lost (0x1016 sub 1: producer node id << 16 | ms;
      monitoring starts with the first heartbeat received, checked on every
      SYNC, and by :meth:`tick` once no SYNC came for half the consumer time)
      → EMCY 0x8130, then the 0x6007 abort
      connection option: 0 none, 1 fault (default), 2 disable voltage,
      3 quick stop. Leaving NMT OPERATIONAL while operation is enabled does
      the same with EMCY 0x8100.
    * RPDO shorter / longer than its mapping → EMCY 0x8210 / 0x8220, ignored.
    * :meth:`SimDrive.inject_fault` with any code.
    A fault enters fault reaction active: the axis ramps to standstill with
    0x6085 (0x605E = 1 or 2; 0 stops at once), then fault. Fault reset
    (rising edge of controlword bit 7) clears 0x603F/0x1001, sends the EMCY
    error reset and re-arms heartbeat monitoring.
Quick stop
    Ramp to standstill with 0x6085 (0x605A = 0 stops at once), then switch on
    disabled for 0x605A 0-4, or stay in quick stop active (holding) for 5-8,
    from where "enable operation" returns to operation enabled.
Time
    The SYNC is the drive's time base in CSP. The clock (injectable,
    default ``time.monotonic``) drives heartbeat production and monitoring
    and, if SYNCs stop arriving, the stopping ramp. Tests pass a
    :class:`ManualClock` and call :meth:`SimArm.tick`; the CLI calls
    :meth:`SimArm.start_realtime`, a thread that ticks every few ms.
Test hooks
    :meth:`~SimDrive.inject_fault`, :meth:`~SimDrive.go_silent` (sends
    nothing, still receives and acts), :meth:`~SimDrive.drop_frames`,
    :attr:`~SimDrive.latched_targets` (every latched 0x607A, counts, one per
    SYNC in operation enabled), :attr:`~SimDrive.latch_log` (with SYNC number
    and whether it was new), :attr:`~SimDrive.refused_targets`,
    :attr:`~SimDrive.speed_violations`, :attr:`~SimDrive.emcy_log`,
    :attr:`~SimDrive.transitions`, :meth:`~SimDrive.wait_until`. All state is
    guarded by one lock per drive; the notifier thread and the tests both
    take it.
"""
from __future__ import annotations

import logging
import math
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import can
import canopen
import numpy as np
from canopen import objectdictionary
from canopen.node.local import LocalNode
from canopen.sdo import SdoAbortedError

from drivers.cia402_objects import DEFAULT_EDS
from drivers.sim.clock import ManualClock  # noqa: F401  (re-exported for SimArm users)
from drivers.sim.state_machine import Command, Controlword, DriveState, Statusword, Transition, next_state
from drivers.sim.motor import TrackingAxis
from drivers.sim.pdo import PdoConfig, PdoParameters, pdo_of
from vsgate.errors import RequestError
from vsgate.profile import DriveMapping, Profile

#: longest a simulated drive waits to put one frame on the bus (s)
SEND_TIMEOUT = 0.05

logger = logging.getLogger(__name__)

#: the EDS every simulated drive uses
#: node id of the gateway (NMT master, heartbeat producer the drives monitor)
GATEWAY_NODE_ID = 127
#: modes of operation (0x6060) the drive accepts: 0 = none, 8 = cyclic synchronous position
MODE_NONE, MODE_CSP = 0, 8

# EMCY error codes (CiA 301 / CiA 402)
EMCY_ERROR_RESET = 0x0000
EMCY_GENERIC = 0x1000
EMCY_COMMUNICATION = 0x8100
EMCY_HEARTBEAT = 0x8130
EMCY_PDO_LENGTH = 0x8210
EMCY_PDO_LENGTH_EXCEEDED = 0x8220
EMCY_VELOCITY = 0x8400
EMCY_FOLLOWING_ERROR = 0x8611
EMCY_REFERENCE_LIMIT = 0x8612

# NMT states (heartbeat byte)
NMT_INITIALISING, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
NMT_STATE_NAMES = {NMT_INITIALISING: "INITIALISING", NMT_STOPPED: "STOPPED",
                   NMT_OPERATIONAL: "OPERATIONAL", NMT_PRE_OPERATIONAL: "PRE-OPERATIONAL"}

ABORT_WRITE_READ_ONLY = 0x06010002
ABORT_LENGTH = 0x06070010
ABORT_VALUE_RANGE = 0x06090030
ABORT_VALUE_TOO_HIGH = 0x06090031
ABORT_VALUE_TOO_LOW = 0x06090032

INT32_MIN, INT32_MAX = -(2 ** 31), 2 ** 31 - 1
FOLLOWING_ERROR_CHECK_OFF = 0xFFFFFFFF


def error_register_bits(code: int) -> int:
    """0x1001 error register for an EMCY code: bit 0 generic plus the code's category bit."""
    if code == 0:
        return 0
    bits = 0x01
    top = code >> 12
    if top == 0x2:
        bits |= 0x02  # current
    elif top == 0x3:
        bits |= 0x04  # voltage
    elif top == 0x4:
        bits |= 0x08  # temperature
    elif code & 0xFF00 in (0x8100, 0x8200):
        bits |= 0x10  # communication
    elif code & 0xFF00 == 0x8600 or top == 0x6:
        bits |= 0x20  # device profile specific
    elif code & 0xFF00 == 0xFF00:
        bits |= 0x80  # manufacturer specific
    return bits


def interpolation_period_encoding(period_s: float) -> tuple[int, int]:
    """(0x60C2 sub 1 value, sub 2 index) with value · 10^index = period (s), value ≤ 255."""
    if not period_s > 0:
        raise RequestError(f"interpolation period must be > 0 s, got {period_s}")
    for index in (-3, -4, -5, -6, -2, -1, 0):
        value = period_s / 10.0 ** index
        if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 255:
            return int(round(value)), index
    for index in (-4, -5, -6):
        value = round(period_s / 10.0 ** index)
        if 1 <= value <= 255:
            return int(value), index
    raise RequestError(f"interpolation period {period_s} s cannot be expressed as 0x60C2 value·10^index")


@dataclass(frozen=True)
class LatchedTarget:
    """One 0x607A value latched at a SYNC: SYNC number (1-based), counts, whether it was new."""

    sync_count: int
    counts: int
    fresh: bool


@dataclass
class _DropRule:
    """Drop frames: the next ``remaining`` ones (predicate None) or all matching ``predicate``."""

    predicate: Callable[[int, bytes], bool] | None
    remaining: int | None

    def take(self, can_id: int, data: bytes) -> bool:
        if self.predicate is not None:
            return bool(self.predicate(can_id, data))
        if self.remaining:
            self.remaining -= 1
            return True
        return False


class _DriveLink:
    """What the node's SDO server and EMCY producer see as their network: every
    frame the drive sends goes through :meth:`SimDrive._transmit` (silence, drops)."""

    def __init__(self, drive: "SimDrive"):
        self._drive = drive

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        self._drive._transmit(can_id, bytes(data), remote)


class _DriveNode(LocalNode):
    """``LocalNode`` whose object dictionary accesses take the drive's lock and whose
    writes are checked before and acted on after they are stored."""

    def __init__(self, node_id: int, object_dictionary, drive: "SimDrive"):
        self._drive = drive
        super().__init__(node_id, object_dictionary)

    def get_data(self, index: int, subindex: int, check_readable: bool = False) -> bytes:
        with self._drive._lock:
            return super().get_data(index, subindex, check_readable)

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        with self._drive._lock:
            obj = self._find_object(index, subindex)
            if check_writable and not obj.writable:
                raise SdoAbortedError(ABORT_WRITE_READ_ONLY)
            if obj.data_type in objectdictionary.NUMBER_TYPES and 8 * len(data) != len(obj):
                raise SdoAbortedError(ABORT_LENGTH)
            value = obj.decode_raw(bytes(data))
            if obj.data_type in objectdictionary.NUMBER_TYPES:
                if obj.min is not None and value < obj.min:
                    raise SdoAbortedError(ABORT_VALUE_TOO_LOW)
                if obj.max is not None and value > obj.max:
                    raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
            self._drive._before_write(index, subindex, value)
            super().set_data(index, subindex, data, check_writable)
            self._drive._after_write(index, subindex, value)


class SimDrive:
    """One simulated CiA 402 servo drive (CSP) on a ``canopen.Network``.

    Built by :class:`SimArm`; construct directly only for a single drive.
    ``initial_counts`` is the position actual value at power-on; the
    ``commissioning`` values ((index, subindex) -> value) are applied over the
    EDS defaults at power-on and after reset node, like stored parameters.
    ``rated_acceleration`` (counts/s²) scales 0x6077 torque actual (per mille).
    """

    def __init__(self, network: canopen.Network, node_id: int, *, initial_counts: int = 0,
                 clock: Callable[[], float] = time.monotonic, eds_path: str | Path = DEFAULT_EDS,
                 commissioning: dict[tuple[int, int], int] | None = None,
                 tracking_bandwidth_hz: float = 25.0, rated_acceleration: float = 1.0e6,
                 name: str = ""):
        if not 1 <= node_id <= 127:
            raise RequestError(f"node id {node_id} must be in [1, 127]")
        self._lock = threading.RLock()
        self._vars: dict[tuple[int, int], objectdictionary.ODVariable] = {}
        self._handling = False  # inside a frame handler: it publishes once at the end
        self._changed = threading.Condition(self._lock)
        self.node_id = node_id
        self.name = name or f"drive {node_id}"
        self.clock = clock
        self.network = network
        self._link = _DriveLink(self)
        self.node = _DriveNode(node_id, canopen.import_od(str(eds_path), node_id), self)
        self._commissioning = dict(commissioning or {})
        self._rated_acceleration = float(rated_acceleration)
        self._omega = 2.0 * math.pi * float(tracking_bandwidth_hz)
        self._initial_counts = int(initial_counts)
        self.axis = TrackingAxis(self._initial_counts, self._omega)
        self.pdo = PdoParameters(self.node)

        # runtime state (all under self._lock)
        self._nmt = NMT_INITIALISING
        self._state = DriveState.NOT_READY_TO_SWITCH_ON
        self._controlword_prev = 0
        self._demand = float(self._initial_counts)
        self._target_fresh = False
        self._fault_code = 0
        self._following_error = False
        self._following_error_time = 0.0
        self._internal_limit = False
        self._sync_count = 0
        self._last_sync_time: float | None = None
        self._last_motion_time = clock()
        self._latched: list[LatchedTarget] = []
        self._refused_targets: list[int] = []
        self._previous_target: int | None = None
        self._speed_violations: list[tuple[int, int]] = []
        self._emcy_log: list[tuple[int, int]] = []
        self._rejected_pdo_writes: list[tuple[int, int, int]] = []
        self._transitions: list[Transition] = []
        self.missed_setpoints = 0
        self.frames_dropped = 0
        self.send_errors = 0
        self._silent = False
        self._drops: dict[str, list[_DropRule]] = {"tx": [], "rx": []}
        self._hb_period = 0.0
        self._hb_last_sent = 0.0
        self._hb_consumer_id = 0
        self._hb_consumer_timeout = 0.0
        self._hb_last_rx: float | None = None
        self._sync_cob = 0x80
        self._rpdos: dict[int, PdoConfig] = {}
        self._tpdos: list[PdoConfig] = []
        self._event_tpdos: list[PdoConfig] = []
        self._rpdo_pending: dict[int, bytes] = {}
        self._tpdo_sync_counter: dict[int, int] = {}
        self._tpdo_last: dict[int, tuple[bytes, float]] = {}
        self._subscriptions: list[tuple[int, Callable]] = []

        network[node_id] = self.node  # associates; LocalNode subscribes SDO + NMT
        network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        network.unsubscribe(0, self.node.nmt.on_command)
        self.node.sdo.network = self._link
        self.node.emcy.network = self._link
        self.node.nmt.network = self._link
        # the drive produces heartbeats itself (clock driven), not canopen's periodic task
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        network.subscribe(self.node.sdo.rx_cobid, self._on_sdo_request)
        network.subscribe(0, self._on_nmt_command)
        with self._lock:
            self._power_on_parameters()

    # ================================================================== public: lifecycle
    def boot(self) -> None:
        """Power on: boot-up message, PRE-OPERATIONAL, CiA 402 switch on disabled."""
        with self._lock:
            self._state = DriveState.NOT_READY_TO_SWITCH_ON
            self._reset_communication()
            self._enter_state(DriveState.SWITCH_ON_DISABLED, Transition(1, DriveState.NOT_READY_TO_SWITCH_ON,
                                                                        DriveState.SWITCH_ON_DISABLED))
            self._publish()

    def tick(self) -> None:
        """Clock-driven services: heartbeat producer, heartbeat monitoring, TPDO event
        timers, and the stopping ramp when SYNCs have stopped. Call often (≤ 10 ms)."""
        with self._lock:
            if self._nmt == NMT_INITIALISING:
                return
            now = self.clock()
            if self._hb_period > 0 and now - self._hb_last_sent >= self._hb_period:
                self._transmit(0x700 + self.node_id, bytes([self._nmt]))
                late = now - self._hb_last_sent >= 2 * self._hb_period
                self._hb_last_sent = now if late else self._hb_last_sent + self._hb_period
            # While SYNCs flow, the SYNC handler checks the consumer heartbeat in frame order, so a
            # heartbeat still queued behind a notifier backlog is never mistaken for a lost one.
            if self._last_sync_time is None or now - self._last_sync_time > self._hb_consumer_timeout / 2:
                self._check_heartbeat_consumer(now)
            if self._state in (DriveState.QUICK_STOP_ACTIVE, DriveState.FAULT_REACTION_ACTIVE):
                if now - self._last_motion_time >= 2 * self.interpolation_period:
                    self._stopping_step(now - self._last_motion_time)
                    self._last_motion_time = now
            if self._nmt == NMT_OPERATIONAL:
                for cfg in self._tpdos:
                    if cfg.trans_type >= 254 and cfg.event_timer_ms > 0:
                        _, last = self._tpdo_last.get(cfg.number, (b"", -math.inf))
                        if now - last >= cfg.event_timer_ms / 1000.0:
                            self._send_tpdo(cfg, now)
            self._publish()

    def detach(self) -> None:
        """Remove this drive from its network (unsubscribe everything)."""
        with self._lock:
            self._unsubscribe_dynamic()
            for cob, cb in ((self.node.sdo.rx_cobid, self._on_sdo_request), (0, self._on_nmt_command)):
                try:
                    self.network.unsubscribe(cob, cb)
                except (KeyError, ValueError):
                    pass
            self._nmt = NMT_INITIALISING

    # ================================================================== public: test hooks
    def inject_fault(self, code: int = EMCY_GENERIC) -> None:
        """Raise a fault with EMCY ``code`` (e.g. 0x2310 overcurrent, 0x4310 overtemperature)."""
        if not isinstance(code, int) or not 0x0001 <= code <= 0xFFFF:
            raise RequestError(f"EMCY code {code!r} must be an integer in [0x0001, 0xFFFF]")
        with self._lock:
            self._fault(code)
            self._publish()

    def go_silent(self, silent: bool = True) -> None:
        """Stop (or resume) every frame this drive sends: heartbeat, TPDO, SDO answers, EMCY.
        It keeps receiving and running."""
        with self._lock:
            self._silent = bool(silent)

    def drop_frames(self, what: int | Callable[[int, bytes], bool], direction: str = "tx") -> None:
        """Drop frames: ``what`` = n drops the next n frames, a predicate
        ``(can_id, data) -> bool`` drops every matching frame until :meth:`clear_drops`.
        ``direction`` "tx" = frames this drive sends, "rx" = frames it would process."""
        if direction not in ("tx", "rx"):
            raise RequestError(f"drop_frames direction {direction!r} must be 'tx' or 'rx'")
        if callable(what):
            rule = _DropRule(what, None)
        elif isinstance(what, int) and not isinstance(what, bool) and what >= 0:
            rule = _DropRule(None, what)
        else:
            raise RequestError(f"drop_frames needs a frame count >= 0 or a predicate, got {what!r}")
        with self._lock:
            self._drops[direction].append(rule)

    def clear_drops(self) -> None:
        with self._lock:
            self._drops = {"tx": [], "rx": []}

    def wait_until(self, predicate: Callable[["SimDrive"], bool], timeout: float = 5.0) -> bool:
        """Block until ``predicate(self)`` holds (checked whenever the drive changes)."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while not predicate(self):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(min(left, 0.05))
            return True

    # ================================================================== public: readouts
    @property
    def state(self) -> DriveState:
        with self._lock:
            return self._state

    @property
    def statusword(self) -> int:
        with self._lock:
            return self._statusword()

    @property
    def nmt_state(self) -> str:
        with self._lock:
            return NMT_STATE_NAMES[self._nmt]

    @property
    def position_counts(self) -> int:
        """0x6064 position actual value (counts)."""
        with self._lock:
            return _clamp_i32(self.axis.state.position)

    @property
    def velocity_counts(self) -> float:
        """Actual velocity (counts/s)."""
        with self._lock:
            return self.axis.state.velocity

    @property
    def demand_counts(self) -> int:
        """0x6062 position demand value (counts)."""
        with self._lock:
            return _clamp_i32(self._demand)

    @property
    def latched_targets(self) -> list[int]:
        """Every 0x607A latched in operation enabled + CSP, one per SYNC, in counts."""
        with self._lock:
            return [t.counts for t in self._latched]

    @property
    def latch_log(self) -> list[LatchedTarget]:
        with self._lock:
            return list(self._latched)

    @property
    def refused_targets(self) -> list[int]:
        """Targets (counts) refused because they were outside 0x607D."""
        with self._lock:
            return list(self._refused_targets)

    @property
    def speed_violations(self) -> list[tuple[int, int]]:
        """(previous, refused) target pairs whose step exceeded 0x607F; the refused one was not latched."""
        with self._lock:
            return list(self._speed_violations)

    @property
    def emcy_log(self) -> list[tuple[int, int]]:
        """(EMCY code, error register) of every EMCY the drive produced, including error resets."""
        with self._lock:
            return list(self._emcy_log)

    @property
    def fault_code(self) -> int:
        """0x603F error code (0 = none)."""
        with self._lock:
            return self._fault_code

    @property
    def transitions(self) -> list[Transition]:
        """Every CiA 402 transition taken, in order."""
        with self._lock:
            return list(self._transitions)

    @property
    def sync_count(self) -> int:
        with self._lock:
            return self._sync_count

    @property
    def rejected_pdo_writes(self) -> list[tuple[int, int, int]]:
        """(index, subindex, abort code) of RPDO values the drive refused (e.g. 0x6060 = 3)."""
        with self._lock:
            return list(self._rejected_pdo_writes)

    @property
    def interpolation_period(self) -> float:
        """0x60C2 in s."""
        with self._lock:
            return self._read(0x60C2, 1) * 10.0 ** self._read(0x60C2, 2)

    def read_object(self, index: int, subindex: int = 0):
        """The value stored in the object dictionary (local access, no SDO)."""
        with self._lock:
            return self._read(index, subindex)

    # ================================================================== object dictionary
    def _var(self, index: int, subindex: int):
        key = (index, subindex)
        var = self._vars.get(key)
        if var is None:
            obj = self.node.object_dictionary[index]
            var = obj if isinstance(obj, objectdictionary.ODVariable) else obj[subindex]
            self._vars[key] = var
        return var

    def _read(self, index: int, subindex: int = 0):
        """Stored value, else the EDS default (what an SDO upload would return), decoded."""
        var = self._var(index, subindex)
        raw = self.node.data_store.get(index, {}).get(subindex)
        if raw is None:
            raw = LocalNode.get_data(self.node, index, subindex)
        return var.decode_raw(raw)

    def _store(self, index: int, subindex: int, value) -> None:
        """Write a process value straight into the data store (no write hooks)."""
        self.node.data_store.setdefault(index, {})[subindex] = self._var(index, subindex).encode_raw(value)

    def _power_on_parameters(self, keep_position: bool = False) -> None:
        """EDS defaults + commissioning values; the axis at its initial position
        (power-on) or where it stands (``keep_position``, reset node)."""
        self.node.data_store.clear()
        self._apply_commissioning(lambda index: True)
        position = self.axis.state.position if keep_position else float(self._initial_counts)
        self.axis = TrackingAxis(position, self._omega)
        self._demand = position
        self._store(0x607A, 0, _clamp_i32(position))

    def _apply_commissioning(self, selects: Callable[[int], bool]) -> None:
        for (index, subindex), value in self._commissioning.items():
            if selects(index):
                self._store(index, subindex, value)

    def _before_write(self, index: int, subindex: int, value) -> None:
        """Refuse writes a real drive would refuse (raises ``SdoAbortedError``)."""
        if pdo_of(index) is not None:
            self.pdo.check_write(index, subindex, value)
        elif index == 0x6060 and value not in (MODE_NONE, MODE_CSP):
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == 0x1005 and value & 0x7FFFF800:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # SYNC producer / 29-bit ids not supported
        elif index == 0x1014 and value & 0x7FFFF800:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == 0x60C2 and subindex == 1 and value == 0:
            raise SdoAbortedError(ABORT_VALUE_TOO_LOW)
        elif index == 0x1016 and subindex == 1 and (value >> 16) & 0xFF == self.node_id and value & 0xFFFF:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # cannot monitor itself

    def _after_write(self, index: int, subindex: int, value) -> None:
        """Make a stored write take effect."""
        now = self.clock()
        if index == 0x6040:
            self._on_controlword(int(value))
        elif index == 0x607A:
            self._target_fresh = True
        elif index == 0x6060:
            self._store(0x6061, 0, value)
        elif index == 0x1017:
            self._hb_period = value / 1000.0
            self._hb_last_sent = now
        elif index == 0x1016:
            self._configure_heartbeat_consumer()
        elif index in (0x1005, 0x1014) or pdo_of(index) is not None:
            self._configure_communication()
        if not self._handling:
            self._publish()

    # ================================================================== communication objects
    def _reset_communication(self) -> None:
        """NMT reset communication: 0x1000-0x1FFF to defaults, boot-up, PRE-OPERATIONAL."""
        for index in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
            del self.node.data_store[index]
        self._apply_commissioning(lambda index: 0x1000 <= index <= 0x1FFF)
        self._nmt = NMT_INITIALISING
        self._hb_period = self._read(0x1017) / 1000.0
        self._configure_heartbeat_consumer()
        self._configure_communication()
        self._transmit(0x700 + self.node_id, b"\x00")  # boot-up
        self._set_nmt(NMT_PRE_OPERATIONAL)
        self._hb_last_sent = self.clock()

    def _unsubscribe_dynamic(self) -> None:
        for cob, cb in self._subscriptions:
            try:
                self.network.unsubscribe(cob, cb)
            except (KeyError, ValueError):
                pass
        self._subscriptions = []

    def _subscribe(self, cob: int, cb: Callable) -> None:
        self.network.subscribe(cob, cb)
        self._subscriptions.append((cob, cb))

    def _configure_communication(self) -> None:
        """(Re)read SYNC/EMCY COB-IDs and PDO parameters and (re)subscribe."""
        for cob, cb in [s for s in self._subscriptions if s[1] in (self._on_sync, self._on_rpdo)]:
            self.network.unsubscribe(cob, cb)
            self._subscriptions.remove((cob, cb))
        self._sync_cob = self._read(0x1005) & 0x7FF
        self._subscribe(self._sync_cob, self._on_sync)
        emcy = self._read(0x1014)
        self.node.emcy.cob_id = None if emcy & (1 << 31) else emcy & 0x7FF
        configs = self.pdo.read_all()
        self._rpdos = {c.cob_id: c for c in configs["rpdo"] if c.active}
        self._tpdos = [c for c in configs["tpdo"] if c.active]
        self._event_tpdos = [c for c in self._tpdos if c.trans_type >= 254]
        for cob in self._rpdos:
            self._subscribe(cob, self._on_rpdo)
        self._rpdo_pending = {}
        self._tpdo_sync_counter = {}
        self._tpdo_last = {}

    def _configure_heartbeat_consumer(self) -> None:
        for cob, cb in [s for s in self._subscriptions if s[1] == self._on_heartbeat]:
            self.network.unsubscribe(cob, cb)
            self._subscriptions.remove((cob, cb))
        raw = self._read(0x1016, 1)
        self._hb_consumer_id = (raw >> 16) & 0x7F
        self._hb_consumer_timeout = (raw & 0xFFFF) / 1000.0
        self._hb_last_rx = None
        if self._hb_consumer_id and self._hb_consumer_timeout > 0:
            self._subscribe(0x700 + self._hb_consumer_id, self._on_heartbeat)

    def _set_nmt(self, state: int) -> None:
        old, self._nmt = self._nmt, state
        self.node.nmt._state = state
        if old == NMT_OPERATIONAL and state != NMT_OPERATIONAL and self._state is DriveState.OPERATION_ENABLED:
            self._connection_lost(EMCY_COMMUNICATION)
        if state == NMT_OPERATIONAL and old != NMT_OPERATIONAL:
            self._rpdo_pending = {}
            self._tpdo_sync_counter = {}
            self._tpdo_last = {}

    def _transmit(self, can_id: int, data: bytes, remote: bool = False) -> None:
        """Every frame the drive sends passes here (silence, drop rules)."""
        with self._lock:
            if self._silent or self._take_drop("tx", can_id, data):
                self.frames_dropped += 1
                return
            try:
                # bounded: a receiver whose queue is full must not block the notifier thread (and this
                # drive's lock) forever; such a frame is lost and counted, as on a real bus-off
                msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=can_id > 0x7FF,
                                  is_remote_frame=remote)
                with self.network.send_lock:
                    self.network.bus.send(msg, timeout=SEND_TIMEOUT)
            except Exception as exc:  # noqa: BLE001 - the bus is gone or broken: count, log the first
                self.send_errors += 1
                if self.send_errors == 1 or self.send_errors % 1000 == 0:
                    logger.error("%s: cannot send frame 0x%03X (%d send errors): %s: %s", self.name, can_id,
                                 self.send_errors, type(exc).__name__, exc)

    def _rx_dropped(self, can_id: int, data: bytes) -> bool:
        if self._take_drop("rx", can_id, bytes(data)):
            self.frames_dropped += 1
            return True
        return False

    def _take_drop(self, direction: str, can_id: int, data: bytes) -> bool:
        rules = self._drops[direction]
        if not rules:
            return False
        taken = any(rule.take(can_id, data) for rule in rules)
        self._drops[direction] = [r for r in rules if r.predicate is not None or r.remaining]
        return taken

    def _send_emcy(self, code: int, register: int) -> None:
        self._emcy_log.append((code, register))
        if self.node.emcy.cob_id is not None and self._nmt in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL):
            self.node.emcy.send(code, register)

    # ================================================================== frame handlers (notifier thread)
    def _handler(fn):  # noqa: N805 - decorator
        def wrapped(self, can_id, data, timestamp):
            try:
                with self._lock:
                    if self._rx_dropped(can_id, data):
                        return
                    self._handling = True
                    try:
                        publish = fn(self, can_id, bytes(data), timestamp)
                    finally:
                        self._handling = False
                    if publish is not False:
                        self._publish(update=publish is not _VALUES_CURRENT)
            except Exception:  # never let one bad frame kill the notifier silently
                logger.exception("%s: error handling frame 0x%03X %s", self.name, can_id, bytes(data).hex())
        wrapped.__name__ = fn.__name__
        return wrapped

    @_handler
    def _on_nmt_command(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id) or self._nmt == NMT_INITIALISING:
            return
        command = data[0]
        if command == 0x01:
            self._set_nmt(NMT_OPERATIONAL)
        elif command == 0x02:
            self._set_nmt(NMT_STOPPED)
        elif command == 0x80:
            self._set_nmt(NMT_PRE_OPERATIONAL)
        elif command == 0x81:  # reset node: application parameters too
            if self._state is DriveState.OPERATION_ENABLED:
                self._connection_lost(EMCY_COMMUNICATION)
            self._power_on_parameters(keep_position=True)
            self._reset_state_machine()
            self._reset_communication()
        elif command == 0x82:
            self._set_nmt(NMT_INITIALISING)
            self._reset_communication()

    @_handler
    def _on_sdo_request(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self._nmt in (NMT_STOPPED, NMT_INITIALISING):
            return  # CiA 301: no SDO in STOPPED
        self.node.sdo.on_request(can_id, data, timestamp)

    @_handler
    def _on_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        self._hb_last_rx = self.clock()

    @_handler
    def _on_rpdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self._nmt != NMT_OPERATIONAL:
            return
        cfg = self._rpdos.get(can_id)
        if cfg is None:
            return
        if len(data) != cfg.length_bytes:
            code = EMCY_PDO_LENGTH if len(data) < cfg.length_bytes else EMCY_PDO_LENGTH_EXCEEDED
            logger.warning("%s: RPDO%d with %d bytes, mapping needs %d: ignored (EMCY 0x%04X)",
                           self.name, cfg.number, len(data), cfg.length_bytes, code)
            self._send_emcy(code, error_register_bits(code) | self._read(0x1001))
            return
        if cfg.synchronous:
            self._rpdo_pending[cfg.number] = data
            return False  # nothing changes before the SYNC
        self._apply_rpdo(cfg, data)

    @_handler
    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self._nmt not in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL):
            return
        now = self.clock()
        self._sync_count += 1
        self._last_sync_time = now
        if self._nmt == NMT_OPERATIONAL:
            pending, self._rpdo_pending = self._rpdo_pending, {}
            by_number = {c.number: c for c in self._rpdos.values()}
            for number in sorted(pending):
                if number in by_number:
                    self._apply_rpdo(by_number[number], pending[number])
        self._check_heartbeat_consumer(now)
        self._cycle(now)
        self._update_process_values()
        if self._nmt == NMT_OPERATIONAL:
            for cfg in self._tpdos:
                if cfg.trans_type == 0:
                    if self._tpdo_last.get(cfg.number, (None,))[0] != self.pdo.encode(cfg):
                        self._send_tpdo(cfg, now)
                elif cfg.trans_type <= 240:
                    n = self._tpdo_sync_counter.get(cfg.number, 0) + 1
                    if n >= cfg.trans_type:
                        n = 0
                        self._send_tpdo(cfg, now)
                    self._tpdo_sync_counter[cfg.number] = n
        return _VALUES_CURRENT

    del _handler

    def _apply_rpdo(self, cfg: PdoConfig, data: bytes) -> None:
        for entry, raw in self.pdo.split(cfg, data):
            try:
                self.node.set_data(entry.index, entry.subindex, raw)
            except SdoAbortedError as exc:
                logger.warning("%s: RPDO%d value for 0x%04X:%02X refused (0x%08X)",
                               self.name, cfg.number, entry.index, entry.subindex, exc.code)
                self._rejected_pdo_writes.append((entry.index, entry.subindex, exc.code))

    def _send_tpdo(self, cfg: PdoConfig, now: float) -> None:
        payload = self.pdo.encode(cfg)
        self._tpdo_last[cfg.number] = (payload, now)
        self._transmit(cfg.cob_id, payload)

    def _send_event_tpdos(self, now: float) -> None:
        """Event-driven TPDOs (type 254/255): sent whenever their mapped data changed."""
        if self._nmt != NMT_OPERATIONAL:
            return
        for cfg in self._event_tpdos:
            if self._tpdo_last.get(cfg.number, (None,))[0] != self.pdo.encode(cfg):
                self._send_tpdo(cfg, now)

    # ================================================================== CiA 402 behaviour
    def _on_controlword(self, value: int) -> None:
        command = Controlword.command(value, self._controlword_prev)
        if command is Command.FAULT_RESET and self._state is not DriveState.FAULT:
            # no fault to reset: the other bits still form a command (e.g. 0x008F = enable operation)
            command = Controlword.command(value & ~Controlword.FAULT_RESET, 0)
        self._controlword_prev = value
        for transition in next_state(self._state, command, self._read(0x605A)):
            if transition.number == 15:
                self._clear_fault()
            self._enter_state(transition.target, transition)

    def _enter_state(self, state: DriveState, transition: Transition | None) -> None:
        if transition is not None:
            self._transitions.append(transition)
        self._state = state
        self._last_motion_time = self.clock()
        if state is DriveState.OPERATION_ENABLED:
            actual = _clamp_i32(self.axis.state.position)
            self._demand = float(actual)
            self._store(0x607A, 0, actual)
            self._target_fresh = False
            self._previous_target = None
            self._following_error_time = 0.0
        elif state is DriveState.QUICK_STOP_ACTIVE:
            if self._read(0x605A) == 0:
                self.axis.hold()
                self._enter_state(DriveState.SWITCH_ON_DISABLED, Transition(12, state, DriveState.SWITCH_ON_DISABLED))
        elif state is DriveState.FAULT_REACTION_ACTIVE:
            if self._read(0x605E) == 0 or self.axis.state.velocity == 0.0:
                self.axis.hold()
                self._enter_state(DriveState.FAULT, Transition(14, state, DriveState.FAULT))
        elif state in (DriveState.SWITCH_ON_DISABLED, DriveState.READY_TO_SWITCH_ON,
                       DriveState.SWITCHED_ON, DriveState.FAULT):
            self.axis.hold()
            self._demand = self.axis.state.position

    def _reset_state_machine(self) -> None:
        self._state = DriveState.NOT_READY_TO_SWITCH_ON
        self._clear_fault(send_reset=False)
        self._controlword_prev = 0
        self._enter_state(DriveState.SWITCH_ON_DISABLED,
                          Transition(1, DriveState.NOT_READY_TO_SWITCH_ON, DriveState.SWITCH_ON_DISABLED))

    def _fault(self, code: int) -> None:
        if self._state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            if code != self._fault_code:
                self._send_emcy(code, error_register_bits(code) | self._read(0x1001))
            return
        self._fault_code = code
        register = error_register_bits(code)
        self._store(0x603F, 0, code)
        self._store(0x1001, 0, register)
        self._send_emcy(code, register)
        self._enter_state(DriveState.FAULT_REACTION_ACTIVE, Transition(13, self._state, DriveState.FAULT_REACTION_ACTIVE))

    def _clear_fault(self, send_reset: bool = True) -> None:
        had_fault = self._fault_code != 0
        self._fault_code = 0
        self._following_error = False
        self._following_error_time = 0.0
        self._internal_limit = False
        self._store(0x603F, 0, 0)
        self._store(0x1001, 0, 0)
        self._hb_last_rx = None  # re-arm heartbeat monitoring with the next heartbeat
        if send_reset and had_fault:
            self._send_emcy(EMCY_ERROR_RESET, 0)

    def _connection_lost(self, code: int) -> None:
        """0x6007 abort connection option: 0 none, 1 fault, 2 disable voltage, 3 quick stop."""
        option = self._read(0x6007)
        if option == 1:
            self._fault(code)
            return
        register = error_register_bits(code)
        self._store(0x1001, 0, register)
        self._send_emcy(code, register)
        if option == 2 and self._state not in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            if self._state is not DriveState.SWITCH_ON_DISABLED:
                self._enter_state(DriveState.SWITCH_ON_DISABLED, Transition(9, self._state, DriveState.SWITCH_ON_DISABLED))
        elif option == 3 and self._state is DriveState.OPERATION_ENABLED:
            self._enter_state(DriveState.QUICK_STOP_ACTIVE, Transition(11, self._state, DriveState.QUICK_STOP_ACTIVE))

    def _check_heartbeat_consumer(self, now: float) -> None:
        if self._hb_last_rx is None or not self._hb_consumer_timeout:
            return
        if now - self._hb_last_rx > self._hb_consumer_timeout:
            logger.warning("%s: heartbeat of node %d lost (%.3f s > %.3f s)", self.name, self._hb_consumer_id,
                           now - self._hb_last_rx, self._hb_consumer_timeout)
            self._hb_last_rx = None
            self._connection_lost(EMCY_HEARTBEAT)

    def _cycle(self, now: float) -> None:
        """One SYNC: latch, move, check (see module docstring)."""
        period = self.interpolation_period
        if self._state is DriveState.OPERATION_ENABLED and self._read(0x6060) == MODE_CSP:
            target = self._read(0x607A)
            fresh, self._target_fresh = self._target_fresh, False
            lo, hi = self._read(0x607D, 1), self._read(0x607D, 2)
            if not lo <= target <= hi:
                self._internal_limit = True
                self._refused_targets.append(target)
                logger.warning("%s: target %d outside software limits [%d, %d]", self.name, target, lo, hi)
                self._fault(EMCY_REFERENCE_LIMIT)
                self._stopping_step(period)
            elif self._too_fast(target, period):
                self._internal_limit = True
                self._speed_violations.append((self._previous_target, target))
                logger.warning("%s: target step %d -> %d exceeds 0x607F max profile velocity %d counts/s",
                               self.name, self._previous_target, target, self._read(0x607F))
                self._fault(EMCY_VELOCITY)
                self._stopping_step(period)
            else:
                if not fresh:
                    self.missed_setpoints += 1
                self._latched.append(LatchedTarget(self._sync_count, target, fresh))
                self._previous_target = target
                self._demand = float(target)
                self.axis.track(self._demand, period)
                self._check_following_error(period)
        elif self._state in (DriveState.QUICK_STOP_ACTIVE, DriveState.FAULT_REACTION_ACTIVE):
            self._stopping_step(period)
        else:
            self.axis.hold()
            self._demand = self.axis.state.position
        self._last_motion_time = now

    def _too_fast(self, target: int, period: float) -> bool:
        """Step from the previous latched target faster than 0x607F (one count of rounding allowed).
        The first target after enabling is not checked (it may differ from the actual position by the
        master's start tolerance); the following error window bounds it."""
        if self._previous_target is None:
            return False
        return abs(target - self._previous_target) > self._read(0x607F) * period + 1.0

    def _check_following_error(self, period: float) -> None:
        window = self._read(0x6065)
        error = abs(self._demand - self.axis.state.position)
        if window == FOLLOWING_ERROR_CHECK_OFF or error <= window:
            self._following_error_time = 0.0
            self._following_error = False
            return
        self._following_error_time += period
        if self._following_error_time * 1000.0 > self._read(0x6066) + 1e-9 or self._read(0x6066) == 0:
            self._following_error = True
            logger.warning("%s: following error %.0f counts > window %d", self.name, error, window)
            self._fault(EMCY_FOLLOWING_ERROR)

    def _stopping_step(self, dt: float) -> None:
        """Quick stop / fault reaction ramp; leaves the state when at standstill."""
        if self._state is DriveState.QUICK_STOP_ACTIVE:
            option = self._read(0x605A)
            stopped = self.axis.decelerate(self._read(0x6085) if option != 0 else 0, dt)
            self._demand = self.axis.state.position
            if stopped:
                self.axis.hold()
                if option <= 4:
                    self._enter_state(DriveState.SWITCH_ON_DISABLED,
                                      Transition(12, DriveState.QUICK_STOP_ACTIVE, DriveState.SWITCH_ON_DISABLED))
        elif self._state is DriveState.FAULT_REACTION_ACTIVE:
            option = self._read(0x605E)
            stopped = self.axis.decelerate(self._read(0x6085) if option != 0 else 0, dt)
            self._demand = self.axis.state.position
            if stopped:
                self.axis.hold()
                self._enter_state(DriveState.FAULT,
                                  Transition(14, DriveState.FAULT_REACTION_ACTIVE, DriveState.FAULT))

    def _statusword(self) -> int:
        csp = self._read(0x6060) == MODE_CSP
        enabled = self._state is DriveState.OPERATION_ENABLED
        if enabled:  # actual within the position window 0x6067 of the demand
            reached = abs(self._demand - self.axis.state.position) <= self._read(0x6067)
        else:  # quick stop active: the stop is finished
            reached = self._state is DriveState.QUICK_STOP_ACTIVE and self.axis.state.velocity == 0.0
        return Statusword.compose(
            self._state,
            target_reached=reached,
            internal_limit=self._internal_limit,
            following_target=enabled and csp,
            following_error=self._following_error,
        )

    def _publish(self, update: bool = True) -> None:
        """Update the process values, send changed event-driven TPDOs, wake waiters."""
        if update:
            self._update_process_values()
        if self._event_tpdos:
            self._send_event_tpdos(self.clock())
        self._changed.notify_all()

    def _update_process_values(self) -> None:
        """Write statusword, positions, velocity, torque into the object dictionary."""
        s = self.axis.state
        ds = self.node.data_store
        ds.setdefault(0x6041, {})[0] = _U16.pack(self._statusword())
        ds.setdefault(0x6064, {})[0] = _I32.pack(_clamp_i32(s.position))
        ds.setdefault(0x6062, {})[0] = _I32.pack(_clamp_i32(self._demand))
        ds.setdefault(0x60F4, {})[0] = _I32.pack(_clamp_i32(self._demand - s.position))
        ds.setdefault(0x606C, {})[0] = _I32.pack(_clamp_i32(s.velocity))
        torque = 1000.0 * s.acceleration / self._rated_acceleration if self._rated_acceleration else 0.0
        ds.setdefault(0x6077, {})[0] = _I16.pack(int(max(-32768, min(32767, round(torque)))))


_U16, _I16, _I32 = struct.Struct("<H"), struct.Struct("<h"), struct.Struct("<i")
#: a frame handler's return value: process values already updated, only notify
_VALUES_CURRENT = object()


def _clamp_i32(x: float) -> int:
    return int(max(INT32_MIN, min(INT32_MAX, round(x))))


# ====================================================================== the arm

class SimArm:
    """The simulated drives of a profile on one ``canopen.Network`` over ``bus``.

    Each joint's drive gets the node id, counts mapping and limits of the
    profile: 0x607D from the joint position limits, 0x6065 from
    ``streaming.following_error_window``, 0x6085 from the joint acceleration
    limit, 0x607F from the joint velocity limit, 0x60C2 from ``servo_period``
    (all converted to counts), applied as
    stored parameters. 0x1017 stays at the EDS default 0 unless
    ``producer_heartbeat_ms`` is given; the master writes it anyway.

    ``initial_positions`` (rad, per joint; default ``profile.home``) is where
    the axes stand at power-on. ``clock`` is shared by all drives.
    Use :meth:`start` (connects, boots every drive) and :meth:`close`, or
    ``with SimArm(...) as arm:``.
    """

    def __init__(self, profile: Profile, bus: can.BusABC, *, clock: Callable[[], float] = time.monotonic,
                 initial_positions: Sequence[float] | None = None, eds_path: str | Path = DEFAULT_EDS,
                 tracking_bandwidth_hz: float = 25.0, producer_heartbeat_ms: int | None = None):
        self.profile = profile
        self.clock = clock
        q0 = np.asarray(profile.home if initial_positions is None else initial_positions, dtype=float)
        if q0.shape != (profile.dof,) or not np.all(np.isfinite(q0)):
            raise RequestError(f"initial positions must be {profile.dof} finite numbers (rad), got {list(q0)}")
        for i, (q, (lo, hi)) in enumerate(zip(q0, profile.position_limits)):
            if not lo <= q <= hi:
                raise RequestError(f"initial position of joint {profile.joint_names[i]} ({q} rad) outside its "
                                   f"limits [{lo}, {hi}]")
        self.network = canopen.Network(bus)
        # notifier read timeout: bounds how long close() waits for the reader thread
        self.network.NOTIFIER_CYCLE = 0.05
        self.drives: list[SimDrive] = []
        period_value, period_index = interpolation_period_encoding(profile.servo_period)
        for i, mapping in enumerate(profile.drives):
            scale = abs(mapping.counts_per_rad)
            limits = sorted(int(c) for c in mapping.to_counts(profile.position_limits[i]))
            commissioning = {
                (0x607D, 1): max(INT32_MIN, limits[0]),
                (0x607D, 2): min(INT32_MAX, limits[1]),
                (0x6065, 0): int(min(0xFFFFFFFE, round(profile.streaming.following_error_window * scale))),
                (0x6085, 0): int(min(0xFFFFFFFF, round(profile.acceleration_limits[i] * scale))),
                (0x607F, 0): int(min(0xFFFFFFFF, math.ceil(profile.velocity_limits[i] * scale))),
                (0x60C2, 1): period_value,
                (0x60C2, 2): period_index,
            }
            if producer_heartbeat_ms is not None:
                commissioning[(0x1017, 0)] = int(producer_heartbeat_ms)
            self.drives.append(SimDrive(
                self.network, mapping.node_id, initial_counts=int(mapping.to_counts(q0[i])), clock=clock,
                eds_path=eds_path, commissioning=commissioning, tracking_bandwidth_hz=tracking_bandwidth_hz,
                rated_acceleration=profile.acceleration_limits[i] * scale, name=f"{profile.joint_names[i]} (node {mapping.node_id})",
            ))
        self._mappings = {m.node_id: m for m in profile.drives}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._connected = False

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "SimArm":
        """Start the notifier and boot every drive (boot-up messages)."""
        if not self._connected:
            self.network.connect()
            self._connected = True
            for drive in self.drives:
                drive.boot()
        return self

    def tick(self) -> None:
        """Clock-driven services of every drive (see :meth:`SimDrive.tick`)."""
        for drive in self.drives:
            drive.tick()

    def start_realtime(self, tick_period: float = 0.005,
                       sleep: Callable[[float], object] | None = None) -> None:
        """Background thread calling :meth:`tick` every ``tick_period`` s (for the CLI/demo)."""
        if self._thread is not None:
            return
        self._stop.clear()
        wait = sleep or self._stop.wait

        def run() -> None:
            while not self._stop.is_set():
                try:
                    self.tick()
                except Exception:
                    logger.exception("sim arm tick failed")
                wait(tick_period)

        self._thread = threading.Thread(target=run, name="sim-arm-tick", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the tick thread and the notifier, shut the bus down."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        for drive in self.drives:
            drive.detach()
        bus = self.network.bus
        try:
            if self._connected:
                self._connected = False
                self.network.disconnect()  # stops the notifier, shuts the bus down
            elif bus is not None:
                bus.shutdown()
        except Exception as exc:  # noqa: BLE001 - a broken bus (e.g. remote server gone) still closes
            logger.warning("closing the CAN bus: %s: %s", type(exc).__name__, exc)
            if bus is not None:
                bus._is_shutdown = True  # python-can would retry in __del__ and fail the same way

    def __enter__(self) -> "SimArm":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def bus_error(self) -> BaseException | None:
        """The exception that stopped the notifier (bus closed or broken), if any."""
        notifier = self.network.notifier
        return notifier.exception if notifier is not None else None

    # ------------------------------------------------------------------ access
    def drive(self, node_id: int) -> SimDrive:
        for d in self.drives:
            if d.node_id == node_id:
                return d
        raise KeyError(f"no simulated drive with node id {node_id}")

    def __iter__(self) -> Iterable[SimDrive]:
        return iter(self.drives)

    def positions(self) -> np.ndarray:
        """Actual joint positions (rad), from 0x6064 through each drive's mapping."""
        return np.array([float(self._mappings[d.node_id].to_rad(d.position_counts)) for d in self.drives])

    def mapping(self, node_id: int) -> DriveMapping:
        return self._mappings[node_id]
