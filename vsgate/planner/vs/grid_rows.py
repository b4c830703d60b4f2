"""The constraint rows of a problem on its grid: at the N + 1 grid points and the N segment midpoints.

Kinematic rows (velocity, acceleration) cost a path evaluation and are made everywhere. The torque rows
need inverse dynamics (three RNEA per point); at the midpoints they are only computed where a torque row
**can bind between the grid points** (``may_bind``): elsewhere the midpoint's torque rows are neutral
(infinite bounds), which the segment builder drops. What "can bind" means, per segment and joint: at
both grid points, every admissible state (x = ṡ² ≤ AVC from the velocity rows, |s̈| ≤ what the
acceleration rows allow at that x) keeps |a·s̈ + b·ṡ² + e·ṡ| at most 1 / (1 + ``MARGIN``) of the row's
bound, less the change of both between the two points; only then the midpoint, whose coefficients lie
between the ends' up to O(Δ²), is left out. The planner's servo-sample check stays the last word.
"""
from __future__ import annotations

import numpy as np

from vsgate.planner.constraint.constraints import (JointAccelerationConstraint, JointTorqueConstraint, JointVelocityConstraint,
                                       PathPoints, Rows)
from vsgate.planner.constraint import rows_kernel
from vsgate.planner.vs.spacing import DEFAULT_SPACING, grid_points, with_midpoints

#: relative slack a torque row must keep at both ends of a segment for its midpoint row to be left out
MARGIN = 0.25


def grid_rows(path, constraints: list, grid: int, spacing: str = DEFAULT_SPACING,
              rest_ends: tuple[bool, bool] = (True, True)) -> tuple[np.ndarray, Rows, Rows]:
    """(s (N+1,), rows at the grid points (N+1, m), rows at the segment midpoints (N, m)); m in constraint order.

    The grid points: ``vsgate.planner.vs.spacing.grid_points`` (``rest_ends``: where the path is at rest). The
    planner's own constraint list (velocity, acceleration, torque, in that order) takes ``_standard_rows``,
    the same rows assembled in place with fewer array operations; any other list the generic ``rows_of``.
    """
    s, s2 = grid_and_midpoints(path, grid, spacing, rest_ends)
    if [type(c) for c in constraints] == [JointVelocityConstraint, JointAccelerationConstraint, JointTorqueConstraint]:
        kernel = rows_kernel.kernel_of(constraints[2])
        if kernel is not None:  # the same rows in one C call
            q, dq, ddq = _derivatives(path, s2)
            return (s, *rows_kernel.standard_rows(kernel, *constraints, q, dq, ddq, MARGIN))
        return _standard_rows(path, *constraints, s, s2)
    return rows_of(path, constraints, s, s2)


def _derivatives(path, s2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return path.derivatives(s2) if hasattr(path, "derivatives") else (path(s2, 0), path(s2, 1), path(s2, 2))


def grid_and_midpoints(path, grid: int, spacing: str = DEFAULT_SPACING,
                       rest_ends: tuple[bool, bool] = (True, True)) -> tuple[np.ndarray, np.ndarray]:
    """(the N + 1 grid points, the 2N + 1 grid points and midpoints alternating) of ``grid_rows``."""
    s = grid_points(*path.path_interval, grid, spacing, rest_ends)
    return s, with_midpoints(s, spacing)


def _standard_rows(path, vel: JointVelocityConstraint, acc: JointAccelerationConstraint, tor: JointTorqueConstraint,
                   s: np.ndarray, s2: np.ndarray) -> tuple[np.ndarray, Rows, Rows]:
    """``rows_of`` for [velocity, acceleration, torque]: the same arrays, written into preallocated blocks."""
    grid = len(s) - 1
    q, dq, ddq = _derivatives(path, s2)
    dof = dq.shape[1]
    kin_a, kin_b = np.zeros((len(s2), 2 * dof)), np.empty((len(s2), 2 * dof))
    kin_a[:, dof:] = dq
    kin_b[:, :dof] = dq * dq
    kin_b[:, dof:] = ddq
    kin_lo = np.concatenate([np.full(dof, -np.inf), -acc.amax])
    kin_hi = np.concatenate([vel.vmax ** 2, acc.amax])
    limit = (vel.limit,) * dof + (acc.limit,) * dof + (tor.limit,) * dof
    joint = tuple(range(dof)) * 3
    torque = tor.rows(PathPoints(s, q[::2], dq[::2], ddq[::2]))
    a, b, e, lo, hi = (np.empty((grid + 1, 3 * dof)) for _ in range(5))
    for dst, k, t in ((a, kin_a[::2], torque.a), (b, kin_b[::2], torque.b), (lo, kin_lo, torque.lo),
                      (hi, kin_hi, torque.hi)):
        dst[:, :2 * dof], dst[:, 2 * dof:] = k, t
    e[:, :2 * dof], e[:, 2 * dof:] = 0.0, torque.e
    rows = Rows(a, b, e, lo, hi, limit, joint)
    kin = Rows(a[:, :2 * dof], b[:, :2 * dof], e[:, :2 * dof], lo[:, :2 * dof], hi[:, :2 * dof], limit[:2 * dof],
               joint[:2 * dof])
    am, bm, em = np.zeros((grid, 3 * dof)), np.zeros((grid, 3 * dof)), np.zeros((grid, 3 * dof))
    lom, him = np.full((grid, 3 * dof), -np.inf), np.full((grid, 3 * dof), np.inf)
    am[:, :2 * dof], bm[:, :2 * dof], lom[:, :2 * dof], him[:, :2 * dof] = kin_a[1::2], kin_b[1::2], kin_lo, kin_hi
    seg = np.nonzero(may_bind(torque, kin).any(axis=1))[0]
    if seg.size:
        mids = 2 * seg + 1
        t = tor.rows(PathPoints(s2[mids], q[mids], dq[mids], ddq[mids]))
        for dst, src in ((am, t.a), (bm, t.b), (em, t.e), (lom, t.lo), (him, t.hi)):
            dst[seg, 2 * dof:] = src
    return s, rows, Rows(am, bm, em, lom, him, limit, joint)


def rows_of(path, constraints: list, s: np.ndarray, s2: np.ndarray) -> tuple[np.ndarray, Rows, Rows]:
    """``grid_rows`` for any constraint list: each constraint's ``rows`` at the grid points s and at s2 (grid
    points and midpoints alternating, ``grid_and_midpoints``)."""
    pts = PathPoints.of(path, s2)
    at_grid = PathPoints(s, pts.q[::2], pts.dq[::2], pts.ddq[::2])
    kinematic = [c for c in constraints if not isinstance(c, JointTorqueConstraint)]
    both = {id(c): c.rows(pts) for c in constraints if not isinstance(c, JointTorqueConstraint)}
    kin = Rows.stack([_take(both[id(c)], slice(0, None, 2)) for c in kinematic]) if kinematic else None
    point_parts, mid_parts = [], []
    for c in constraints:
        if isinstance(c, JointTorqueConstraint):
            rows = c.rows(at_grid)
            point_parts.append(rows)
            mid_parts.append(_mid_torque_rows(c, pts, rows, kin))
        else:
            point_parts.append(_take(both[id(c)], slice(0, None, 2)))
            mid_parts.append(_take(both[id(c)], slice(1, None, 2)))
    return s, Rows.stack(point_parts), Rows.stack(mid_parts)


def _take(rows: Rows, sel) -> Rows:
    """The rows at the selected points, contiguous (the C kernel would copy strided ones on every call)."""
    return Rows(*(np.ascontiguousarray(arr[sel]) for arr in (rows.a, rows.b, rows.e, rows.lo, rows.hi)),
                rows.limit, rows.joint)


def _mid_torque_rows(c: JointTorqueConstraint, pts: PathPoints, grid: Rows, kin: Rows | None) -> Rows:
    """Torque rows at the midpoints where ``may_bind`` (pts: the path at grid points and midpoints,
    alternating; grid, kin: the torque and kinematic rows at the grid points); neutral rows elsewhere."""
    n, dof = grid.a.shape[0] - 1, grid.a.shape[1]
    need = may_bind(grid, kin)
    out = Rows(np.zeros((n, dof)), np.zeros((n, dof)), np.zeros((n, dof)), np.full((n, dof), -np.inf),
               np.full((n, dof), np.inf), grid.limit, grid.joint)
    seg = np.nonzero(need.any(axis=1))[0]
    if seg.size:
        mids = 2 * seg + 1
        rows = c.rows(PathPoints(pts.s[mids], pts.q[mids], pts.dq[mids], pts.ddq[mids]))
        for dst, src in zip((out.a, out.b, out.e, out.lo, out.hi), (rows.a, rows.b, rows.e, rows.lo, rows.hi)):
            dst[seg] = src
    return out


def may_bind(torque: Rows, kin: Rows | None) -> np.ndarray:
    """(N, dof) bool: the torque row of a joint can reach its bound between grid points i and i+1."""
    n1, dof = torque.a.shape
    if kin is None:
        return np.ones((n1 - 1, dof), bool)
    x_max, u_max = _state_bounds(kin)
    reach = np.abs(torque.a) * u_max[:, None] + np.abs(torque.b) * x_max[:, None] \
        + np.abs(torque.e) * np.sqrt(x_max)[:, None]
    room = np.minimum(torque.hi, -torque.lo)  # ≤ 0 where rest is not admissible: always "may bind"
    change = np.abs(np.diff(reach, axis=0)) + np.abs(np.diff(room, axis=0))
    worst = np.maximum(reach[:-1], reach[1:]) * (1.0 + MARGIN) + change
    return ~(worst < np.minimum(room[:-1], room[1:])) | ~np.isfinite(worst)


def _state_bounds(kin: Rows) -> tuple[np.ndarray, np.ndarray]:
    """(x_max, |s̈|_max) per grid point admissible for the kinematic rows: AVC, and the acceleration
    rows' bound at x_max (+inf where a bound is missing)."""
    vel = kin.velocity_mask
    with np.errstate(divide="ignore", invalid="ignore"):
        x_vel = np.where(kin.b[:, vel] > 0, kin.hi[:, vel] / kin.b[:, vel], np.inf)
        x_max = x_vel.min(axis=1) if vel.any() else np.full(len(kin.a), np.inf)
        acc = ~vel & (np.abs(kin.a) > 0).any(axis=0)
        a, b = np.abs(kin.a[:, acc]), np.abs(kin.b[:, acc])
        lim = np.minimum(kin.hi[:, acc], -kin.lo[:, acc])
        u = np.where(a > 0, (lim + b * x_max[:, None]) / np.where(a > 0, a, 1.0), np.inf)
        u_max = u.min(axis=1) if acc.any() else np.full(len(kin.a), np.inf)
    return x_max, u_max
