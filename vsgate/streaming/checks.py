"""Checks a sampled trajectory must pass before its first frame is sent: all of them, the servo loop's
(shape, position and velocity limits, start position) and those only replay applies (finite-difference
acceleration and joint torque of setpoints that were re-timed or cropped); the bus load is
:mod:`vsgate.streaming.busload`.

All in SI units (rad, rad/s, s) on the setpoints as they will be sent: the
trajectory is converted to drive counts first, and the checks look at those
counts converted back (so rounding to counts cannot sneak a setpoint past a
limit). Every refusal is a :class:`vsgate.errors.SafetyError` naming the
sample index, its time, the joint, the value and the limit.
"""
from __future__ import annotations

import numpy as np

from vsgate.errors import RequestError, SafetyError
from vsgate.planner.samples import SampledTrajectory
from vsgate.profile import VELOCITY_TOLERANCE, Profile

#: counts of rounding allowed on top of a step at the velocity limit (rad -> counts rounds to nearest)
ROUNDING_COUNTS = 1
#: relative slack on acceleration and torque limits for finite differences of the setpoints
ACCELERATION_TOLERANCE = 1e-3


def max_step_counts(profile: Profile, period: float) -> np.ndarray:
    """Largest admissible setpoint change per cycle, per joint, in counts:
    velocity limit × (1 + VELOCITY_TOLERANCE) × |counts/rad| × period + ROUNDING_COUNTS."""
    return profile.velocity_limits * (1.0 + VELOCITY_TOLERANCE) * np.abs(profile.counts_per_rad) * period + ROUNDING_COUNTS


def as_trajectory(obj: SampledTrajectory) -> SampledTrajectory:
    """The trajectory with float arrays; anything but a :class:`SampledTrajectory` is a RequestError."""
    if not isinstance(obj, SampledTrajectory):
        raise RequestError(f"trajectory: expected a SampledTrajectory, got {type(obj).__name__}")
    arrays = {k: None if getattr(obj, k) is None else np.asarray(getattr(obj, k), dtype=float)
              for k in ("qd", "qdd", "tau", "s", "sd", "sdd")}  # s, ṡ: where a re-timing starts from
    return SampledTrajectory(q=np.asarray(obj.q, dtype=float), period=float(obj.period), **arrays)


def _fail(traj: SampledTrajectory, profile: Profile, k: int, j: int, what: str) -> SafetyError:
    return SafetyError(f"trajectory refused: sample {k} (t = {k * traj.period:.4f} s), joint {j} "
                       f"({profile.joint_names[j]}): {what}")


def check_shape(traj: SampledTrajectory, profile: Profile) -> None:
    """q of shape (n >= 1, dof), finite; the period the drives are configured for (0x60C2)."""
    q = traj.q
    if q.ndim != 2 or q.shape[1] != profile.dof or q.shape[0] < 1:
        raise SafetyError(f"trajectory refused: q must have shape (n_samples >= 1, {profile.dof}), got {q.shape}")
    if not np.isfinite(traj.period) or traj.period <= 0:
        raise SafetyError(f"trajectory refused: period {traj.period!r} s must be a positive number")
    if not np.isclose(traj.period, profile.servo_period, rtol=1e-9, atol=1e-12):
        raise SafetyError(f"trajectory refused: sampled every {traj.period * 1e3:g} ms but the drives are configured "
                          f"for the profile's servo period {profile.servo_period * 1e3:g} ms (0x60C2); resample it")
    bad = np.argwhere(~np.isfinite(q))
    if bad.size:
        k, j = bad[0]
        raise _fail(traj, profile, int(k), int(j), f"position {q[k, j]!r} is not a finite number")
    if traj.qd is not None and traj.qd.shape != q.shape:
        raise SafetyError(f"trajectory refused: qd has shape {traj.qd.shape}, q has {q.shape}")


def to_counts(traj: SampledTrajectory, profile: Profile) -> np.ndarray:
    """Setpoints in drive counts, (n_samples, dof) int64, column j by ``profile.drives[j]``."""
    return np.stack([d.to_counts(traj.q[:, j]) for j, d in enumerate(profile.drives)], axis=1)


def counts_to_rad(counts: np.ndarray, profile: Profile) -> np.ndarray:
    """Drive counts (n, dof) back to rad, column j by ``profile.drives[j]``."""
    return np.stack([d.to_rad(counts[:, j]) for j, d in enumerate(profile.drives)], axis=1)


def count_limits(profile: Profile) -> np.ndarray:
    """(dof, 2) min/max counts per joint: the values written to 0x607D."""
    out = np.empty((profile.dof, 2), dtype=np.int64)
    for j, d in enumerate(profile.drives):
        a, b = d.to_counts(profile.position_limits[j])
        out[j] = min(a, b), max(a, b)
    return out


def check_limits(traj: SampledTrajectory, counts: np.ndarray, profile: Profile) -> None:
    """Every setpoint within the position limits (in counts, as 0x607D) and every step between consecutive
    setpoints within :func:`max_step_counts` (the velocity limit × (1 + tolerance) over one period, plus one count
    of rounding); ``qd`` too if given (against the limit × (1 + tolerance))."""
    lim = count_limits(profile)
    low = counts < lim[:, 0]
    high = counts > lim[:, 1]
    if low.any() or high.any():
        k, j = np.argwhere(low | high)[0]
        lo, hi = profile.position_limits[j]
        raise _fail(traj, profile, int(k), int(j),
                    f"position {traj.q[k, j]:.6g} rad outside the limits [{lo:g}, {hi:g}] rad")
    vmax = profile.velocity_limits * (1.0 + VELOCITY_TOLERANCE)
    if counts.shape[0] > 1:
        over = np.abs(np.diff(counts, axis=0)) > max_step_counts(profile, traj.period)
        if over.any():
            v = np.diff(counts_to_rad(counts, profile), axis=0) / traj.period
            k, j = np.argwhere(over)[0]
            raise _fail(traj, profile, int(k) + 1, int(j),
                        f"velocity {v[k, j]:.6g} rad/s (from sample {k} to {k + 1}) exceeds the limit "
                        f"{profile.velocity_limits[j]:g} rad/s")
    if traj.qd is not None:
        over = np.abs(traj.qd) > vmax
        if over.any():
            k, j = np.argwhere(over)[0]
            raise _fail(traj, profile, int(k), int(j),
                        f"velocity qd {traj.qd[k, j]:.6g} rad/s exceeds the limit {profile.velocity_limits[j]:g} rad/s")


def check_start(traj: SampledTrajectory, counts: np.ndarray, actual_counts: np.ndarray, profile: Profile) -> None:
    """The first setpoint close to the drives' actual positions: within ``streaming.start_tolerance`` and
    no farther than one sample at the velocity limit (the first step is a step like any other). The refusal
    lists every joint with its distance (rad) and marks the ones too far."""
    q0 = counts_to_rad(counts[:1], profile)[0]
    actual = np.array([d.to_rad(actual_counts[j]) for j, d in enumerate(profile.drives)])
    dist = np.abs(q0 - actual)
    tol = profile.streaming.start_tolerance
    step = profile.velocity_limits * traj.period * (1.0 + VELOCITY_TOLERANCE)
    steps = np.abs(counts[0].astype(np.int64) - np.asarray(actual_counts, dtype=np.int64))
    too_far = (dist > tol) | (steps > max_step_counts(profile, traj.period))
    if not too_far.any():
        return
    limit = np.minimum(tol, step)
    parts = [f"joint {j} ({name}): {dist[j]:.6g} rad" + (f" TOO FAR (limit {limit[j]:.4g} rad)" if too_far[j] else "")
             for j, name in enumerate(profile.joint_names)]
    raise SafetyError(f"trajectory refused: sample 0 (t = 0.0000 s): the first setpoint is not where the arm stands "
                      f"(limit per joint: streaming.start_tolerance = {tol:g} rad, and at most one cycle at the "
                      f"velocity limit, {traj.period * 1e3:g} ms × limit); distance per joint from the actual "
                      f"position: " + "; ".join(parts) + ". Move the arm to the start of the motion")


# --------------------------------------------------------------------------- replay's checks: acceleration, torque

def sent_positions(traj: SampledTrajectory, profile: Profile) -> np.ndarray:
    """The setpoints as the drives will get them (rad, after rounding to counts)."""
    return counts_to_rad(to_counts(traj, profile), profile)


def rest_padded_differences(q: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """Finite-difference velocity (n+1, dof) in rad/s and acceleration (n, dof) in rad/s² with the arm at
    rest before the first and after the last sample (what the drives do: they hold before and after)."""
    padded = np.concatenate([q[:1], q, q[-1:]], axis=0)
    v = np.diff(padded, axis=0) / period
    a = np.diff(v, axis=0) / period
    return v, a


def rounding_acceleration(profile: Profile, period: float) -> np.ndarray:
    """Finite-difference acceleration (rad/s², per joint) that rounding to counts alone can cause: ±1 count
    on each of two steps, over period²."""
    return np.array([2.0 / abs(d.counts_per_rad) for d in profile.drives]) / period ** 2


def check_acceleration(traj: SampledTrajectory, profile: Profile) -> np.ndarray:
    """Refuse a finite-difference acceleration (rest-padded, of the setpoints as sent) above the limit
    × (1 + ACCELERATION_TOLERANCE) + count rounding. Returns the peak |acceleration| per joint (rad/s²)."""
    _, a = rest_padded_differences(sent_positions(traj, profile), traj.period)
    amax = profile.acceleration_limits * (1.0 + ACCELERATION_TOLERANCE) + rounding_acceleration(profile, traj.period)
    over = np.abs(a) > amax
    if over.any():
        k, j = (int(x) for x in np.argwhere(over)[0])
        last = traj.n_samples - 1
        where = ("the first sample, starting from rest" if k == 0 else
                 "the last sample, stopping there" if k == last else f"sample {k}")
        hint = "; the window or the recording does not start/end at rest" if k in (0, last) else ""
        raise _fail(traj, profile, k, j, f"acceleration {a[k, j]:.6g} rad/s² at {where} exceeds the limit "
                                         f"{profile.acceleration_limits[j]:g} rad/s²{hint}")
    return np.abs(a).max(axis=0)


def joint_torques(traj: SampledTrajectory, profile: Profile) -> np.ndarray:
    """Worst-case joint torque magnitudes (n, dof) in N·m of the setpoints as sent: rigid-body inverse
    dynamics (Pinocchio) on finite-difference velocity (central) and acceleration (rest-padded), plus the
    profile's Coulomb and viscous friction at their worst sign."""
    from vsgate.planner.constraint.dynamics import InverseDynamics

    q = sent_positions(traj, profile)
    v, a = rest_padded_differences(q, traj.period)
    qd = 0.5 * (v[:-1] + v[1:])
    tau = InverseDynamics(profile.model)(q, qd, a)
    return np.abs(tau) + profile.coulomb_friction * (np.abs(qd) > 0) + profile.viscous_friction * np.abs(qd)


def check_torque(traj: SampledTrajectory, profile: Profile) -> np.ndarray:
    """Refuse a sample whose torque (:func:`joint_torques`) exceeds a joint's limit × (1 + tolerance);
    returns the peak per joint (N·m). Needed when re-timing faster than recorded: slowing down a feasible
    motion never raises torque above max(original, gravity), speeding it up can."""
    tau = joint_torques(traj, profile)
    over = tau > profile.torque_limits * (1.0 + ACCELERATION_TOLERANCE)
    if over.any():
        k, j = (int(x) for x in np.argwhere(over)[0])
        raise _fail(traj, profile, k, j, f"torque {tau[k, j]:.6g} N·m exceeds the limit "
                                         f"{profile.torque_limits[j]:g} N·m")
    return tau.max(axis=0)
