"""Master-side CiA 402 drive: boot, SDO configuration for cyclic synchronous position, state machine.

One :class:`Cia402Drive` wraps one ``canopen.RemoteNode``. Everything here is
acyclic (SDO and NMT); the cyclic traffic (RPDO1 + SYNC out, TPDO1 in) belongs
to the servo loop (:mod:`vsgate.streaming.servo_loop`) and :mod:`drivers.cia402_monitor`.

Units: the drive works in counts (0x607A, 0x6064, 0x607D, 0x6065); this class
converts from the joint's SI values (rad) with the profile's
:class:`vsgate.profile.DriveMapping` and nowhere else.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.cia402_monitor import HeartbeatConsumer
from drivers.cia402_objects import (
    GATEWAY_NODE_ID,
    AbortConnectionOptionCode,
    CommunicationCyclePeriod,
    ErrorBehaviour,
    FaultReactionOptionCode,
    QuickStopDeceleration,
    QuickStopOptionCode,
    RpdoCommunication,
    RPDO1_MAPPING,
    TPDO1_MAPPING,
    TPDO2_MAPPING,
    Cia402State,
    ConsumerHeartbeatTime,
    Controlword,
    FollowingErrorActualValue,
    FollowingErrorWindow,
    InterpolationTimePeriod,
    MaxProfileVelocity,
    MaxTorque,
    ModesOfOperation,
    ModesOfOperationDisplay,
    MotorRatedTorque,
    NmtCommand,
    NmtState,
    PositionActualValue,
    ProducerHeartbeatTime,
    SoftwarePositionLimit,
    Statusword,
    TargetPosition,
    TpdoCommunication,
    rpdo1_cob_id,
    tpdo1_cob_id,
    tpdo2_cob_id,
)
from vsgate.errors import DriveError
from vsgate.profile import DriveMapping

Sleep = Callable[[float], None]

#: the command that leads out of each state towards OPERATION ENABLED
_ENABLE_STEP: dict[Cia402State, tuple[str, int]] = {
    Cia402State.SWITCH_ON_DISABLED: ("shutdown", Controlword.SHUTDOWN),
    Cia402State.READY_TO_SWITCH_ON: ("switch on", Controlword.SWITCH_ON),
    Cia402State.SWITCHED_ON: ("enable operation", Controlword.ENABLE_OPERATION),
    Cia402State.QUICK_STOP_ACTIVE: ("disable voltage", Controlword.DISABLE_VOLTAGE),
}

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DriveSettings:
    """What vsgate writes to a drive at boot, in SI units (converted to counts per drive).

    position_limits: (lower, upper) joint limits (rad) -> 0x607D.
    following_error_window: rad -> 0x6065.
    servo_period: s -> 0x60C2.
    heartbeat_period: s -> 0x1017 (drive's producer heartbeat).
    heartbeat_timeout: s -> 0x1016 sub 1 (drive watches the gateway, node 127).
    max_velocity_counts: counts/s -> 0x607F max profile velocity (None: leave the drive's value).
    quick_stop_deceleration_counts: counts/s² -> 0x6085 quick stop deceleration (None: leave it).
    sync_timeout: s -> 0x1400 sub 5 RPDO1 event timer (deadline) and, with it, 0x1006 communication
        cycle period = servo_period (µs); None writes both 0: no SYNC or RPDO supervision.
    torque_limit: N·m at the joint -> 0x6072 max torque, per mille of 0x6076 motor rated torque (read
        from the drive, mN·m at the motor) times the gear ratio, rounded up (None: leave the drive's).
    following_error_pdo: map 0x60F4 following error actual value into TPDO2 (synchronous, every SYNC).
    """

    position_limits: tuple[float, float]
    following_error_window: float
    servo_period: float
    heartbeat_period: float
    heartbeat_timeout: float
    max_velocity_counts: int | None = None
    quick_stop_deceleration_counts: int | None = None
    sync_timeout: float | None = None
    torque_limit: float | None = None
    following_error_pdo: bool = True


class Cia402Drive:
    """One CiA 402 drive on a canopen network, seen from the master.

    ``timeout`` (s, real time) bounds each state-machine transition and each
    wait; every failure raises :class:`DriveError` naming the node, the joint,
    the state it is stuck in and the statusword. ``sleep`` is called between
    polls (inject one to drive a manual clock in tests). ``tick`` (the master's
    :meth:`~drivers.master.Cia402Master.tick`) is called before every SDO access and
    every poll, so a master busy booting or enabling keeps its heartbeat alive.
    """

    def __init__(self, node: canopen.RemoteNode, mapping: DriveMapping, joint_name: str,
                 heartbeat: HeartbeatConsumer, timeout: float = 2.0,
                 sleep: Sleep = time.sleep, poll_interval: float = 0.002,
                 tick: Callable[[], None] | None = None):
        if node.id != mapping.node_id:
            raise ValueError(f"node id {node.id} does not match the mapping's {mapping.node_id}")
        self.node = node
        self.mapping = mapping
        self.joint_name = joint_name
        self.heartbeat = heartbeat
        self.timeout = timeout
        self._sleep = sleep
        self._tick = tick or (lambda: None)
        self._poll = poll_interval
        # heartbeat waits poll through _pause, so that they tick (an injected sleep may drive a manual clock)
        self._hb_sleep = self._pause
        #: TPDO2 carries 0x60F4 following error actual value (set by :meth:`configure`)
        self.maps_following_error = False

    @property
    def node_id(self) -> int:
        return self.node.id

    def __repr__(self) -> str:
        return f"Cia402Drive(node {self.node_id}, {self.joint_name})"

    @property
    def who(self) -> str:
        return f"node {self.node_id} ({self.joint_name})"

    # ------------------------------------------------------------------ SDO helpers

    def _pause(self, dt: float) -> None:
        """One poll interval of a wait: the master's clock-driven services, then ``sleep(dt)``."""
        self._tick()
        self._sleep(dt)

    def _sdo_write(self, index: int, subindex: int | None, value: int, what: str) -> None:
        self._tick()
        try:
            obj = self.node.sdo[index] if subindex is None else self.node.sdo[index][subindex]
            obj.raw = value
        except (SdoAbortedError, SdoCommunicationError, KeyError, can.CanError) as exc:
            where = f"0x{index:04X}" + ("" if subindex is None else f" sub {subindex}")
            raise DriveError(f"{self.who}: writing {what} ({where} = {value}) failed: {exc}", node_id=self.node_id) from None

    def _sdo_read(self, index: int, subindex: int | None, what: str) -> int:
        self._tick()
        try:
            obj = self.node.sdo[index] if subindex is None else self.node.sdo[index][subindex]
            return int(obj.raw)
        except (SdoAbortedError, SdoCommunicationError, KeyError, can.CanError) as exc:
            where = f"0x{index:04X}" + ("" if subindex is None else f" sub {subindex}")
            raise DriveError(f"{self.who}: reading {what} ({where}) failed: {exc}", node_id=self.node_id) from None

    def statusword(self) -> int:
        """0x6041 read by SDO."""
        return self._sdo_read(Statusword.INDEX, None, "statusword")

    def state(self) -> Cia402State | None:
        return Statusword.state(self.statusword())

    def write_controlword(self, value: int) -> None:
        """0x6040 written by SDO (outside cyclic operation: during streaming RPDO1 carries it)."""
        self._sdo_write(Controlword.INDEX, None, value, "controlword")

    def position_actual(self) -> int:
        """0x6064 position actual value (counts) by SDO."""
        return self._sdo_read(PositionActualValue.INDEX, None, "position actual value")

    def position_actual_rad(self) -> float:
        return float(self.mapping.to_rad(self.position_actual()))

    # ------------------------------------------------------------------ boot

    def wait_for_presence(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a boot-up message or heartbeat of this node; True if one came
        (or one was already seen)."""
        return self.heartbeat.count > 0 or self.heartbeat.wait(lambda h: h.count > 0, timeout, self._hb_sleep)

    def reset_communication(self) -> None:
        """NMT reset communication: the node answers with a boot-up message."""
        self.node.nmt.send_command(NmtCommand.RESET_COMMUNICATION)

    def wait_for_bootup(self, timeout: float, since: int, total: float | None = None) -> None:
        """Wait for a boot-up message (after ``since`` boot-ups were counted); DriveError naming the node
        and the ``total`` time waited for it (default ``timeout``)."""
        if not self.heartbeat.wait(lambda h: h.bootups > since, timeout, self._hb_sleep):
            raise DriveError(f"{self.who}: no boot-up or heartbeat within {total or timeout:g} s "
                             f"(also not after NMT reset communication); check power, wiring, node id and bit rate", node_id=self.node_id)

    def configure(self, settings: DriveSettings) -> None:
        """NMT pre-operational, then the SDO configuration for CSP (see module docstring of
        :mod:`drivers.master` for the list). Leaves the node in pre-operational."""
        self.node.nmt.send_command(NmtCommand.ENTER_PRE_OPERATIONAL)
        self._configure_pdos(settings.following_error_pdo)
        mode = ModesOfOperation.CYCLIC_SYNCHRONOUS_POSITION
        self._sdo_write(ModesOfOperation.INDEX, None, mode, "modes of operation (CSP)")
        self._wait_for(lambda: self._sdo_read(ModesOfOperationDisplay.INDEX, None, "modes of operation display") == mode,
                       f"modes of operation display 0x6061 to show {mode} (cyclic synchronous position)")
        itp = InterpolationTimePeriod.from_seconds(settings.servo_period)
        self._sdo_write(InterpolationTimePeriod.INDEX, InterpolationTimePeriod.VALUE_SUB, itp.value,
                        "interpolation time period value")
        self._sdo_write(InterpolationTimePeriod.INDEX, InterpolationTimePeriod.EXPONENT_SUB, itp.exponent,
                        "interpolation time index")
        self._write_optional(FollowingErrorWindow.INDEX, None,
                             FollowingErrorWindow.encode(settings.following_error_window, self.mapping.counts_per_rad),
                             "following error window", "the drive does not check the following error")
        lo, hi = self.software_limits_counts(settings.position_limits)
        self._sdo_write(SoftwarePositionLimit.INDEX, SoftwarePositionLimit.MIN_SUB, lo, "min position limit")
        self._sdo_write(SoftwarePositionLimit.INDEX, SoftwarePositionLimit.MAX_SUB, hi, "max position limit")
        if settings.max_velocity_counts is not None:
            self._write_optional(MaxProfileVelocity.INDEX, None,
                                 min(int(settings.max_velocity_counts), MaxProfileVelocity.MAX), "max profile velocity",
                                 "the drive does not refuse setpoint steps faster than the joint velocity limit")
        self._sdo_write(ProducerHeartbeatTime.INDEX, None, ProducerHeartbeatTime.encode(settings.heartbeat_period),
                        "producer heartbeat time")
        self._sdo_write(ConsumerHeartbeatTime.INDEX, 1,
                        ConsumerHeartbeatTime.encode(GATEWAY_NODE_ID, settings.heartbeat_timeout),
                        "consumer heartbeat time (watching the gateway, node 127)")
        self._configure_supervision(settings)
        if settings.torque_limit is not None:
            self._configure_torque_limit(settings.torque_limit)

    def _configure_torque_limit(self, torque_limit: float) -> int | None:
        """0x6072 max torque from the joint's torque limit (N·m): per mille of 0x6076 motor rated torque
        (mN·m at the motor) times the gear ratio, rounded up, at most 0xFFFF. Skipped with a warning naming
        the object when the drive has no 0x6072, or no 0x6076 to convert with. Returns the value written."""
        od = self.node.object_dictionary
        if MaxTorque.INDEX not in od:
            log.warning("%s: the object dictionary has no 0x%04X max torque: the drive's torque limit is its "
                        "vendor default, not the profile's %g N·m", self.who, MaxTorque.INDEX, torque_limit)
            return None
        if MotorRatedTorque.INDEX not in od:
            log.warning("%s: the object dictionary has no 0x%04X motor rated torque: 0x%04X max torque "
                        "(per mille of it) is left at the drive's value, not the profile's %g N·m", self.who,
                        MotorRatedTorque.INDEX, MaxTorque.INDEX, torque_limit)
            return None
        rated = self._sdo_read(MotorRatedTorque.INDEX, None, "motor rated torque")
        if rated <= 0:
            log.warning("%s: 0x%04X motor rated torque is %d: 0x%04X max torque left at the drive's value",
                        self.who, MotorRatedTorque.INDEX, rated, MaxTorque.INDEX)
            return None
        value = MaxTorque.encode(torque_limit, self.mapping.gear_ratio, rated)
        self._sdo_write(MaxTorque.INDEX, None, value, "max torque")
        return value

    def _configure_supervision(self, settings: DriveSettings) -> None:
        """How the drive reacts when it loses the master (heartbeat, SYNC, RPDO1), and how it stops.
        Each object only where the drive has it; otherwise a warning naming it and what is unsupervised."""
        # losing the gateway = fault: the drive ramps down (0x605E) and stays faulted until a conscious reset
        self._write_optional(AbortConnectionOptionCode.INDEX, None, AbortConnectionOptionCode.FAULT,
                             "abort connection option code (fault)",
                             "what the drive does when the gateway's heartbeat stops is its vendor default")
        # communication error -> pre-operational: the drive stops acting on PDOs (a stale or zombie master
        # cannot move it) but still answers SDO and sends EMCY and heartbeat, so the master can read the fault
        self._write_optional(ErrorBehaviour.INDEX, ErrorBehaviour.COMMUNICATION_ERROR_SUB, ErrorBehaviour.PRE_OPERATIONAL,
                             "error behaviour (communication error: pre-operational)",
                             "the drive's NMT state after a lost heartbeat is its vendor default")
        # 2: slow down on the quick stop ramp, then switch on disabled (quick stop active is reported
        # during the ramp; the servo loop and the gateway accept both states as stopped)
        self._write_optional(QuickStopOptionCode.INDEX, None, QuickStopOptionCode.QUICK_STOP_RAMP,
                             "quick stop option code (quick stop ramp)", "how the drive quick-stops is its vendor default")
        self._write_optional(FaultReactionOptionCode.INDEX, None, FaultReactionOptionCode.QUICK_STOP_RAMP,
                             "fault reaction option code (quick stop ramp)",
                             "how the drive stops on a fault is its vendor default")
        if settings.quick_stop_deceleration_counts is not None:
            self._write_optional(QuickStopDeceleration.INDEX, None,
                                 QuickStopDeceleration.encode(settings.quick_stop_deceleration_counts),
                                 "quick stop deceleration", "the quick stop ramp is the drive's vendor default")
        supervised = settings.sync_timeout is not None
        # without a sync_timeout both are written 0 (off): SYNC may pause between motions
        self._write_optional(CommunicationCyclePeriod.INDEX, None,
                             CommunicationCyclePeriod.encode(settings.servo_period) if supervised else 0,
                             "communication cycle period", "the drive does not notice when SYNC stops",
                             warn=supervised)
        self._write_optional(RpdoCommunication.INDEX, RpdoCommunication.EVENT_TIMER_SUB,
                             RpdoCommunication.event_timer(settings.sync_timeout) if supervised else 0,
                             "RPDO1 event timer (deadline)", "the drive does not notice when RPDO1 stops",
                             warn=supervised)

    def _write_optional(self, index: int, subindex: int | None, value: int, what: str, consequence: str,
                        warn: bool = True) -> bool:
        """Write an object the drive may lack; without it, log a warning naming the object and the
        ``consequence`` (when ``warn``). True if written."""
        od = self.node.object_dictionary
        present = index in od and (subindex is None or subindex in od[index])
        where = f"0x{index:04X}" + ("" if subindex is None else f" sub {subindex}")
        if not present:
            if warn:
                log.warning("%s: the object dictionary has no %s %s: %s", self.who, where, what, consequence)
            return False
        obj = od[index] if subindex is None else od[index][subindex]
        if getattr(obj, "writable", True):
            self._sdo_write(index, subindex, value, what)
            return True
        # a drive may fix an option read-only (e.g. 0x605E); fine if it already holds what we want
        actual = self._sdo_read(index, subindex, what)
        if actual != value and warn:
            log.warning("%s: %s %s is read-only at %d, not %d: %s", self.who, where, what, actual, value, consequence)
        return actual == value

    def software_limits_counts(self, position_limits: tuple[float, float]) -> tuple[int, int]:
        """0x607D (min, max) in counts for joint limits (rad); with direction -1 the lower joint limit
        is the upper count limit. Rounded to the nearest count, like every setpoint (DriveMapping.to_counts),
        so a setpoint at the limit itself is admissible (at most half a count beyond the limit in rad)."""
        a, b = (int(c) for c in self.mapping.to_counts(list(position_limits)))
        lo, hi = min(a, b), max(a, b)
        return max(lo, TargetPosition.MIN), min(hi, TargetPosition.MAX)

    def _configure_pdos(self, following_error: bool = True) -> None:
        """RPDO1 = 0x6040 + 0x607A and TPDO1 = 0x6041 + 0x6064, both synchronous (type 1); with
        ``following_error`` TPDO2 = 0x60F4 (type 1) where the drive has 0x60F4 and a second TPDO (else a
        warning naming what is missing); every other PDO disabled. Uses canopen's PDO maps (read from the
        node, then saved by SDO)."""
        wanted = {("rpdo", 1): (RPDO1_MAPPING, rpdo1_cob_id(self.node_id)),
                  ("tpdo", 1): (TPDO1_MAPPING, tpdo1_cob_id(self.node_id))}
        if following_error and self._following_error_pdo_possible():
            wanted[("tpdo", 2)] = (TPDO2_MAPPING, tpdo2_cob_id(self.node_id))
        try:
            self.node.rpdo.read()
            self.node.tpdo.read()
            for kind, pdos in (("rpdo", self.node.rpdo), ("tpdo", self.node.tpdo)):
                for number, pdo in pdos.map.items():
                    if (kind, number) not in wanted:
                        pdo.enabled = False
                        continue
                    mapping, cob_id = wanted[(kind, number)]
                    pdo.clear()
                    for entry in mapping:
                        pdo.add_variable(entry.index, entry.subindex, entry.bits)
                    pdo.cob_id = cob_id
                    pdo.trans_type = TpdoCommunication.SYNCHRONOUS_EVERY_SYNC
                    pdo.enabled = True
                pdos.save()
        except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
            raise DriveError(f"{self.who}: PDO configuration by SDO failed: {exc}", node_id=self.node_id) from None
        self.maps_following_error = ("tpdo", 2) in wanted

    def _following_error_pdo_possible(self) -> bool:
        """Whether 0x60F4 can go into TPDO2 (the object, mappable, and TPDO2's parameters exist); if not, a
        warning naming what is missing."""
        od = self.node.object_dictionary
        index = FollowingErrorActualValue.INDEX
        if index not in od or not getattr(od[index], "pdo_mappable", True):
            log.warning("%s: the object dictionary has no PDO-mappable 0x%04X following error actual value: the "
                        "servo loop sees only its own target-versus-feedback figure", self.who, index)
            return False
        if 0x1801 not in od or 0x1A01 not in od:
            log.warning("%s: the object dictionary has no TPDO2 (0x1801 / 0x1A01): 0x%04X following error actual "
                        "value is not streamed", self.who, index)
            return False
        return True

    def start(self, timeout: float) -> None:
        """NMT start remote node; wait for a heartbeat that shows OPERATIONAL."""
        self.await_operational(self.send_start(), timeout)

    def send_start(self) -> int:
        """NMT start remote node (a no-op for a node already operational); returns the heartbeat count
        before it, for :meth:`await_operational`."""
        before = self.heartbeat.count
        self.node.nmt.send_command(NmtCommand.START_REMOTE_NODE)
        return before

    def await_operational(self, before: int, timeout: float) -> None:
        """Wait for a heartbeat after ``before`` that shows OPERATIONAL (the last one seen may be stale)."""
        ok = self.heartbeat.wait(lambda h: h.count > before and h.state == NmtState.OPERATIONAL, timeout,
                                 self._hb_sleep)
        if not ok:
            raise DriveError(f"{self.who}: not NMT operational {timeout:g} s after start "
                             f"(last heartbeat state {self.heartbeat.state!r})", node_id=self.node_id)

    # ------------------------------------------------------------------ state machine

    def _wait_for(self, predicate: Callable[[], bool], what: str, timeout: float | None = None) -> None:
        timeout = self.timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise DriveError(f"{self.who}: timed out after {timeout:g} s waiting for {what}", node_id=self.node_id)
            self._pause(self._poll)

    def _await_state(self, targets: tuple[Cia402State, ...], command: str) -> int:
        deadline = time.monotonic() + self.timeout
        while True:
            sw = self.statusword()
            if Statusword.state(sw) in targets:
                return sw
            if time.monotonic() > deadline:
                want = " or ".join(t.label for t in targets)
                raise DriveError(f"{self.who}: '{command}' did not reach {want} within {self.timeout:g} s; "
                                 f"stuck in {Statusword.describe(sw)}", node_id=self.node_id)
            self._pause(self._poll)

    def fault_reset(self) -> None:
        """Fault reset: rising edge of controlword bit 7 (0x0000 then 0x0080); waits to leave FAULT."""
        self.write_controlword(Controlword.DISABLE_VOLTAGE)  # bit 7 low, for the rising edge
        self.write_controlword(Controlword.FAULT_RESET)
        self._await_state((Cia402State.SWITCH_ON_DISABLED, Cia402State.READY_TO_SWITCH_ON), "fault reset")
        self.write_controlword(Controlword.DISABLE_VOLTAGE)

    def hold_position(self) -> int:
        """0x607A := 0x6064, so that enabling CSP holds the current position. Returns the counts."""
        actual = self.position_actual()
        self._sdo_write(TargetPosition.INDEX, None, actual, "target position (hold actual)")
        return actual

    def enable(self) -> None:
        """Walk the state machine to OPERATION ENABLED from any state (fault reset if faulted),
        after setting the target to the actual position. Each step is bounded by ``timeout``."""
        self.hold_position()
        for _ in range(8):
            sw = self.statusword()
            st = Statusword.state(sw)
            if st is Cia402State.OPERATION_ENABLED:
                return
            if st is Cia402State.FAULT:
                self.fault_reset()
                continue
            if st in (Cia402State.NOT_READY_TO_SWITCH_ON, Cia402State.FAULT_REACTION_ACTIVE, None):
                self._await_state((Cia402State.SWITCH_ON_DISABLED, Cia402State.FAULT), "wait for self-test / fault reaction")
                continue
            command, cw = _ENABLE_STEP[st]
            self.write_controlword(cw)
            nxt = {
                Cia402State.SWITCH_ON_DISABLED: (Cia402State.READY_TO_SWITCH_ON,),
                Cia402State.READY_TO_SWITCH_ON: (Cia402State.SWITCHED_ON,),
                Cia402State.SWITCHED_ON: (Cia402State.OPERATION_ENABLED,),
                Cia402State.QUICK_STOP_ACTIVE: (Cia402State.SWITCH_ON_DISABLED,),
            }[st]
            self._await_state(nxt + (Cia402State.FAULT,), command)
        sw = self.statusword()
        raise DriveError(f"{self.who}: could not enable operation; stuck in {Statusword.describe(sw)}", node_id=self.node_id)

    def disable(self) -> None:
        """Disable voltage (controlword 0x0000) -> SWITCH ON DISABLED (or stays in FAULT)."""
        self.write_controlword(Controlword.DISABLE_VOLTAGE)
        self._await_state((Cia402State.SWITCH_ON_DISABLED, Cia402State.FAULT), "disable voltage")

    def quick_stop(self) -> None:
        """Quick stop by SDO (controlword 0x0002): for use outside cyclic operation."""
        self.write_controlword(Controlword.QUICK_STOP)
