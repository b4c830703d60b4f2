"""CiA 301 communication objects and services of vsgate's vocabulary: NMT, SYNC, EMCY, heartbeat,
SDO abort codes, PDO communication parameters, communication supervision (0x1006, 0x1016, 0x1029).

Nothing here touches a bus. :mod:`drivers.cia402_objects` re-exports every name, so master and
simulator import the whole vocabulary from there. Reference: CiA 301 (CANopen application layer).
"""
from __future__ import annotations

import enum
import struct

from vsgate.errors import DriveError


# --------------------------------------------------------------------------- CiA 301 services

class NmtCommand:
    """NMT module control (COB-ID 0x000): command specifiers (byte 0; byte 1 is the node id, 0 = all)."""

    COB_ID = 0x000
    START_REMOTE_NODE = 0x01  # -> OPERATIONAL
    STOP_REMOTE_NODE = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """NMT state as a node reports it in its heartbeat byte (toggle bit 7 masked off). ``BOOT_UP``
    (the boot-up message's byte) is also the state the standard calls initialising."""

    BOOT_UP = 0x00
    INITIALISING = 0x00  # alias of BOOT_UP
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F

    @property
    def label(self) -> str:
        """As CiA 301 writes it: INITIALISING, STOPPED, OPERATIONAL, PRE-OPERATIONAL."""
        return "INITIALISING" if self is NmtState.BOOT_UP else self.name.replace("_", "-")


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


class EmcyCode(enum.IntEnum):
    """EMCY error codes (CiA 301 Table 21, CiA 402 part 2 Annex A) that vsgate's drives produce."""

    ERROR_RESET = 0x0000
    GENERIC = 0x1000
    COMMUNICATION = 0x8100  # NMT left OPERATIONAL while operation enabled
    HEARTBEAT = 0x8130  # life guard / heartbeat error
    PDO_LENGTH = 0x8210  # PDO not processed due to length error
    PDO_LENGTH_EXCEEDED = 0x8220
    RPDO_TIMEOUT = 0x8250  # RPDO timeout (0x1400 sub 5 event timer expired)
    VELOCITY = 0x8400  # velocity speed controller
    FOLLOWING_ERROR = 0x8611
    REFERENCE_LIMIT = 0x8612
    # CiA 301 has no code for a SYNC that stops (CANopenNode reports the generic 0x8100); CiA 402-2
    # Annex A lists 0x8700 "sync controller", the code a CSP drive's lost SYNC loop falls under
    SYNC_LOST = 0x8700


class ErrorRegister:
    """0x1001 error register (UNSIGNED8): bit 0 generic plus one category bit per error code."""

    INDEX = 0x1001

    @staticmethod
    def for_code(code: int) -> int:
        """The register bits an EMCY ``code`` sets (0 for error reset)."""
        if code == 0:
            return 0
        top = code >> 12
        if top == 0x2:
            return 0x01 | 0x02  # current
        if top == 0x3:
            return 0x01 | 0x04  # voltage
        if top == 0x4:
            return 0x01 | 0x08  # temperature
        if code & 0xFF00 in (0x8100, 0x8200):
            return 0x01 | 0x10  # communication
        if code & 0xFF00 in (0x8600, 0x8700) or top == 0x6:
            return 0x01 | 0x20  # device profile specific
        if code & 0xFF00 == 0xFF00:
            return 0x01 | 0x80  # manufacturer specific
        return 0x01


class SdoAbortCode(enum.IntEnum):
    """SDO abort codes (CiA 301 Table 22) a drive answers with."""

    UNSUPPORTED_ACCESS = 0x06010000
    WRITE_READ_ONLY = 0x06010002
    CANNOT_MAP = 0x06040041
    MAP_TOO_LONG = 0x06040042
    LENGTH = 0x06070010
    VALUE_RANGE = 0x06090030
    VALUE_TOO_HIGH = 0x06090031
    VALUE_TOO_LOW = 0x06090032


class Heartbeat:
    """Heartbeat (COB-ID 0x700 + node, 1 byte: NMT state)."""

    COB_ID_BASE = 0x700
    DATA_BYTES = 1

    @staticmethod
    def cob_id(node_id: int) -> int:
        return Heartbeat.COB_ID_BASE + node_id


def _whole_units(value_s: float, what: str, per_second: float = 1000.0, unit: str = "ms", hi: int = 0xFFFF) -> int:
    """``value_s`` (s) in whole ``unit`` (``per_second`` of them in a second), 1..``hi``, else a
    DriveError naming ``what``."""
    n = int(round(value_s * per_second))
    if not 1 <= n <= hi:
        raise DriveError(f"{what}: {value_s} s is not 1..{hi} {unit}")
    return n


class CommunicationCyclePeriod:
    """0x1006 communication cycle period (UNSIGNED32, µs): the SYNC interval; 0 = no SYNC supervision."""

    INDEX = 0x1006

    @staticmethod
    def encode(period_s: float) -> int:
        return _whole_units(period_s, "0x1006 communication cycle period", 1e6, "µs", 0xFFFFFFFF)


class ProducerHeartbeatTime:
    """0x1017 producer heartbeat time (UNSIGNED16, ms)."""

    INDEX = 0x1017

    @staticmethod
    def encode(period_s: float) -> int:
        return _whole_units(period_s, "0x1017 producer heartbeat time")


class ConsumerHeartbeatTime:
    """0x1016 consumer heartbeat time, sub 1..n (UNSIGNED32): bits 16-23 node id, bits 0-15 timeout (ms)."""

    INDEX = 0x1016

    @staticmethod
    def encode(producer_node_id: int, timeout_s: float) -> int:
        ms = _whole_units(timeout_s, "0x1016 consumer heartbeat time")
        return (producer_node_id & 0x7F) << 16 | ms


class ErrorBehaviour:
    """0x1029 error behaviour (array of UNSIGNED8), sub 1 = communication error (heartbeat loss, bus-off):
    the NMT state a node enters. 0 pre-operational (only if it was operational), 1 no change, 2 stopped."""

    INDEX = 0x1029
    COMMUNICATION_ERROR_SUB = 1
    PRE_OPERATIONAL = 0
    NO_CHANGE = 1
    STOPPED = 2


class RpdoCommunication:
    """0x1400 + n RPDO communication parameter; sub 1 COB-ID, sub 2 transmission type, sub 5 event
    timer (UNSIGNED16, ms): the deadline monitoring of the RPDO (0 = off)."""

    INDEX = 0x1400
    COB_ID_BASE = {1: 0x200, 2: 0x300, 3: 0x400, 4: 0x500}
    EVENT_TIMER_SUB = 5

    @staticmethod
    def event_timer(deadline_s: float) -> int:
        return _whole_units(deadline_s, "0x1400 sub 5 RPDO event timer (deadline)")


class TpdoCommunication:
    """0x1800 + n TPDO communication parameter; sub 1 COB-ID, sub 2 transmission type."""

    COB_ID_BASE = {1: 0x180, 2: 0x280, 3: 0x380, 4: 0x480}
    #: transmission type 1: synchronous, sent after every SYNC (CiA 301 7.5.2.35)
    SYNCHRONOUS_EVERY_SYNC = 1
