"""CiA 301 / CiA 402 vocabulary of vsgate: one set of names for the master and the simulated drives.

Each class names an object or service after the standard and carries its index (and sub-indices),
its size in bits and the encodings both sides need; enums name the states and commands. Nothing
here touches a bus: these are the numbers of the standard, in one place. Naming rule: a *command*
is a whole controlword value a master writes (:class:`DeviceControlCommand`, also as
``Controlword.SHUTDOWN`` …), a *bit* is one flag of a word (:class:`ControlwordBit`,
:class:`StatuswordBit`).

The CiA 301 communication objects live in :mod:`drivers.cia301_objects` and are re-exported here,
so both sides import the whole vocabulary from this module. References: CiA 301 (communication
profile) and CiA 402 part 2 (drive profile: state machine, cyclic synchronous position, option codes).
"""
from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from pathlib import Path

from drivers.cia301_objects import (  # noqa: F401 - re-exported: one vocabulary for master and simulator
    NmtCommand,
    NmtState,
    Sync,
    Emergency,
    EmcyCode,
    ErrorRegister,
    SdoAbortCode,
    Heartbeat,
    CommunicationCyclePeriod,
    ProducerHeartbeatTime,
    ConsumerHeartbeatTime,
    ErrorBehaviour,
    RpdoCommunication,
    TpdoCommunication,
)
from vsgate.errors import DriveError
# defined in vsgate.profile (the profile validation needs them); re-exported here
from vsgate.profile import GATEWAY_NODE_ID, INT32_MAX, INT32_MIN  # noqa: F401


#: The object dictionary of vsgate's servo drive, which the master and the simulated drives default to.
DEFAULT_EDS = Path(__file__).resolve().parent / "vsgate_servo.eds"
#: a CiA 402 EDS written by another project (ROS-Industrial's ros2_canopen, Apache-2.0; see
#: drivers/eds/README.md): CSP essentials without 0x607F, 0x6007, 0x1006, 0x60F4, 0x6077
FOREIGN_EDS = Path(__file__).resolve().parent / "eds" / "ros2_canopen_cia402_slave.eds"


# --------------------------------------------------------------------------- CiA 402 drive objects

class Cia402State(enum.Enum):
    """Drive states of CiA 402 (IEC 61800-7-201), each recognised by (statusword & mask) == pattern;
    ``value`` is (mask, pattern). The one drive-state enum of vsgate, master and simulator alike.

    =========================  =======  ======
    state                      pattern  mask
    =========================  =======  ======
    not ready to switch on     0x0000   0x004F
    switch on disabled         0x0040   0x004F
    ready to switch on         0x0021   0x006F
    switched on                0x0023   0x006F
    operation enabled          0x0027   0x006F
    quick stop active          0x0007   0x006F
    fault reaction active      0x000F   0x004F
    fault                      0x0008   0x004F
    =========================  =======  ======
    """

    NOT_READY_TO_SWITCH_ON = (0x004F, 0x0000)
    SWITCH_ON_DISABLED = (0x004F, 0x0040)
    READY_TO_SWITCH_ON = (0x006F, 0x0021)
    SWITCHED_ON = (0x006F, 0x0023)
    OPERATION_ENABLED = (0x006F, 0x0027)
    QUICK_STOP_ACTIVE = (0x006F, 0x0007)
    FAULT_REACTION_ACTIVE = (0x004F, 0x000F)
    FAULT = (0x004F, 0x0008)

    @property
    def mask(self) -> int:
        """Statusword bits that identify this state (0x004F or 0x006F)."""
        return self.value[0]

    @property
    def pattern(self) -> int:
        """The state's bits under :attr:`mask`."""
        return self.value[1]

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", " ")

    @classmethod
    def from_statusword(cls, statusword: int) -> "Cia402State":
        """The state a statusword reports; ValueError for a pattern the standard does not define."""
        state = Statusword.state(statusword)
        if state is None:
            raise ValueError(f"statusword 0x{statusword:04X} matches no CiA 402 state")
        return state


class DeviceControlCommand(enum.IntEnum):
    """CiA 402 device control commands, valued by the controlword a master writes for each (bits 0-3, 7).
    A drive decodes any controlword into one of them with :meth:`Controlword.decode`."""

    DISABLE_VOLTAGE = 0x0000  # 0xxx xx0x
    QUICK_STOP = 0x0002  # 0xxx x01x
    SHUTDOWN = 0x0006  # 0xxx x110
    SWITCH_ON = 0x0007  # 0xxx 0111, also "disable operation"
    DISABLE_OPERATION = 0x0007  # alias of SWITCH_ON
    ENABLE_OPERATION = 0x000F  # 0xxx 1111, also "switch on + enable operation"
    #: fault reset acts on the rising edge of bit 7: write 0x0000, then 0x0080
    FAULT_RESET = 0x0080


class ControlwordBit(enum.IntFlag):
    """0x6040 controlword bits."""

    SWITCH_ON = 1 << 0
    ENABLE_VOLTAGE = 1 << 1
    QUICK_STOP = 1 << 2  # active low: 0 = quick stop
    ENABLE_OPERATION = 1 << 3
    FAULT_RESET = 1 << 7  # rising edge
    HALT = 1 << 8


class Controlword:
    """0x6040 controlword (UNSIGNED16). The command names are the values a master writes
    (:class:`DeviceControlCommand`); the bits are :class:`ControlwordBit`."""

    INDEX = 0x6040
    BITS = 16
    SHUTDOWN = DeviceControlCommand.SHUTDOWN
    SWITCH_ON = DeviceControlCommand.SWITCH_ON
    ENABLE_OPERATION = DeviceControlCommand.ENABLE_OPERATION
    DISABLE_VOLTAGE = DeviceControlCommand.DISABLE_VOLTAGE
    QUICK_STOP = DeviceControlCommand.QUICK_STOP
    DISABLE_OPERATION = DeviceControlCommand.DISABLE_OPERATION
    FAULT_RESET = DeviceControlCommand.FAULT_RESET

    @staticmethod
    def decode(value: int, previous: int) -> DeviceControlCommand:
        """The command a controlword gives; ``previous`` is the last value, for the bit 7 edge."""
        if value & ControlwordBit.FAULT_RESET and not previous & ControlwordBit.FAULT_RESET:
            return DeviceControlCommand.FAULT_RESET
        if not value & ControlwordBit.ENABLE_VOLTAGE:
            return DeviceControlCommand.DISABLE_VOLTAGE
        if not value & ControlwordBit.QUICK_STOP:
            return DeviceControlCommand.QUICK_STOP
        if not value & ControlwordBit.SWITCH_ON:
            return DeviceControlCommand.SHUTDOWN
        if value & ControlwordBit.ENABLE_OPERATION:
            return DeviceControlCommand.ENABLE_OPERATION
        return DeviceControlCommand.SWITCH_ON


class StatuswordBit(enum.IntFlag):
    """0x6041 statusword bits (besides the state pattern of :class:`Cia402State`)."""

    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5  # 1 = quick stop NOT active
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT_ACTIVE = 1 << 11
    CSP_FOLLOWING_TARGET = 1 << 12  # CSP: drive follows the command value
    CSP_FOLLOWING_ERROR = 1 << 13  # CSP: following error


class Statusword:
    """0x6041 statusword (UNSIGNED16): its state (:class:`Cia402State`) and bits (:class:`StatuswordBit`)."""

    INDEX = 0x6041
    BITS = 16
    FAULT_BIT = StatuswordBit.FAULT
    WARNING_BIT = StatuswordBit.WARNING
    FOLLOWING_ERROR_BIT = StatuswordBit.CSP_FOLLOWING_ERROR

    @staticmethod
    def state(statusword: int) -> Cia402State | None:
        """The CiA 402 state this statusword shows, or None for a pattern the standard does not define."""
        for st in Cia402State:
            if statusword & st.mask == st.pattern:
                return st
        return None

    @staticmethod
    def describe(statusword: int) -> str:
        st = Statusword.state(statusword)
        return f"{st.label if st else 'undefined state'} (statusword 0x{statusword:04X})"

    @staticmethod
    def compose(state: Cia402State, *, voltage_enabled: bool = True, remote: bool = True,
                target_reached: bool = False, internal_limit: bool = False,
                following_target: bool = False, following_error: bool = False) -> int:
        """The statusword a drive in ``state`` sends, with the given flag bits."""
        word = state.pattern
        flags = ((voltage_enabled and state is not Cia402State.NOT_READY_TO_SWITCH_ON, StatuswordBit.VOLTAGE_ENABLED),
                 (remote, StatuswordBit.REMOTE), (target_reached, StatuswordBit.TARGET_REACHED),
                 (internal_limit, StatuswordBit.INTERNAL_LIMIT_ACTIVE),
                 (following_target, StatuswordBit.CSP_FOLLOWING_TARGET),
                 (following_error, StatuswordBit.CSP_FOLLOWING_ERROR))
        for on, bit in flags:
            if on:
                word |= bit
        return int(word)


class ModesOfOperation:
    """0x6060 modes of operation (INTEGER8); 0x6061 is its display."""

    INDEX = 0x6060
    NO_MODE = 0
    CYCLIC_SYNCHRONOUS_POSITION = 8


class ModesOfOperationDisplay:
    """0x6061 modes of operation display (INTEGER8): the mode the drive actually runs."""

    INDEX = 0x6061


class AbortConnectionOptionCode:
    """0x6007 abort connection option code (INTEGER16): the drive's reaction when it loses the master
    (e.g. its consumer heartbeat 0x1016 times out): 0 none, 1 fault, 2 disable voltage, 3 quick stop."""

    INDEX = 0x6007
    NO_ACTION = 0
    FAULT = 1
    DISABLE_VOLTAGE = 2
    QUICK_STOP = 3


class QuickStopOptionCode:
    """0x605A quick stop option code (INTEGER16): 0 disable drive function, 1 slow down on the slow-down
    ramp, 2 on the quick stop ramp 0x6085, 3 at the current limit, 4 at the voltage limit, each then
    switch on disabled; 5-8 the same ramps, then stay in quick stop active."""

    INDEX = 0x605A
    DISABLE_DRIVE = 0
    QUICK_STOP_RAMP = 2
    QUICK_STOP_RAMP_HOLD = 6

    @staticmethod
    def holds(code: int) -> bool:
        """True for the codes (5-8) after which the drive stays in quick stop active."""
        return 5 <= code <= 8


class FaultReactionOptionCode:
    """0x605E fault reaction option code (INTEGER16): 0 disable drive function (coast), 1 slow down on
    the slow-down ramp, 2 on the quick stop ramp 0x6085, 3 at the current limit, 4 at the voltage limit."""

    INDEX = 0x605E
    DISABLE_DRIVE = 0
    QUICK_STOP_RAMP = 2


class QuickStopDeceleration:
    """0x6085 quick stop deceleration (UNSIGNED32, counts/s² on vsgate's servo)."""

    INDEX = 0x6085
    MAX = 0xFFFFFFFF

    @staticmethod
    def encode(deceleration_counts: float) -> int:
        return int(max(1, min(QuickStopDeceleration.MAX, round(abs(deceleration_counts)))))


class PositionActualValue:
    """0x6064 position actual value (INTEGER32, counts)."""

    INDEX = 0x6064
    BITS = 32


class FollowingErrorWindow:
    """0x6065 following error window (UNSIGNED32, counts); 0xFFFFFFFF switches the check off."""

    INDEX = 0x6065
    OFF = 0xFFFFFFFF

    @staticmethod
    def encode(window_rad: float, counts_per_rad: float) -> int:
        counts = int(round(abs(window_rad * counts_per_rad)))
        return max(1, min(counts, 0xFFFFFFFE))


class TargetPosition:
    """0x607A target position (INTEGER32, counts)."""

    INDEX = 0x607A
    BITS = 32
    MIN = INT32_MIN
    MAX = INT32_MAX

    @staticmethod
    def clamp(counts: float) -> int:
        """``counts`` rounded to the nearest count inside the INTEGER32 range."""
        return int(max(INT32_MIN, min(INT32_MAX, round(counts))))


class MaxProfileVelocity:
    """0x607F max profile velocity (UNSIGNED32, velocity units; counts/s on vsgate's servo). In CSP the
    drive refuses a target step faster than this: the drive-side guard behind vsgate's own check."""

    INDEX = 0x607F
    MAX = 0xFFFFFFFF


class MaxTorque:
    """0x6072 max torque: UNSIGNED16, per mille of 0x6076 motor rated torque."""

    INDEX = 0x6072
    MAX = 0xFFFF

    @staticmethod
    def encode(joint_torque: float, gear_ratio: float, rated_mnm: int) -> int:
        """Per mille for ``joint_torque`` (N·m at the joint, after a gear of ``gear_ratio``) of the motor's
        rated torque ``rated_mnm`` (mN·m, 0x6076), rounded up (the drive never cuts below the limit)."""
        motor_mnm = joint_torque / abs(gear_ratio) * 1000.0
        return int(min(MaxTorque.MAX, math.ceil(1000.0 * motor_mnm / rated_mnm - 1e-9)))


class MotorRatedTorque:
    """0x6076 motor rated torque: UNSIGNED32, mN·m at the motor."""

    INDEX = 0x6076


class SoftwarePositionLimit:
    """0x607D software position limit: sub 1 min, sub 2 max (INTEGER32, counts)."""

    INDEX = 0x607D
    MIN_SUB = 1
    MAX_SUB = 2


@dataclass(frozen=True)
class InterpolationTimePeriod:
    """0x60C2 interpolation time period: sub 1 value (UNSIGNED8), sub 2 index (INTEGER8).

    The period is value · 10^index seconds (CiA 402), e.g. 4 ms = (4, -3).
    """

    value: int
    exponent: int

    INDEX = 0x60C2
    VALUE_SUB = 1
    EXPONENT_SUB = 2

    @classmethod
    def from_seconds(cls, period_s: float) -> "InterpolationTimePeriod":
        # milliseconds first (what drives support most widely), then finer, then coarser
        for exponent in (-3, -4, -5, -6, -2, -1, 0):
            value = period_s / 10.0**exponent
            if abs(value - round(value)) < 1e-6 * max(1.0, value) and 1 <= round(value) <= 255:
                return cls(int(round(value)), exponent)
        raise DriveError(f"0x60C2 interpolation time period: {period_s} s cannot be written as n·10^e s "
                         f"with n in 1..255 and e in -6..0")

    @property
    def seconds(self) -> float:
        return self.value * 10.0**self.exponent


# --------------------------------------------------------------------------- the PDO layout vsgate configures

@dataclass(frozen=True)
class PdoEntry:
    """One mapped object: index, sub-index, size in bits."""

    index: int
    subindex: int
    bits: int

    @property
    def mapping_value(self) -> int:
        """The 0x16xx / 0x1Axx mapping entry: index << 16 | sub << 8 | bits."""
        return self.index << 16 | self.subindex << 8 | self.bits


#: RPDO1 (master -> drive): controlword, target position. Payload '<Hi' (6 bytes).
RPDO1_MAPPING: tuple[PdoEntry, ...] = (
    PdoEntry(Controlword.INDEX, 0, Controlword.BITS),
    PdoEntry(TargetPosition.INDEX, 0, TargetPosition.BITS),
)
RPDO1_STRUCT = struct.Struct("<Hi")

#: TPDO1 (drive -> master): statusword, position actual value. Payload '<Hi' (6 bytes).
TPDO1_MAPPING: tuple[PdoEntry, ...] = (
    PdoEntry(Statusword.INDEX, 0, Statusword.BITS),
    PdoEntry(PositionActualValue.INDEX, 0, PositionActualValue.BITS),
)
TPDO1_STRUCT = struct.Struct("<Hi")


class FollowingErrorActualValue:
    """0x60F4 following error actual value: INTEGER32, counts (position demand − position actual)."""

    INDEX = 0x60F4
    BITS = 32


#: TPDO2 (drive -> master), where the drive has 0x60F4: following error actual value. Payload '<i' (4 bytes).
TPDO2_MAPPING: tuple[PdoEntry, ...] = (
    PdoEntry(FollowingErrorActualValue.INDEX, 0, FollowingErrorActualValue.BITS),
)
TPDO2_STRUCT = struct.Struct("<i")


def pdo_bytes(mapping: tuple[PdoEntry, ...]) -> int:
    """Payload size in bytes of a PDO with this mapping."""
    return math.ceil(sum(e.bits for e in mapping) / 8)


def rpdo1_cob_id(node_id: int) -> int:
    return RpdoCommunication.COB_ID_BASE[1] + node_id


def tpdo1_cob_id(node_id: int) -> int:
    return TpdoCommunication.COB_ID_BASE[1] + node_id


def tpdo2_cob_id(node_id: int) -> int:
    return TpdoCommunication.COB_ID_BASE[2] + node_id
