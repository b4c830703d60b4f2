"""What re-timing a planned motion needs, in one picklable object: the path, its constraint rows, the plan's
time-optimal grid profile and the limits of its sample check.

A planner worker process builds it (:meth:`RetimeData.from_plan`) and the gateway process, which runs the
servo loop, uses it to re-time the rest of a running motion (:mod:`vsgate.planner.retiming.retime`): a stop along
the path, a speed override, a resume from rest. Units as everywhere in the planner: s in the path's unit
(rad of joint chord or m of tool arc), x = ṡ² (s-units²/s²), limits in rad/s, rad/s², N·m.

Rows between grid points (:func:`rows_at`) are the quadratic through a segment's two grid-point rows and its
midpoint row (exact for the terms that are quadratic in s, O(Δ³) otherwise); where the midpoint row is
neutral (a torque row that cannot bind there, see ``vsgate.planner.vs.grid_rows``) the interpolation is linear.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vsgate.planner.constraint.constraints import (JointAccelerationConstraint, JointTorqueConstraint, JointVelocityConstraint,
                                        Rows)
from vsgate.planner.geometry.paths import Path
from vsgate.planner.vs.sinking import VsOptions

LIMIT_KINDS = ("velocity", "acceleration", "torque")


@dataclass
class RetimeData:
    """A planned motion's path, rows and time-optimal profile (see the module docstring).

    x: (N+1,) ṡ² of the executed time-optimal profile at the grid points (the grid profile scaled as the
    servo samples are, so an override of 1 reproduces them). limits: per kind, (dof,) bounds at factor 1;
    factors: per kind, (N,) the factor of each segment's move (1 on a single path). coulomb, viscous: the
    friction the torque check adds (zeros without friction).
    """

    path: Path
    s: np.ndarray
    rows: Rows
    mid: Rows
    x: np.ndarray
    rest_points: np.ndarray
    limits: dict[str, np.ndarray]
    factors: dict[str, np.ndarray]
    coulomb: np.ndarray
    viscous: np.ndarray
    period: float
    options: VsOptions
    profile: str

    @classmethod
    def from_plan(cls, plan) -> "RetimeData | None":
        """From a :class:`vsgate.planner.planning.Plan`; None for a jerk-limited plan (its profile is not a
        grid profile with constant s̈ per segment, which re-timing here assumes)."""
        problem = plan.problem
        if problem is None or problem.jerk is not None:
            return None
        s, rows, mid = problem.grid_rows(plan.request.method.spacing)
        lam = plan.timed.duration / plan.samples.duration if plan.samples.duration > 0 else 1.0
        lam /= float(getattr(plan.request, "override", 1.0))  # the time-optimal profile, not the overridden one
        x = np.asarray(plan.timed.x, float) * lam * lam
        s_mid = 0.5 * (s[:-1] + s[1:])
        limits, factors = {}, {}
        coulomb = viscous = np.zeros(problem.profile.dof)
        for c in problem.constraints:
            limits[c.limit] = np.array(c.bounds(), dtype=float)
            f = problem.bound_factor(c.limit, s_mid)
            factors[c.limit] = np.broadcast_to(np.asarray(f, float), s_mid.shape).copy()
            if isinstance(c, JointTorqueConstraint):
                coulomb, viscous = c.coulomb.copy(), c.viscous.copy()
        return cls(path=plan.path, s=np.asarray(s, float), rows=rows, mid=mid, x=x,
                   rest_points=np.asarray(problem.rest_points, dtype=int), limits=limits, factors=factors,
                   coulomb=coulomb, viscous=viscous, period=plan.samples.period, options=plan.request.method,
                   profile=problem.profile.name)

    @property
    def length(self) -> float:
        return float(self.s[-1] - self.s[0])

    def segment(self, s: float | np.ndarray) -> np.ndarray:
        """Index i of the segment [s_i, s_{i+1}) holding each s (the last one for s = s_N)."""
        return np.clip(np.searchsorted(self.s, np.asarray(s, float), side="right") - 1, 0, len(self.s) - 2)

    def constraints(self, model) -> list:
        """The sample check's constraints (at factor 1) on ``model``, the profile's Pinocchio model."""
        return [JointVelocityConstraint(self.limits["velocity"]),
                JointAccelerationConstraint(self.limits["acceleration"]),
                JointTorqueConstraint(model, self.limits["torque"], coulomb=self.coulomb, viscous=self.viscous)]


def rows_at(data: RetimeData, s: float) -> Rows:
    """The rows at one path coordinate s (1 point), interpolated in its segment (see the module docstring)."""
    i = int(data.segment(s))
    s0, s1 = data.s[i], data.s[i + 1]
    t = 0.0 if s1 <= s0 else (float(s) - s0) / (s1 - s0)
    t = min(max(t, 0.0), 1.0)
    # Lagrange weights on t = 0, 1/2, 1
    w0, wm, w1 = (1 - t) * (1 - 2 * t), 4 * t * (1 - t), t * (2 * t - 1)
    # a program's exact stop has rows that hold at rest only (see program_problem._with_stop_row): next to
    # one, the row of the other end and the midpoint's make a line instead
    at_stop = (i in data.rest_points, i + 1 in data.rest_points)
    out = []
    for name in ("a", "b", "e", "lo", "hi"):
        g0, g1 = getattr(data.rows, name)[i], getattr(data.rows, name)[i + 1]
        gm = getattr(data.mid, name)[i]
        with np.errstate(invalid="ignore"):
            if at_stop[0]:
                g0 = np.where(np.isfinite(gm) & np.isfinite(g1), 2.0 * gm - g1, g1)
            if at_stop[1]:
                g1 = np.where(np.isfinite(gm) & np.isfinite(g0), 2.0 * gm - g0, g0)
        with np.errstate(invalid="ignore"):
            same = g0 == g1  # infinite bounds (velocity rows' lo) stay what they are
            lin = np.where(same, g0, (1 - t) * g0 + t * g1)
            quad = np.where(same & (gm == g0), g0, w0 * g0 + wm * gm + w1 * g1)
            mid_ok = np.isfinite(data.mid.lo[i]) & np.isfinite(data.mid.hi[i]) & np.isfinite(gm)
            out.append(np.where(mid_ok & np.isfinite(quad), quad, lin)[None, :])
    return Rows(*out, data.rows.limit, data.rows.joint)


def slice_rows(rows: Rows, sel) -> Rows:
    return Rows(*(np.ascontiguousarray(getattr(rows, f)[sel]) for f in ("a", "b", "e", "lo", "hi")),
                rows.limit, rows.joint)


def stack_points(parts: list[Rows]) -> Rows:
    """Rows of several point sets one after the other (along the points, not the rows)."""
    first = parts[0]
    return Rows(*(np.ascontiguousarray(np.vstack([getattr(p, f) for p in parts])) for f in ("a", "b", "e", "lo", "hi")),
                first.limit, first.joint)
