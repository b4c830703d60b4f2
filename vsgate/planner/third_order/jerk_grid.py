"""The jerk stage's own grid: a sub-grid of the planner's N segments (``jerk.ReducedThirdOrder``).

The third-order LP's cost grows much faster than its size, and its s̈ needs far fewer degrees of freedom
than the second-order profile's ṡ²: s̈ is continuous, its slope bounded by the jerk rows. So the jerk
stage plans on a sub-grid of the planner's grid: every ``coarse``-th grid point in the middle, graded
down to single segments at both ends of the path (and of each program stop), where the ramps from and
to rest need short segments. Every segment of the sub-grid is 1 or an even number of planner segments,
so its end points are planner grid points and its midpoint is a planner grid point or a planner
segment midpoint: the second-order rows there (torque included) are the planner's own, no dynamics is
evaluated again.
"""
from __future__ import annotations

import numpy as np

from vsgate.planner.constraint.constraints import Rows

#: segment lengths (in planner segments) from each end of the path inwards, before the coarse middle
END_GRADING = (1, 1, 2, 2, 4, 4)


def _lengths(n: int, coarse: int) -> list[int]:
    """Segment lengths (planner segments, each 1 or even) summing to n: graded ends, coarse middle."""
    head = []
    for g in END_GRADING:
        if 2 * (sum(head) + g) + coarse > n:
            break
        head.append(min(g, coarse))
    middle = n - 2 * sum(head)
    parts = [coarse] * (middle // coarse)
    rest = middle - sum(parts)
    if rest:
        parts += [1, rest - 1] if rest % 2 else [rest]  # an odd remainder: 1 + an even length
    parts = [p for p in parts if p > 0]
    return head + sorted(parts) + head[::-1]


def sub_grid(n: int, coarse: int) -> np.ndarray:
    """Indices (into the planner's N + 1 grid points) of the sub-grid's points, 0 and N included."""
    if coarse <= 1 or n < 4 * coarse:
        return np.arange(n + 1)
    return np.concatenate([[0], np.cumsum(_lengths(n, coarse))])


def sub_rows(rows: Rows, mid_rows: Rows, idx: np.ndarray) -> tuple[Rows, Rows]:
    """(rows at the sub-grid points, rows at the sub-grid's segment midpoints) from the planner's rows."""
    lo, hi = idx[:-1], idx[1:]
    single = hi - lo == 1
    centre = (lo + hi) // 2

    def pick(r: Rows, at: np.ndarray) -> Rows:
        return Rows(*(getattr(r, a)[at] for a in ("a", "b", "e", "lo", "hi")), r.limit, r.joint)

    node, m_node, m_mid = pick(rows, idx), pick(rows, centre), pick(mid_rows, lo)
    mid = Rows(*(np.where(single[:, None], getattr(m_mid, a), getattr(m_node, a)) for a in ("a", "b", "e", "lo", "hi")),
               rows.limit, rows.joint)
    return node, mid


def on_grid(s: np.ndarray, idx: np.ndarray, x_sub: np.ndarray, u_sub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, u) at every planner grid point of a sub-grid profile: the same motion, exactly.

    Inside a sub-grid segment s̈ is linear in s and ṡ² its exact integral (x = x_a + fΔ(2−f)·u_a + f²Δ·u_b
    at fraction f), so the planner grid points inside take those values, and the continuity
    x_{i+1} − x_i = Δ_i·(u_i + u_{i+1}) holds on every planner segment. The end segments are single
    planner segments (``END_GRADING``), their ramps unchanged.
    """
    seg = np.clip(np.searchsorted(idx, np.arange(len(s)), side="right") - 1, 0, len(idx) - 2)
    a, b = idx[seg], idx[seg + 1]
    h = s[b] - s[a]
    f = (s - s[a]) / h
    ua, ub, xa = u_sub[seg], u_sub[seg + 1], x_sub[seg]
    u = (1.0 - f) * ua + f * ub
    x = xa + f * h * (2.0 - f) * ua + f * f * h * ub
    u[idx], x[idx] = u_sub, x_sub
    return np.maximum(x, 0.0), u


def row_bounds(rows: Rows) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(hi, its scale, lo, its scale) of rows for ``row_excess``: a missing bound as ∓inf (its excess −inf)."""
    hi_ok, lo_ok = np.isfinite(rows.hi), np.isfinite(rows.lo)
    return (np.where(hi_ok, rows.hi, np.inf), np.where(hi_ok, np.maximum(np.abs(rows.hi), 1e-9), 1.0),
            np.where(lo_ok, rows.lo, -np.inf), np.where(lo_ok, np.maximum(np.abs(rows.lo), 1e-9), 1.0))


def row_excess(rows: Rows, x: np.ndarray, u: np.ndarray, bounds: tuple | None = None) -> np.ndarray:
    """Largest relative excess over every row's bound (n_points,) at states (ṡ² = x, s̈ = u); ``bounds``:
    ``row_bounds(rows)``, for rows checked more than once."""
    hi, hi_scale, lo, lo_scale = row_bounds(rows) if bounds is None else bounds
    v = rows.a * u[:, None] + rows.b * x[:, None] + rows.e * np.sqrt(np.maximum(x, 0.0))[:, None]
    return np.maximum((v - hi) / hi_scale, (lo - v) / lo_scale).max(axis=1)


def refine(idx: np.ndarray, s: np.ndarray, rows: Rows, mid_rows: Rows, x: np.ndarray, u: np.ndarray,
           tolerance: float, bounds: tuple = (None, None)) -> np.ndarray | None:
    """The sub-grid with every planner grid point of each sub-grid segment where a planner row (at a grid point or
    a segment midpoint, on the profile (x, u) at every grid point) exceeds its bound by more than ``tolerance``;
    None if none does. ``bounds``: ``row_bounds`` of rows and mid_rows, if at hand."""
    h = np.diff(s)
    x_mid = x[:-1] + 0.75 * h * u[:-1] + 0.25 * h * u[1:]
    bad = row_excess(rows, x, u, bounds[0]) > tolerance
    bad[:-1] |= row_excess(mid_rows, x_mid, 0.5 * (u[:-1] + u[1:]), bounds[1]) > tolerance
    bad[[0, -1]] = False  # at rest
    if not bad.any():
        return None
    seg = np.unique(np.clip(np.searchsorted(idx, np.flatnonzero(bad), side="right") - 1, 0, len(idx) - 2))
    seg = np.unique(np.clip(np.concatenate([seg - 1, seg, seg + 1]), 0, len(idx) - 2))
    extra = np.concatenate([np.arange(idx[k], idx[k + 1]) for k in seg])
    return np.union1d(idx, extra)
