"""CiA 402 / CiA 301 protocol objects used by the vsgate master, one class per object.

Each class names the object after the standard and carries its index (and
sub-indices), its size in bits and the encodings the master needs. Nothing
here touches a bus: these are the numbers of the standard, in one place.

References: CiA 301 (communication profile: NMT, SYNC, EMCY, PDO, heartbeat)
and CiA 402 part 2 (drive profile: state machine, cyclic synchronous position).
"""
from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from pathlib import Path

from vsgate.errors import DriveError

#: Node id of the vsgate gateway itself (it produces heartbeat COB-ID 0x700 + 127 = 0x77F).
GATEWAY_NODE_ID = 127

#: The object dictionary of vsgate's servo drive, which the master and the simulated drives default to.
DEFAULT_EDS = Path(__file__).resolve().parent / "vsgate_servo.eds"


# --------------------------------------------------------------------------- CiA 301 communication objects

class NmtCommand:
    """NMT module control (COB-ID 0x000): command specifiers."""

    COB_ID = 0x000
    START_REMOTE_NODE = 0x01  # -> OPERATIONAL
    STOP_REMOTE_NODE = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """NMT state byte as sent in a heartbeat (toggle bit 7 masked off)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class Sync:
    """SYNC object (COB-ID 0x080, no data): drives latch RPDO targets and send TPDOs on it."""

    COB_ID = 0x080
    DATA_BYTES = 0


class Emergency:
    """EMCY object (COB-ID 0x080 + node): error code (u16), error register (u8), 5 vendor bytes."""

    COB_ID_BASE = 0x080
    STRUCT = struct.Struct("<HB5s")
    ERROR_RESET = 0x0000  # code of the "error reset / no error" EMCY

    @staticmethod
    def cob_id(node_id: int) -> int:
        return Emergency.COB_ID_BASE + node_id


class Heartbeat:
    """Heartbeat (COB-ID 0x700 + node, 1 byte: NMT state)."""

    COB_ID_BASE = 0x700
    DATA_BYTES = 1

    @staticmethod
    def cob_id(node_id: int) -> int:
        return Heartbeat.COB_ID_BASE + node_id


class ProducerHeartbeatTime:
    """0x1017 producer heartbeat time (UNSIGNED16, ms)."""

    INDEX = 0x1017

    @staticmethod
    def encode(period_s: float) -> int:
        ms = int(round(period_s * 1000.0))
        if not 1 <= ms <= 0xFFFF:
            raise DriveError(f"0x1017 producer heartbeat time: {period_s} s is not 1..65535 ms")
        return ms


class ConsumerHeartbeatTime:
    """0x1016 consumer heartbeat time, sub 1..n (UNSIGNED32): bits 16-23 node id, bits 0-15 timeout (ms)."""

    INDEX = 0x1016

    @staticmethod
    def encode(producer_node_id: int, timeout_s: float) -> int:
        ms = int(round(timeout_s * 1000.0))
        if not 1 <= ms <= 0xFFFF:
            raise DriveError(f"0x1016 consumer heartbeat time: {timeout_s} s is not 1..65535 ms")
        return (producer_node_id & 0x7F) << 16 | ms


class RpdoCommunication:
    """0x1400 + n RPDO communication parameter; sub 1 COB-ID, sub 2 transmission type."""

    COB_ID_BASE = {1: 0x200, 2: 0x300, 3: 0x400, 4: 0x500}


class TpdoCommunication:
    """0x1800 + n TPDO communication parameter; sub 1 COB-ID, sub 2 transmission type."""

    COB_ID_BASE = {1: 0x180, 2: 0x280, 3: 0x380, 4: 0x480}
    #: transmission type 1: synchronous, sent after every SYNC (CiA 301 7.5.2.35)
    SYNCHRONOUS_EVERY_SYNC = 1


# --------------------------------------------------------------------------- CiA 402 drive objects

class Controlword:
    """0x6040 controlword (UNSIGNED16). Commands of the CiA 402 state machine (bits 0-3, 7)."""

    INDEX = 0x6040
    BITS = 16
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    ENABLE_OPERATION = 0x000F
    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    DISABLE_OPERATION = 0x0007
    #: fault reset acts on the rising edge of bit 7: write 0x0000, then 0x0080
    FAULT_RESET = 0x0080


class Cia402State(enum.Enum):
    """Drive states of CiA 402, each recognised by (statusword & mask) == value."""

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
        return self.value[0]

    @property
    def pattern(self) -> int:
        return self.value[1]

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", " ")


class Statusword:
    """0x6041 statusword (UNSIGNED16)."""

    INDEX = 0x6041
    BITS = 16
    FAULT_BIT = 1 << 3
    WARNING_BIT = 1 << 7
    #: in cyclic synchronous position mode, bit 13 is "following error"
    FOLLOWING_ERROR_BIT = 1 << 13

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


class ModesOfOperation:
    """0x6060 modes of operation (INTEGER8); 0x6061 is its display."""

    INDEX = 0x6060
    CYCLIC_SYNCHRONOUS_POSITION = 8


class ModesOfOperationDisplay:
    """0x6061 modes of operation display (INTEGER8): the mode the drive actually runs."""

    INDEX = 0x6061


class AbortConnectionOptionCode:
    """0x6007 abort connection option code (INTEGER16): the drive's reaction when it loses the master
    (e.g. its consumer heartbeat 0x1016 times out): 0 none, 1 fault, 2 disable voltage, 3 quick stop."""

    INDEX = 0x6007
    FAULT = 1
    QUICK_STOP = 3


class PositionActualValue:
    """0x6064 position actual value (INTEGER32, counts)."""

    INDEX = 0x6064
    BITS = 32


class FollowingErrorWindow:
    """0x6065 following error window (UNSIGNED32, counts)."""

    INDEX = 0x6065

    @staticmethod
    def encode(window_rad: float, counts_per_rad: float) -> int:
        counts = int(round(abs(window_rad * counts_per_rad)))
        return max(1, min(counts, 0xFFFFFFFE))


class TargetPosition:
    """0x607A target position (INTEGER32, counts)."""

    INDEX = 0x607A
    BITS = 32
    MIN = -(2**31)
    MAX = 2**31 - 1


class MaxProfileVelocity:
    """0x607F max profile velocity (UNSIGNED32, velocity units; counts/s on vsgate's servo). In CSP the
    drive refuses a target step faster than this: the drive-side guard behind vsgate's own check."""

    INDEX = 0x607F
    MAX = 0xFFFFFFFF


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


def pdo_bytes(mapping: tuple[PdoEntry, ...]) -> int:
    """Payload size in bytes of a PDO with this mapping."""
    return math.ceil(sum(e.bits for e in mapping) / 8)


def rpdo1_cob_id(node_id: int) -> int:
    return RpdoCommunication.COB_ID_BASE[1] + node_id


def tpdo1_cob_id(node_id: int) -> int:
    return TpdoCommunication.COB_ID_BASE[1] + node_id
