"""The planner benchmarks' cases: the paper's line and circle, seeded random joint splines, and each case
built once (profile, path object, constraint objects).

Shared by ``tools/bench_planner.py`` (second order beside TOPP-RA and COPP) and
``tools/bench_third_order.py`` (jerk limits beside COPP's TOPP3-LP), so that neither imports the other.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path as FsPath

import numpy as np

if __package__ in (None, ""):  # imported from a script run by path: make the repo importable
    sys.path.insert(0, str(FsPath(__file__).resolve().parents[1]))

from vsgate.errors import VsgateError  # noqa: E402
from vsgate.planner.planning import build_constraints, build_path, cached_profile  # noqa: E402
from vsgate.planner.spec.request import PlanRequest, parse_request  # noqa: E402
from vsgate.profile import Profile  # noqa: E402

#: the paper's line (m, paper-arm base frame)
PAPER_LINE = {"kind": "line", "start": [1.4507, 0.2558, 0.4899], "end": [-0.3334, -0.9160, -0.1551]}
#: the paper's circle: centre (m), radius (m), horizontal
PAPER_CIRCLE = {"kind": "circle", "center": [0.80, 0.10, 0.36], "radius": 0.08}
GAP_N = 1000  # N of the third-order part (tools/bench_third_order.py)


@dataclass
class Case:
    """One benchmark path: a request without grid/method (those vary per run)."""

    name: str
    request: dict


@dataclass
class Built:
    """A case's path object and limits, built once and shared by VS and TOPP-RA."""

    case: Case
    profile: Profile
    path: object
    constraints: list



# ----------------------------------------------------------------------------------------------
# cases

def paper_cases() -> list[Case]:
    return [Case("paper line", {"profile": "paper-arm", "path": dict(PAPER_LINE)}),
            Case("paper circle", {"profile": "paper-arm", "path": dict(PAPER_CIRCLE)})]


def random_joint_cases(count: int, seed: int = 2026, profile_name: str = "ur10") -> list[Case]:
    """``count`` random joint splines with 3–5 waypoints, uniformly inside the position limits shrunk by
    10 % of each range; a draw whose spline leaves the limits between waypoints is redrawn (seeded, so
    the cases are the same on every run)."""
    profile = cached_profile(profile_name)
    lo, hi = profile.position_limits[:, 0], profile.position_limits[:, 1]
    margin = 0.1 * (hi - lo)
    rng = np.random.default_rng(seed)
    cases = []
    while len(cases) < count:
        n_wp = int(rng.integers(3, 6))
        wps = rng.uniform(lo + margin, hi - margin, size=(n_wp, profile.dof))
        req = {"profile": profile_name, "path": {"kind": "joint", "waypoints": wps.tolist()}}
        try:
            build_path(parse_request(dict(req, grid=10), profile), profile)
        except VsgateError:
            continue
        cases.append(Case(f"ur10 random {len(cases) + 1} ({n_wp} wp)", req))
    return cases


def build_case(case: Case, rnea_threads: int | None = None) -> Built:
    """Profile, path object and vsgate constraint objects of a case (no friction: toppra has none).

    ``rnea_threads`` (diagnostic) replaces the torque constraint's batched inverse dynamics by one
    with that many threads; None keeps the planner's default.
    """
    profile = cached_profile(case.request["profile"])
    req = plan_request(case, 10)
    constraints = build_constraints(req, profile)
    if rnea_threads is not None:
        from vsgate.planner.constraint.constraints import JointTorqueConstraint
        from vsgate.planner.constraint.dynamics import InverseDynamics

        constraints = [JointTorqueConstraint(profile.model, c.tau_max, c.coulomb, c.viscous,
                                             InverseDynamics(profile.model, threads=rnea_threads))
                       if isinstance(c, JointTorqueConstraint) else c for c in constraints]
    return Built(case, profile, build_path(req, profile), constraints)


def plan_request(case: Case, n: int, variant: str = "exact") -> PlanRequest:
    d = dict(case.request, grid=n, friction=False, method={"variant": variant})
    return parse_request(d, cached_profile(case.request["profile"]))
