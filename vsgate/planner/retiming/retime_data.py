"""What re-timing a planned motion needs, in one picklable object: the path, its constraint rows, the plan's
time-optimal grid profile and the limits of its sample check.

A planner worker process builds it (:meth:`RetimeData.from_plan`) and the gateway process, which runs the
servo loop, uses it to re-time the rest of a running motion (:mod:`vsgate.planner.retiming.retime`): a stop along
the path, a speed override, a resume from rest. Units as everywhere in the planner: s in the path's unit
(rad of joint chord or m of tool arc), x = ṡ² (s-units²/s²), limits in rad/s, rad/s², N·m.

Rows between grid points (:func:`rows_at`) are the quadratic through a segment's two grid-point rows and its
midpoint row (exact for the terms that are quadratic in s, O(Δ³) otherwise); where the midpoint row is
neutral (a torque row that cannot bind there, see ``vsgate.planner.vs.grid_rows``) the interpolation is linear.

A stop along the path is re-timed on a finer grid than the plan's (:func:`stop_grid`): every plan segment split
into sub-segments with constant s̈ each, their rows interpolated as above. A constant s̈ over a whole plan segment
has to meet the worst of its rows at both ends and the midpoint, which costs stopping distance where the binding
row changes along the segment (first order in the segment's length: +14 % from ṡ 0.49 through a blend of the
UR10 pick and place, where the admissible deceleration falls to zero on the way); the split goes where it does.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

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


FIELDS = ("a", "b", "e", "lo", "hi")
#: a plan segment is split so that the lower bound on s̈ of its binding rows changes by at most this fraction of
#: the path's median deceleration bound from one sub-segment point to the next (see :func:`stop_counts`)
STOP_TOLERANCE = 6e-4
#: at most this many sub-segments per plan segment
STOP_MAX_SPLIT = 24


def rows_at_many(data: RetimeData, s: np.ndarray) -> Rows:
    """The rows at path coordinates ``s`` (one point each), as :func:`rows_at` interpolates them."""
    s = np.asarray(s, float)
    i = data.segment(s)
    s0, s1 = data.s[i], data.s[i + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(s1 > s0, (s - s0) / np.where(s1 > s0, s1 - s0, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)[:, None]
    w0, wm, w1 = (1 - t) * (1 - 2 * t), 4 * t * (1 - t), t * (2 * t - 1)
    rest = np.zeros(len(data.s), bool)
    rest[data.rest_points[(data.rest_points >= 0) & (data.rest_points < len(data.s))]] = True
    stop0, stop1 = rest[i][:, None], rest[i + 1][:, None]
    mid_ok = np.isfinite(data.mid.lo[i]) & np.isfinite(data.mid.hi[i])
    out = []
    for name in FIELDS:
        g0, g1 = getattr(data.rows, name)[i], getattr(data.rows, name)[i + 1]
        gm = getattr(data.mid, name)[i]
        with np.errstate(invalid="ignore"):
            both0 = np.isfinite(gm) & np.isfinite(g1)
            g0 = np.where(stop0, np.where(both0, 2.0 * gm - g1, g1), g0)
            both1 = np.isfinite(gm) & np.isfinite(g0)
            g1 = np.where(stop1, np.where(both1, 2.0 * gm - g0, g0), g1)
            same = g0 == g1
            lin = np.where(same, g0, (1 - t) * g0 + t * g1)
            quad = np.where(same & (gm == g0), g0, w0 * g0 + wm * gm + w1 * g1)
            ok = mid_ok & np.isfinite(gm) & np.isfinite(quad)
            out.append(np.where(ok, quad, lin))
    return Rows(*out, data.rows.limit, data.rows.joint)


def u_lower_many(rows: Rows, i: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Per state, the largest lower bound on s̈ of point i's rows at x = ṡ² (−inf if none)."""
    y = np.sqrt(np.maximum(x, 0.0))[:, None]
    a = rows.a[i]
    rest = rows.b[i] * x[:, None] + rows.e[i] * y
    with np.errstate(divide="ignore", invalid="ignore"):
        lb = np.where(a > 0, (rows.lo[i] - rest) / np.where(a > 0, a, 1.0),
                      np.where(a < 0, (rows.hi[i] - rest) / np.where(a < 0, a, 1.0), -np.inf))
    lb = np.where(np.isfinite(lb), lb, -np.inf)
    return lb.max(axis=1)


def stop_counts(data: RetimeData, tolerance: float = STOP_TOLERANCE, cap: int = STOP_MAX_SPLIT) -> np.ndarray:
    """(N,) sub-segments per plan segment for the stop grid: the spread of the largest lower bound on s̈ over
    the segment's ends and midpoint (at x = 0, half and all of the plan's smaller end x: a stop runs below
    the plan), over ``tolerance`` × the path's median deceleration bound, at least 1, at most ``cap``."""
    n = len(data.s) - 1
    i = np.arange(n)
    spread, bound = np.zeros(n), np.full(n, np.nan)
    for frac in (0.0, 0.5, 1.0):
        x = frac * np.minimum(data.x[:-1], data.x[1:])
        u = np.stack([u_lower_many(data.rows, i, x), u_lower_many(data.mid, i, x), u_lower_many(data.rows, i + 1, x)])
        ok = np.isfinite(u).all(axis=0)
        spread = np.maximum(spread, np.where(ok, u.max(axis=0) - u.min(axis=0), 0.0))
        if frac == 0.5:
            bound = np.where(ok, u.min(axis=0), np.nan)
    scale = float(np.nanmedian(np.abs(bound))) if np.isfinite(bound).any() else 0.0
    if not scale > 0.0:
        return np.ones(n, int)
    local = np.maximum(scale, np.nan_to_num(np.abs(bound)))  # a hard deceleration loses less of its distance
    return np.clip(np.ceil(spread / (tolerance * local)), 1, cap).astype(int)


def stop_grid(data: RetimeData, counts: np.ndarray | None = None) -> RetimeData:
    """``data`` on the grid of the stop pass: plan segment i split into ``counts[i]`` equal sub-segments
    (default :func:`stop_counts`), the rows at the new points and at every sub-segment midpoint interpolated
    (:func:`rows_at_many`; the plan's own rows at its grid points, a midpoint row neutral where the plan's is),
    x linear in s between the plan's grid points, the rest points and per-segment factors carried over."""
    counts = stop_counts(data) if counts is None else np.asarray(counts, int)
    n = len(data.s) - 1
    parent = np.repeat(np.arange(n), counts)
    first = np.concatenate([[0], np.cumsum(counts)])  # index of each plan grid point on the new grid
    frac = (np.arange(len(parent)) - first[parent]) / counts[parent]
    s = np.append(data.s[parent] + frac * np.diff(data.s)[parent], data.s[-1])
    own = np.zeros(len(s), bool)
    own[first] = True
    inner = rows_at_many(data, s[~own])
    mid = rows_at_many(data, 0.5 * (s[:-1] + s[1:]))
    neutral = ~np.isfinite(data.mid.lo[parent]) & ~np.isfinite(data.mid.hi[parent])
    points, mids = [], []
    for name, void in zip(FIELDS, (0.0, 0.0, 0.0, -np.inf, np.inf)):
        z = np.empty((len(s), getattr(data.rows, name).shape[1]))
        z[own], z[~own] = getattr(data.rows, name), getattr(inner, name)
        points.append(z)
        mids.append(np.where(neutral, void, getattr(mid, name)))
    return replace(data, s=s, rows=Rows(*points, data.rows.limit, data.rows.joint),
                   mid=Rows(*mids, data.mid.limit, data.mid.joint), x=np.interp(s, data.s, data.x),
                   rest_points=first[np.clip(data.rest_points, 0, n)], factors={k: v[parent] for k, v in data.factors.items()})
