"""COPP (copp-py, the Rust TOPP2-RA / TOPP3-LP solvers) on the planner benchmark's problems.

The same path object (q, q', q'', q''' on the grid) and limits as vsgate: joint velocity, acceleration and
torque (inverse dynamics = Pinocchio RNEA through COPP's Python callback), plus joint jerk for TOPP3. Compute
time = from the problem to the grid profile with dynamics included: building COPP's robot and constraint
buffer (where the torque rows call the dynamics) and the solve; for TOPP3 also its TOPP2 linearization.
Durations come from COPP's own ``s_to_t_topp2`` / ``s_to_t_topp3``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np


def available() -> bool:
    try:
        import copp_py  # noqa: F401
    except ImportError:
        return False
    return True


def version() -> str:
    from importlib.metadata import PackageNotFoundError, version as v

    try:
        return v("copp-py")
    except PackageNotFoundError:
        return "not installed"


@dataclass
class CoppRun:
    """One COPP solve: duration (s) of its grid profile and the compute time (s)."""

    duration: float
    compute_time: float
    second_order_duration: float = float("nan")  # TOPP3 runs: the TOPP2 profile it linearized at


def _robot(built, s: np.ndarray, jerk: np.ndarray | None):
    import copp_py as copp
    import pinocchio as pin

    model = built.profile.model
    data = model.createData()
    path, prof = built.path, built.profile
    robot = copp.Robot(prof.dof, inverse_dynamics=lambda q, dq, ddq: pin.rnea(model, data, q, dq, ddq))
    robot.append_s(s)
    robot.set_q(path(s, 0), path(s, 1), path(s, 2), 0, dddq=path(s, 3) if jerk is not None else None)
    v, a, tau = prof.velocity_limits, prof.acceleration_limits, prof.torque_limits
    robot.add_velocity_limits(v, -v, start_idx_s=0)
    robot.add_acceleration_limits(a, -a, start_idx_s=0)
    robot.add_torque_limits(tau, -tau, start_idx_s=0)
    if jerk is not None:
        robot.add_jerk_limits(jerk, -jerk, start_idx_s=0)
    return robot


def topp2(built, n: int) -> CoppRun:
    """COPP TOPP2-RA on N segments (N + 1 stations)."""
    import copp_py as copp

    s = np.linspace(*built.path.path_interval, n + 1)
    t0 = time.perf_counter()
    robot = _robot(built, s, None)
    problem = copp.solver.topp2_ra.Problem(robot.constraints, idx_s_interval=(0, n), a_boundary=(0.0, 0.0))
    a = copp.solver.topp2_ra.solve(problem)
    elapsed = time.perf_counter() - t0
    return CoppRun(copp.interpolation.s_to_t_topp2(s, a)[0], elapsed)


def topp3_lp(built, n: int, jerk: np.ndarray) -> CoppRun:
    """COPP TOPP3-LP on N segments, linearized at its own TOPP2-RA profile (its documented use)."""
    import copp_py as copp

    s = np.linspace(*built.path.path_interval, n + 1)
    t0 = time.perf_counter()
    robot = _robot(built, s, jerk)
    a2 = copp.solver.topp2_ra.solve(copp.solver.topp2_ra.Problem(robot.constraints, idx_s_interval=(0, n),
                                                                  a_boundary=(0.0, 0.0)))
    problem = copp.solver.topp3_lp.Problem(robot.constraints, a2, idx_s_start=0, a_boundary=(0.0, 0.0),
                                           b_boundary=(0.0, 0.0), num_stationary_max=1)
    profile = copp.solver.topp3_lp.solve(problem)
    elapsed = time.perf_counter() - t0
    return CoppRun(copp.interpolation.s_to_t_topp3(s, profile)[0], elapsed, copp.interpolation.s_to_t_topp2(s, a2)[0])
