"""A motion checked and turned into ready-to-send RPDO1 payloads, before the servo loop takes it.

Everything here runs in the caller's thread, before the motion is handed to the loop: shape and
period (the profile's servo period, which is what 0x60C2 holds), rad -> counts once
(:meth:`vsgate.profile.DriveMapping.to_counts`), position and velocity limits on the counts as
they will be sent (:mod:`vsgate.streaming.checks`), the worst-case bus load, and the first setpoint
against where the loop holds the drives. Any failure raises before a frame is sent.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.cia402_objects import RPDO1_STRUCT, Controlword, TargetPosition
from vsgate.errors import SafetyError
from vsgate.planner.samples import SampledTrajectory
from vsgate.profile import Profile
from vsgate.streaming.busload import BusLoad, check_bus_load
from vsgate.streaming.checks import as_trajectory, check_limits, check_shape, check_start, to_counts

#: RPDO1 payload as a numpy record: controlword (u16), target position (i32), little endian, 6 bytes
RPDO1_DTYPE = np.dtype([("controlword", "<u2"), ("target", "<i4")])
assert RPDO1_DTYPE.itemsize == RPDO1_STRUCT.size


@dataclass(frozen=True)
class PreparedMotion:
    """A checked trajectory and its RPDO1 payloads.

    ``payloads`` holds, for sample k and joint j, the 6-byte RPDO1 payload (controlword 0x000F, target
    counts) at offset (k · dof + j) · 6: one contiguous buffer, not one Python object per frame, so
    long trajectories stay small. ``counts`` (n_samples, dof) are the 0x607A targets.
    """

    trajectory: SampledTrajectory
    counts: np.ndarray
    payloads: bytes
    bus_load: BusLoad

    @property
    def n_samples(self) -> int:
        return int(self.counts.shape[0])


def build_payloads(counts: np.ndarray) -> bytes:
    """RPDO1 payloads (controlword enable operation 0x000F, target position) for every sample and drive."""
    if counts.size and (counts.min() < TargetPosition.MIN or counts.max() > TargetPosition.MAX):
        raise SafetyError("trajectory refused: a target position does not fit 0x607A (INTEGER32 counts)")
    rec = np.empty(counts.shape, dtype=RPDO1_DTYPE)
    rec["controlword"] = Controlword.ENABLE_OPERATION
    rec["target"] = counts
    return rec.tobytes()


def check_motion(trajectory: SampledTrajectory, profile: Profile) -> tuple[SampledTrajectory, np.ndarray, BusLoad]:
    """The checks that need no drive: shape, period, limits on the counts as sent, bus load."""
    traj = as_trajectory(trajectory)
    check_shape(traj, profile)
    counts = to_counts(traj, profile)
    check_limits(traj, counts, profile)
    return traj, counts, check_bus_load(profile, traj.period)


def prepare_motion(trajectory: SampledTrajectory, profile: Profile, held_counts: np.ndarray) -> PreparedMotion:
    """Check ``trajectory`` and build its payloads; its first setpoint must be within the start tolerance
    (and one cycle at the velocity limit) of ``held_counts``, the targets the drives hold when it starts."""
    traj, counts, load = check_motion(trajectory, profile)
    check_start(traj, counts, np.asarray(held_counts, dtype=np.int64), profile)
    return PreparedMotion(traj, counts, build_payloads(counts), load)


def splice_motion(base: PreparedMotion, after: int, tail: SampledTrajectory, profile: Profile) -> PreparedMotion:
    """``base`` up to and including sample ``after``, then ``tail`` (its sample 0 one period after sample
    ``after``): the tail checked like any motion, its first setpoint against sample ``after`` as held."""
    if not 0 <= after < base.n_samples:
        raise SafetyError(f"re-timed motion refused: sample {after} is not in the running motion "
                          f"({base.n_samples} samples)")
    head = base.trajectory.window(0, after + 1)
    # checked from sample ``after`` on, so the first step of the tail is a step like any other (≤ one cycle at
    # the velocity limit); sample ``after`` itself is what the drives hold when the tail starts
    part = prepare_motion(_joined(head.window(after, after + 1), tail), profile, base.counts[after])
    size = base.counts.shape[1] * RPDO1_STRUCT.size
    return PreparedMotion(_joined(head, part.trajectory.window(1, part.n_samples)),
                          np.vstack([base.counts[:after + 1], part.counts[1:]]),
                          base.payloads[:(after + 1) * size] + part.payloads[size:], base.bus_load)


def _joined(a: SampledTrajectory, b: SampledTrajectory) -> SampledTrajectory:
    """b's samples right after a's (each array kept where both have it)."""
    arrays = {}
    for name in ("q", "qd", "qdd", "tau", "s", "sd", "sdd"):
        x, y = getattr(a, name), getattr(b, name)
        arrays[name] = None if x is None or y is None else np.concatenate([x, y], axis=0)
    return SampledTrajectory(period=a.period, **arrays)
