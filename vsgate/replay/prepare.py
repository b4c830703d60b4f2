"""A replay before the bus is touched: read, crop, re-time and check the setpoints (:func:`prepare`).

1. The file is read (:func:`vsgate.recording.reader.load_setpoints`): a recording (``.log`` + ``.json``
   sidecar, checked against the profile: joint count, node ids, counts mapping, servo period, frame
   order, truncation, checksum) or a ``vsgate plan --out`` file (``.npz``/``.csv``).
2. ``--from``/``--to`` (s) crop it to the samples inside the window (:func:`crop`).
3. ``--rate R`` re-times it along the same path (:func:`retime`): q_R(t) = q(R·t), evaluated on a cubic
   spline through the samples (clamped to zero velocity at ends that are at rest), resampled at the servo
   period; the duration becomes ceil(T / (R·period))·period (the effective rate is reported).
4. Checks on the setpoints as they will be sent (all in :mod:`vsgate.streaming.checks`): position limits,
   finite-difference velocity limits, and the finite-difference acceleration limits with the arm at rest
   before the first and after the last sample (so a window that starts or ends in motion, or a rate that
   is too fast, is refused); the worst-case bus load; faster than recorded (``--rate`` > 1), the joint
   torques too.
5. ``--override F`` (0.01..1): the motion (and the return move) played at F × its speed along a time-warp
   (:mod:`vsgate.replay.override`), checked like the rest; the peaks printed are the warped ones.
6. Loops: the end of the motion must be within an acceleration-limited jump of its start
   (:func:`seam_limit`), or ``--return-move`` plans a time-optimal return move with ``vsgate.plan``
   (joint path end -> start) that is streamed between loops.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from vsgate.errors import RequestError, SafetyError
from vsgate.planner.samples import SampledTrajectory
from vsgate.profile import Profile
from vsgate.recording.reader import Setpoints, load_setpoints
from vsgate.replay.options import ReplayOptions
from vsgate.replay.override import Recorded, Warp, warp_start
from vsgate.streaming.busload import BusLoad, check_bus_load
from vsgate.streaming.checks import (ACCELERATION_TOLERANCE, check_acceleration, check_limits, check_shape,
                                     check_torque, rest_padded_differences, rounding_acceleration, sent_positions,
                                     to_counts)

#: below this speed (rad/s) an end of the motion counts as at rest for the spline's end condition
REST_SPEED = 1e-6


def crop(traj: SampledTrajectory, t_from: float | None, t_to: float | None) -> tuple[SampledTrajectory, int]:
    """Samples with t_from <= k·period <= t_to; returns (trajectory, index of its first sample)."""
    p, n = traj.period, traj.n_samples
    duration = (n - 1) * p
    if t_from is None and t_to is None:
        return traj, 0
    a = 0.0 if t_from is None else t_from
    b = duration if t_to is None else t_to
    if a > duration + 1e-9:
        raise RequestError(f"--from {a} s is after the end of the motion ({duration:.4f} s)")
    if t_to is not None and b > duration + 1e-9:
        raise RequestError(f"--to {b} s is after the end of the motion ({duration:.4f} s)")
    k0 = int(math.ceil(a / p - 1e-9))
    k1 = min(n - 1, int(math.floor(b / p + 1e-9)))
    if k1 - k0 < 1:
        raise RequestError(f"window --from {a} --to {b} s holds fewer than 2 samples at {p * 1e3:g} ms")
    return SampledTrajectory(q=traj.q[k0:k1 + 1].copy(), period=p), k0


def retime(traj: SampledTrajectory, rate: float) -> tuple[SampledTrajectory, float]:
    """The same path at ``rate`` × speed: q_R(t) = q(R_eff·t), R_eff = T / (ceil(T / (R·p))·p) <= R.
    Rate 1 returns the samples unchanged. Returns (trajectory, R_eff)."""
    if rate == 1.0 or traj.n_samples < 2:
        return traj, 1.0
    p, n = traj.period, traj.n_samples
    duration = (n - 1) * p
    m = max(1, int(math.ceil(duration / (rate * p) - 1e-9)))
    eff = duration / (m * p)
    t = np.arange(n) * p
    q = traj.q
    v0 = (q[1] - q[0]) / p
    v1 = (q[-1] - q[-2]) / p
    start = (1, np.zeros(q.shape[1])) if np.all(np.abs(v0) < REST_SPEED) else "not-a-knot"
    end = (1, np.zeros(q.shape[1])) if np.all(np.abs(v1) < REST_SPEED) else "not-a-knot"
    try:
        spline = CubicSpline(t, q, axis=0, bc_type=(start, end))
    except ValueError:  # too few samples for the end conditions
        spline = CubicSpline(t, q, axis=0)
    tau = np.minimum(np.arange(m + 1) * p * eff, duration)
    q_new = spline(tau)
    q_new[0], q_new[-1] = q[0], q[-1]
    return SampledTrajectory(q=q_new, period=p), eff


def check_replayable(traj: SampledTrajectory, profile: Profile) -> tuple[BusLoad, np.ndarray, np.ndarray]:
    """The servo loop's checks (shape, period, position and velocity limits in counts, bus load) plus the
    acceleration check. Returns (bus load, peak |velocity|, peak |acceleration|) per joint."""
    check_shape(traj, profile)
    counts = to_counts(traj, profile)
    check_limits(traj, counts, profile)
    peak_acc = check_acceleration(traj, profile)
    load = check_bus_load(profile, traj.period)
    v, _ = rest_padded_differences(sent_positions(traj, profile), traj.period)
    return load, np.abs(v).max(axis=0), peak_acc


def loop_gap(traj: SampledTrajectory, profile: Profile) -> np.ndarray:
    """Per joint |end - start| of the setpoints as sent (rad)."""
    q = sent_positions(SampledTrajectory(q=traj.q[[0, -1]], period=traj.period), profile)
    return np.abs(q[1] - q[0])


def seam_limit(profile: Profile, period: float) -> np.ndarray:
    """Largest per-joint jump (rad) between the end of one loop and the start of the next that stays within
    the acceleration limit: from rest, one step d and back to rest is a finite-difference acceleration of
    d / period² (plus count rounding). Tighter than the servo loop's start tolerance, which bounds a jump
    by the velocity limit only."""
    return (profile.acceleration_limits * (1.0 + ACCELERATION_TOLERANCE) + rounding_acceleration(profile, period)) \
        * period ** 2


def loop_closes(gap: np.ndarray, profile: Profile, period: float) -> bool:
    """Loops can follow each other directly: every joint's end-to-start jump is within :func:`seam_limit`."""
    return bool(np.all(gap <= seam_limit(profile, period)))


def plan_return_move(profile_arg: str, profile: Profile, end: np.ndarray, start: np.ndarray) -> SampledTrajectory:
    """Time-optimal rest-to-rest move end -> start along a straight joint path, planned by VS."""
    import vsgate

    request = {"profile": profile_arg, "servo_period": profile.servo_period, "label": "replay return move",
               "path": {"kind": "joint", "waypoints": [end.tolist(), start.tolist()]}}
    return vsgate.plan(request).samples


@dataclass
class ReplayPlan:
    """Everything decided before the bus is touched. Times in s, velocities rad/s, accelerations rad/s²."""

    profile: Profile
    setpoints: Setpoints
    trajectory: SampledTrajectory
    first_sample: int
    rate: float
    loops: int | None
    return_move: SampledTrajectory | None
    gap: np.ndarray
    bus_load: BusLoad
    peak_velocity: np.ndarray
    peak_acceleration: np.ndarray
    #: the speed override at start, and the motion and return move as played at it (None at 1)
    override: float = 1.0
    warped: Warp | None = None
    warped_return: Warp | None = None

    @property
    def loop_duration(self) -> float:
        return self.warped.trajectory().duration if self.warped is not None else self.trajectory.duration

    def total_duration(self) -> float | None:
        """s, every loop and return move; None for a replay forever."""
        if self.loops is None:
            return None
        back = (self.warped_return.trajectory().duration if self.warped_return is not None
                else self.return_move.duration if self.return_move is not None else 0.0)
        return self.loops * self.loop_duration + (self.loops - 1) * back


def prepare(options: ReplayOptions, profile: Profile) -> ReplayPlan:
    """Read, crop, re-time and check; raises before anything touches the bus."""
    setpoints = load_setpoints(options.file, profile)
    traj, k0 = crop(setpoints.trajectory, options.t_from, options.t_to)
    traj, eff = retime(traj, options.rate)
    try:
        load, peak_v, peak_a = check_replayable(traj, profile)
        if options.rate != 1.0:  # re-timed: the recorded torques no longer apply, check the new ones
            check_torque(traj, profile)
    except SafetyError as exc:
        if options.rate == 1.0:
            raise
        raise SafetyError(f"{exc} (re-timed at --rate {options.rate:g}; use a lower --rate)") from None
    gap = loop_gap(traj, profile)
    back = None
    repeats = options.loops is None or options.loops > 1
    if repeats and not loop_closes(gap, profile, traj.period):
        worst = int(np.argmax(gap))
        if not options.return_move:
            per_joint = ", ".join(f"{n} {g:.4g}" for n, g in zip(profile.joint_names, gap))
            limit = seam_limit(profile, traj.period)
            raise SafetyError(f"loop refused: the motion ends {gap[worst]:.4g} rad from its start at joint {worst} "
                              f"({profile.joint_names[worst]}); jumping back would exceed its acceleration limit "
                              f"(at most {limit[worst]:.3g} rad in one {traj.period * 1e3:g} ms cycle from rest; "
                              f"per joint, rad: {per_joint}); add --return-move for a time-optimal return move "
                              f"between loops")
        q_sent = sent_positions(SampledTrajectory(q=traj.q[[0, -1]], period=traj.period), profile)
        back = plan_return_move(options.profile, profile, q_sent[1], q_sent[0])
        check_replayable(back, profile)
    plan = ReplayPlan(profile, setpoints, traj, k0, eff, options.loops, back, gap, load, peak_v, peak_a)
    return with_override(plan, options.override) if options.override != 1.0 else plan


def with_override(plan: ReplayPlan, factor: float) -> ReplayPlan:
    """``plan`` played at the speed override ``factor`` from the start: the warped motion and return move,
    checked (limits, accelerations), its peaks those of the warped motion."""
    prof = plan.profile
    warped = warp_start(Recorded(plan.trajectory, prof.acceleration_limits), factor)
    try:
        load, peak_v, peak_a = check_replayable(warped.trajectory(), prof)
        back = None
        if plan.return_move is not None:
            back = warp_start(Recorded(plan.return_move, prof.acceleration_limits), factor)
            check_replayable(back.trajectory(), prof)
    except SafetyError as exc:
        raise SafetyError(f"{exc} (played at --override {factor:g})") from None
    return dataclasses.replace(plan, bus_load=load, peak_velocity=peak_v, peak_acceleration=peak_a,
                               override=factor, warped=warped, warped_return=back)
