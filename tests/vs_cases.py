"""Shared cases of the velocity sinking tests: point rows of joint velocity/acceleration limits on a path."""
from __future__ import annotations

import numpy as np

from vsgate.planner.constraint.constraints import JointAccelerationConstraint, JointVelocityConstraint, PathPoints, Rows
from vsgate.planner.geometry.paths import JointSplinePath


def rows_for(path, s, vmax=None, amax=None) -> Rows:
    """Rows of the given velocity (rad/s) and acceleration (rad/s²) limits at the points s."""
    pts = PathPoints.of(path, s)
    parts = []
    if vmax is not None:
        parts.append(JointVelocityConstraint(vmax).rows(pts))
    if amax is not None:
        parts.append(JointAccelerationConstraint(amax).rows(pts))
    return Rows.stack(parts)


def multi_joint_rows(N: int = 400):
    """(path, s, rows): a 3-joint spline through four waypoints, N segments."""
    path = JointSplinePath([[0.0, 0.0, 0.0], [1.0, -0.5, 0.3], [0.2, 0.8, 0.3], [1.5, 0.0, -1.0]])
    s = np.linspace(*path.path_interval, N + 1)
    return path, s, rows_for(path, s, [1.0, 1.5, 2.0], [3.0, 2.0, 4.0])


def viscous_rows(N: int = 60, with_mid: bool = True):
    """(s, rows, mid rows or None) with viscous terms and sign changes of q' (coupled and slack rows occur)."""
    path = JointSplinePath([[0.0, 0.0], [2.0, -1.0], [0.5, 1.5], [3.0, 0.0]])
    s = np.linspace(*path.path_interval, N + 1)

    def with_viscous(r: Rows) -> Rows:
        return Rows(r.a, r.b, np.where(r.a != 0, 0.05 * r.a, 0.0), r.lo, r.hi, r.limit, r.joint)

    rows = with_viscous(rows_for(path, s, [1.0, 1.2], [2.0, 3.0]))
    mid = with_viscous(rows_for(path, 0.5 * (s[1:] + s[:-1]), [1.0, 1.2], [2.0, 3.0])) if with_mid else None
    return s, rows, mid
