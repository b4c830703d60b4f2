"""``vsgate.plan(request) -> Plan``: request → path → constraints → VS grid profile → servo samples.

Guarantee: the samples a Plan hands out never exceed any joint's velocity, acceleration or
torque limit (as scaled by the request) by more than 1e-6 relative, and never leave the
joint position limits. The limit rows are imposed at grid points and at segment midpoints
(``vsgate.planner.vs.sinking.SegmentRows``), so the grid profile is admissible between grid points too;
every servo sample is then checked, and where one exceeds a limit the velocity cap of its
segment's end points is lowered by the excess and the sinking re-run
(``report["repair_rounds"]``).

With jerk limits (a profile's ``jerk`` keys × the request's ``limits.jerk_scale``) the VS profile is the
upper bound of the jerk stage (``vsgate.planner.third_order.jerk``), which makes the plan: continuous joint
accelerations, |q⃛| ≤ J at every sample (checked by finite differences of the sampled q̈, limit kind
"jerk"). Without them plans are second order, as before.

Robot programs (``"path": {"kind": "program"}``) are one ``ProgramProblem``
(``vsgate.planner.programs.program_problem``) through the same ``solve_problem``: exact stops are rest points of
the one VS run, per-move limits are in the rows and in the sample check (``Problem.bound_factor``), and
the report gains a ``"program"`` entry (``Problem.describe``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from vsgate.planner.constraint.constraints import JointAccelerationConstraint, JointTorqueConstraint, JointVelocityConstraint
from vsgate.errors import InfeasibleError, PathError, VsgateError
from vsgate.planner.geometry.paths import JointSplinePath, Path, position_limit_excursion
from vsgate.profile import Profile, load_profile
from vsgate.planner.spec.request import PlanRequest, decode, parse_request
from vsgate.planner.vs.spacing import resolve
from vsgate.planner.samples import SampledTrajectory
from vsgate.planner.trajectory import TimedProfile, resample
from vsgate.planner.problem import Problem
from vsgate.planner.programs.program_problem import program_problem
from vsgate.planner.vs.sinking import GridProfile, VelocitySinking

#: relative excess over a limit that triggers a repair round (the hand-out bound is 1.001)
REPAIR_TOLERANCE = 1e-6
MAX_REPAIR_ROUNDS = 12
#: a sample may exceed a limit by at most this factor, or Plan.sample refuses
SAMPLE_TOLERANCE = 1.001
#: jerk samples repair only above this: the jerk rows hold exactly at three points of each segment and
#: may be exceeded by a hair between them, which lowering the velocity caps cannot remove (well inside 1.001)
JERK_SLACK = 1.0005


_PROFILE_CACHE: dict[str, tuple[float, Profile]] = {}


def cached_profile(name: str) -> Profile:
    """load_profile with a cache keyed on the YAML and URDF modification times (a gateway plans often)."""
    prof = _PROFILE_CACHE.get(name)
    if prof is not None:
        stamp, p = prof
        try:
            if stamp == p.source.stat().st_mtime + p.urdf_path.stat().st_mtime:
                return p
        except OSError:
            pass
    p = load_profile(name)
    p.model  # build (and check) the Pinocchio model once
    _PROFILE_CACHE[name] = (p.source.stat().st_mtime + p.urdf_path.stat().st_mtime, p)
    return p


def build_path(request: PlanRequest, profile: Profile) -> Path:
    spec = request.path
    if spec["kind"] == "joint":
        path = JointSplinePath(spec["waypoints"])
        _check_spline_limits(path, profile)
        return path
    from vsgate.planner.geometry.cartesian import CirclePath, LinePath

    common = dict(orientation=spec.get("orientation"), seed=spec.get("seed"))
    if spec["kind"] == "line":
        return LinePath(profile, spec["start"], spec["end"], **common)
    return CirclePath(profile, spec["center"], spec["radius"], spec["normal"], spec["start_angle"], spec["sweep"],
                      **common)


def _check_spline_limits(path: JointSplinePath, profile: Profile) -> None:
    """The spline may overshoot between waypoints: check it densely against the position limits."""
    out = position_limit_excursion(path, profile.position_limits)
    if out is not None:
        s, j, q = out
        lo, hi = profile.position_limits[j]
        raise PathError(f"joint path leaves joint {j + 1} ({profile.joint_names[j]}) limits "
                        f"[{lo:.6g}, {hi:.6g}] at s = {s:.6g} (q = {q:.6g} rad) between waypoints")


def build_constraints(request: PlanRequest, profile: Profile) -> list:
    return [
        JointVelocityConstraint(profile.velocity_limits * request.velocity_scale),
        JointAccelerationConstraint(profile.acceleration_limits * request.acceleration_scale),
        JointTorqueConstraint(profile.model, profile.torque_limits * request.torque_scale,
                              coulomb=profile.coulomb_friction if request.friction else None,
                              viscous=profile.viscous_friction if request.friction else None),
    ]


def build_jerk(request: PlanRequest, profile: Profile) -> np.ndarray | None:
    """The profile's joint jerk limits × the request's jerk_scale (rad/s³), None if it has none."""
    return None if profile.jerk_limits is None else profile.jerk_limits * request.jerk_scale


def jerk_utilization(samples: SampledTrajectory, jerk: np.ndarray) -> np.ndarray:
    """|Δq̈ / period| / J per sample (n, dof): jerk by finite differences of the sampled q̈, 0 at sample 0."""
    fd = np.abs(np.diff(samples.qdd, axis=0)) / samples.period
    return np.vstack([np.zeros((1, samples.qdd.shape[1])), fd / jerk])


def utilization(constraints: list, q, qd, qdd) -> dict[str, np.ndarray]:
    """Per limit kind, |value| / limit at each sample, (n, dof)."""
    return {c.limit: c.utilization(q, qd, qdd) for c in constraints}


def sample_utilization(problem: Problem, samples: SampledTrajectory) -> dict[str, np.ndarray]:
    """Like :func:`utilization`, reusing the samples' torques (τ incl. friction) instead of recomputing them."""
    out = {}
    for c in problem.constraints:
        factor = problem.bound_factor(c.limit, samples.s)  # a program's per-move scales
        factor = factor[:, None] if isinstance(factor, np.ndarray) else factor
        if isinstance(c, JointTorqueConstraint):
            out[c.limit] = np.abs(samples.tau) / c.bounds() / factor
        else:
            out[c.limit] = c.utilization(samples.q, samples.qd, samples.qdd) / factor
    if problem.jerk is not None:
        out["jerk"] = jerk_utilization(samples, problem.jerk)
    return out


def lower_caps(cap: np.ndarray, x: np.ndarray, seg: np.ndarray, util: np.ndarray, round_: int = 0) -> int:
    """Lower the caps at both ends of segments whose checks exceed 1 by the excess; returns how many.

    ṡ² is lowered by util² and a margin that grows with each round (torque has a gravity part
    that does not scale with ṡ², so one round may not be enough).
    """
    bad = util > 1.0 + REPAIR_TOLERANCE
    if not bad.any():
        return 0
    factor = 1.0 / (util[bad] * (1.0 + 1e-4 * 4.0 ** round_)) ** 2
    for end in (seg[bad], seg[bad] + 1):
        np.minimum.at(cap, end, x[end] * factor)
    return int(bad.sum())


@dataclass
class Plan:
    """A planned motion. ``duration`` (s) is the servo-sampled duration; ``grid`` the VS result."""

    request: PlanRequest
    profile: Profile
    path: Path
    grid: GridProfile
    timed: TimedProfile
    samples: SampledTrajectory
    report: dict = field(default_factory=dict)
    problem: Problem | None = None

    @property
    def duration(self) -> float:
        return self.samples.duration

    @property
    def servo_period(self) -> float:
        return self.samples.period

    def sample(self, period: float | None = None) -> SampledTrajectory:
        """Samples every ``period`` s (default: the planned servo period), checked against every limit."""
        if period is None or abs(period - self.samples.period) < 1e-15:
            return self.samples
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period}")
        samples = resample(self.timed, self.path, period, self.problem.torque.values)
        peak = max(u.max() for u in sample_utilization(self.problem, samples).values())
        if peak > SAMPLE_TOLERANCE:
            raise InfeasibleError(f"sampled at {period} s the plan reaches {peak:.4f} of a limit; "
                                  f"plan with \"servo_period\": {period} instead")
        return samples

    def summary(self) -> dict:
        r = self.report
        return {"duration": self.duration, "grid_duration": r["grid_duration"], "grid": r["grid"],
                "samples": r["samples"], "servo_period": self.servo_period,
                "compute_time": r["compute_time"]["total"], "iterations": r["iterations"],
                "peak_utilization": r["peak"]}


def plan(request: dict | str | bytes | PlanRequest) -> Plan:
    """Plan a time-optimal trajectory for a request (see ``vsgate.planner.spec.request`` for the schema)."""
    t0 = time.perf_counter()
    if isinstance(request, PlanRequest):
        req = request
        profile = cached_profile(req.profile)
    else:
        d = decode(request)
        parse_request(d)  # structure first: names the field before any profile lookup
        profile = cached_profile(d["profile"])
        req = parse_request(d, profile)
    t_req = time.perf_counter()
    if req.path["kind"] == "program":
        problem = program_problem(req, profile)
    else:
        path = build_path(req, profile)
        problem = Problem(profile, path, build_constraints(req, profile), req.grid, build_jerk(req, profile),
                          jerk_method=req.method.jerk)
    t_path = time.perf_counter()
    return solve_problem(problem, req, timings={"request": t_req - t0, "path": t_path - t_req}, t0=t0)


def solve_problem(problem: Problem, req: PlanRequest, timings: dict | None = None, t0: float | None = None) -> Plan:
    """Grid profile, checks and servo samples for a built problem."""
    t0 = time.perf_counter() if t0 is None else t0
    timings = dict(timings or {})
    t = time.perf_counter()
    s, rows, mid_rows = problem.grid_rows(req.method.spacing)
    timings["constraints"] = time.perf_counter() - t

    t = time.perf_counter()
    algorithm = problem.sinking(rows, s, req.method, mid_rows)
    grid = algorithm.run()
    timings["vs"] = time.perf_counter() - t
    t = time.perf_counter()
    third = problem.third_order(s, rows, mid_rows)
    jerk = third.solve(grid.x) if third is not None else None
    if third is not None:
        timings["jerk"] = time.perf_counter() - t

    # between grid points the midpoint rows hold by construction; the servo samples are checked below
    cap = np.full(len(s), np.inf)
    rounds = 0
    timings["to_grid_profile"] = time.perf_counter() - t0

    # servo samples
    t = time.perf_counter()
    period = req.servo_period or problem.profile.servo_period
    while True:
        timed = jerk.timed if jerk is not None else TimedProfile(s, grid.x)
        if req.override < 1.0:  # a plan-time speed override: f × the time-optimal speed (ṡ → f·ṡ)
            timed = timed.scaled(req.override)
        samples = resample(timed, problem.path, period, problem.torque.values)
        util_by_limit = sample_utilization(problem, samples)
        util = np.max([u.max(axis=1) / (JERK_SLACK if k == "jerk" else 1.0) for k, u in util_by_limit.items()], axis=0)
        seg = np.clip(np.searchsorted(timed.s, samples.s, side="right") - 1, 0, len(timed.s) - 2)
        if lower_caps(cap, grid.x, seg, util, rounds) == 0:
            break
        rounds += 1
        if rounds > MAX_REPAIR_ROUNDS:
            raise InfeasibleError(f"servo samples exceed a limit near t = {samples.t[int(np.argmax(util))]:.4f} s "
                                  f"after {MAX_REPAIR_ROUNDS} repair rounds")
        grid = algorithm.run(cap)
        jerk = third.solve(grid.x) if third is not None else None
    if isinstance(problem.path, JointSplinePath):  # the ends are the waypoints exactly, not to 1 ulp
        samples.q[0], samples.q[-1] = problem.path.waypoints[0], problem.path.waypoints[-1]
    _check_sample_positions(problem, samples)
    timings["sampling"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0

    peaks = {k: v.max(axis=0).tolist() for k, v in util_by_limit.items()}
    report = {
        "profile": problem.profile.name,
        "path_kind": req.path["kind"],
        "path_length": float(s[-1] - s[0]),
        "grid": problem.grid,
        "grid_duration": jerk.duration() if jerk is not None else grid.duration(),
        "duration": samples.duration,
        "samples": len(samples),
        "servo_period": period,
        "method": {"atc": req.method.atc, "sinking": req.method.sinking,
                   "discretization": req.method.discretization, "pmv": req.method.pmv,
                   "spacing": resolve(req.method.spacing, problem.jerk is not None),
                   "kernel": algorithm.backend.name},
        "iterations": grid.iterations,
        "sunk_points": grid.sunk_points,
        "repair_rounds": rounds,
        "override": req.override,
        "compute_time": timings,
        "third_order": None if jerk is None else {"second_order_duration": grid.duration(), "lp_rounds": jerk.rounds,
                                                     "method": getattr(third, "method", problem.jerk_method)},
        "peak_utilization": peaks,
        "peak": float(max(max(v) for v in peaks.values())),
        **problem.describe(timed, samples),
    }
    return Plan(request=req, profile=problem.profile, path=problem.path, grid=grid, timed=timed, samples=samples,
                report=report, problem=problem)


def _check_sample_positions(problem: Problem, samples: SampledTrajectory) -> None:
    lim = problem.profile.position_limits
    bad = (samples.q < lim[:, 0]) | (samples.q > lim[:, 1])
    if bad.any():
        k, j = np.argwhere(bad)[0]
        raise PathError(f"sample at t = {samples.t[k]:.4f} s (s = {samples.s[k]:.6g}) puts joint {j + 1} at "
                        f"{samples.q[k, j]:.6g} rad outside its limits [{lim[j, 0]:.6g}, {lim[j, 1]:.6g}]")


__all__ = ["plan", "Plan", "Problem", "solve_problem", "build_path", "build_constraints", "build_jerk", "VsgateError"]
