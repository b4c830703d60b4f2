"""Worst-case CAN bus load of the cyclic CSP traffic, and the check that refuses an overloaded servo period.

Frame length (CAN 2.0A, 11-bit identifier), worst case with bit stuffing, after
Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN) schedulability
analysis: refuted, revisited and revised", Real-Time Systems 35 (2007), eq. (1)::

    bits(n) = 8n + g + 13 + floor((g + 8n - 1) / 4),      g = 34 (11-bit id), 54 (29-bit id)

for n data bytes: g + 8n bits from start-of-frame to the end of the CRC are
subject to stuffing (at worst one stuff bit per 4 bits after the first), and
13 bits are not: CRC delimiter, ACK slot + delimiter, 7-bit end of frame and
the 3-bit interframe space. Examples: SYNC (0 bytes) 55 bits, a 6-byte PDO
115 bits, an 8-byte frame 135 bits.

Per servo cycle vsgate puts on the bus: one SYNC, one RPDO1 per drive
(controlword + target position), one TPDO1 per drive (statusword + position
actual value) and, where the drive has 0x60F4, one TPDO2 (following error
actual value; counted for every drive: the worst case), sizes taken from the PDO mapping in
:mod:`drivers.cia402_objects`. The heartbeats (every drive and the gateway,
1 byte each per heartbeat period) are added as background load. SDO and EMCY
traffic is sporadic and not part of the budget; the margin below 100 % is
there for it (``profile.streaming.max_bus_load``, 70 % by default).
"""
from __future__ import annotations

from dataclasses import dataclass

from drivers.cia402_objects import RPDO1_MAPPING, TPDO1_MAPPING, TPDO2_MAPPING, Heartbeat, Sync, pdo_bytes
from vsgate.errors import SafetyError
from vsgate.profile import Profile

#: bits from start of frame to end of CRC that are subject to stuffing, without data
STUFFED_OVERHEAD_STANDARD = 34
STUFFED_OVERHEAD_EXTENDED = 54
#: CRC delimiter (1) + ACK (2) + EOF (7) + interframe space (3)
UNSTUFFED_TRAILER = 13


def worst_case_frame_bits(data_bytes: int, extended_id: bool = False) -> int:
    """Worst-case length in bit times of one CAN 2.0 data frame with ``data_bytes`` (0..8) bytes,
    including stuff bits and the interframe space."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 data bytes, got {data_bytes}")
    g = STUFFED_OVERHEAD_EXTENDED if extended_id else STUFFED_OVERHEAD_STANDARD
    return 8 * data_bytes + g + UNSTUFFED_TRAILER + (g + 8 * data_bytes - 1) // 4


@dataclass(frozen=True)
class FrameBudget:
    """One kind of frame in the budget: how many per cycle (or per heartbeat period) and its worst-case size."""

    name: str
    data_bytes: int
    count: int
    bits_each: int

    @property
    def bits(self) -> int:
        return self.count * self.bits_each


@dataclass(frozen=True)
class BusLoad:
    """Worst-case bus load of streaming at ``period`` s on a bus of ``bitrate`` bit/s.

    ``cyclic_load`` is the fraction of bus time the per-cycle frames take
    (bits per cycle / (bitrate · period)); ``background_load`` the heartbeats;
    ``load`` their sum, the number compared against the limit.
    """

    period: float
    bitrate: int
    n_drives: int
    cyclic_frames: tuple[FrameBudget, ...]
    background_frames: tuple[FrameBudget, ...]
    heartbeat_period: float

    @property
    def bits_per_cycle(self) -> int:
        return sum(f.bits for f in self.cyclic_frames)

    @property
    def cyclic_load(self) -> float:
        return self.bits_per_cycle / (self.bitrate * self.period)

    @property
    def background_load(self) -> float:
        return sum(f.bits for f in self.background_frames) / (self.bitrate * self.heartbeat_period)

    @property
    def load(self) -> float:
        return self.cyclic_load + self.background_load

    def describe(self) -> str:
        parts = " + ".join(f"{f.count}×{f.name} {f.bits_each} bit" for f in self.cyclic_frames)
        return (f"{self.bits_per_cycle} bit per {self.period * 1e3:g} ms cycle ({parts}) at "
                f"{self.bitrate / 1e6:g} Mbit/s = {self.cyclic_load:.1%} cyclic + "
                f"{self.background_load:.1%} heartbeats = {self.load:.1%}")


def csp_bus_load(n_drives: int, period: float, bitrate: int, heartbeat_period: float) -> BusLoad:
    """Worst-case load of CSP streaming to ``n_drives`` drives every ``period`` s (11-bit ids)."""
    if period <= 0 or bitrate <= 0 or heartbeat_period <= 0:
        raise ValueError("period, bitrate and heartbeat_period must be > 0")
    rpdo_bytes = pdo_bytes(RPDO1_MAPPING)
    tpdo_bytes = pdo_bytes(TPDO1_MAPPING)
    tpdo2_bytes = pdo_bytes(TPDO2_MAPPING)
    cyclic = (
        FrameBudget("SYNC", Sync.DATA_BYTES, 1, worst_case_frame_bits(Sync.DATA_BYTES)),
        FrameBudget("RPDO1", rpdo_bytes, n_drives, worst_case_frame_bits(rpdo_bytes)),
        FrameBudget("TPDO1", tpdo_bytes, n_drives, worst_case_frame_bits(tpdo_bytes)),
        FrameBudget("TPDO2", tpdo2_bytes, n_drives, worst_case_frame_bits(tpdo2_bytes)),
    )
    background = (
        FrameBudget("heartbeat", Heartbeat.DATA_BYTES, n_drives + 1, worst_case_frame_bits(Heartbeat.DATA_BYTES)),
    )
    return BusLoad(period=period, bitrate=bitrate, n_drives=n_drives, cyclic_frames=cyclic,
                   background_frames=background, heartbeat_period=heartbeat_period)


def profile_bus_load(profile: Profile, period: float | None = None) -> BusLoad:
    """Bus load of streaming ``profile``'s drives at ``period`` (default: the profile's servo period)."""
    return csp_bus_load(
        n_drives=len(profile.drives),
        period=profile.servo_period if period is None else period,
        bitrate=profile.bus.bitrate,
        heartbeat_period=profile.streaming.heartbeat_period,
    )


def check_bus_load(profile: Profile, period: float | None = None) -> BusLoad:
    """Return the bus load, or raise :class:`SafetyError` (with the computed load) if it exceeds
    ``profile.streaming.max_bus_load``."""
    load = profile_bus_load(profile, period)
    limit = profile.streaming.max_bus_load
    if load.load > limit:
        min_period = load.bits_per_cycle / (load.bitrate * (limit - load.background_load)) \
            if limit > load.background_load else float("inf")
        raise SafetyError(
            f"servo period {load.period * 1e3:g} ms refused: worst-case bus load {load.load:.1%} exceeds "
            f"the limit {limit:.0%} (streaming.max_bus_load): {load.describe()}; "
            f"the shortest period within the limit is {min_period * 1e3:.3f} ms"
        )
    return load
