"""Geometric paths q(s) in joint space, with the toppra path interface.

Every path is a callable ``path(ss, order=0)`` returning q (order 0), q' (1),
q'' (2) or q''' (3, for jerk limits; piecewise, see each class) at an array of path coordinates ``ss`` as an array of shape
``(len(ss), dof)`` (or ``(dof,)`` for a scalar ``ss``), plus ``path_interval``
(``np.array([s_start, s_end])``) and ``dof``. Joint angles are in rad, s is
dimensionless unless a subclass says otherwise (Cartesian paths use arc length
in metres). Such an object can be handed to toppra directly.
"""
from __future__ import annotations

import ctypes
from typing import Sequence

import numpy as np
from scipy.interpolate import CubicSpline

from vsgate.errors import PathError
from vsgate.planner.geometry.shortest import MIN_WAYPOINT_STEP

try:  # q, q', q'' of a path's pieces in one C call (the planner's kernel extension; numpy/scipy without it)
    from vsgate.planner.native import _vskernel

    _lib = ctypes.CDLL(_vskernel.__file__)
    _spline_eval = _lib.vs_spline_eval
    _spline_eval.argtypes = [ctypes.c_int, ctypes.c_int] + [ctypes.c_void_p] * 2 + [ctypes.c_int] + [ctypes.c_void_p] * 4
    _spline_eval.restype = ctypes.c_int
    #: the same for quintic pieces in t = (s - s_k) / h_k (``vsgate.planner.geometry.cartesian``)
    quintic_eval = _lib.vs_quintic_eval
    quintic_eval.argtypes = [ctypes.c_int, ctypes.c_int] + [ctypes.c_void_p] * 3 + [ctypes.c_int] + [ctypes.c_void_p] * 4
    quintic_eval.restype = ctypes.c_int
except (ImportError, OSError, AttributeError):  # pragma: no cover - depends on the install
    _spline_eval = quintic_eval = None


class Path:
    """Base class: subclasses implement ``_eval(ss: 1-D array, order) -> (len(ss), dof)``."""

    dof: int
    path_interval: np.ndarray

    def __call__(self, ss, order: int = 0) -> np.ndarray:
        if order not in (0, 1, 2, 3):
            raise ValueError(f"order must be 0, 1, 2 or 3, got {order}")
        arr = np.asarray(ss, dtype=float)
        out = self._eval(np.atleast_1d(arr), order)
        return out[0] if arr.ndim == 0 else out

    def _eval(self, ss: np.ndarray, order: int) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def derivatives(self, ss, orders=(0, 1, 2)) -> tuple[np.ndarray, ...]:
        """``tuple(self(ss, k) for k in orders)``; a subclass may share work between the orders."""
        return tuple(self(ss, k) for k in orders)

    # toppra's older accessors (its torque constraint calls them)
    def eval(self, ss):
        return self(ss, 0)

    def evald(self, ss):
        return self(ss, 1)

    def evaldd(self, ss):
        return self(ss, 2)

    @property
    def duration(self) -> float:
        """toppra calls the path length ``duration``; this is s_end - s_start."""
        return float(self.path_interval[1] - self.path_interval[0])


class JointSplinePath(Path):
    """C2 cubic spline through joint-space waypoints.

    Knots: at cumulative chord length of the waypoints in joint space,
    s_k = Σ_{j<k} ‖q_{j+1} - q_j‖₂ (rad), so s runs from 0 to the total chord
    length and ‖q'(s)‖ stays close to 1. End conditions: natural (q'' = 0 at
    both ends) for 3 or more waypoints, which keeps the spline from
    overshooting at rest-to-rest ends; two waypoints give the straight segment.
    Consecutive duplicate waypoints are rejected (they would give a zero-length
    knot interval). q''' (order 3) is constant between knots and jumps at them: at a knot
    ``path(s, 3)`` is the value of the piece to its right (the jerk rows take each segment's own
    side, see ``vsgate.planner.third_order.jerk``).
    """

    def __init__(self, waypoints: Sequence[Sequence[float]] | np.ndarray):
        wp = np.asarray(waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[0] < 2:
            raise PathError(f"joint path needs at least 2 waypoints as a (n, dof) array, got shape {wp.shape}")
        if not np.all(np.isfinite(wp)):
            k, j = np.argwhere(~np.isfinite(wp))[0]
            raise PathError(f"waypoints[{k}][{j}] is not a finite number")
        seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
        for k, d in enumerate(seg):
            if not d >= MIN_WAYPOINT_STEP:  # the validator's limit (vsgate.planner.geometry.shortest)
                raise PathError(f"waypoints[{k + 1}] duplicates waypoints[{k}] (distance {d:.3g} rad; at least "
                                f"{MIN_WAYPOINT_STEP:g} rad apart)")
        self.waypoints = wp
        self.knots = np.concatenate([[0.0], np.cumsum(seg)])
        self.dof = wp.shape[1]
        self.path_interval = np.array([0.0, self.knots[-1]])
        bc = "natural" if wp.shape[0] >= 3 else "not-a-knot"
        self._spline = CubicSpline(self.knots, wp, axis=0, bc_type=bc)
        self._derivs = [self._spline] + [self._spline.derivative(k) for k in (1, 2, 3)]

    def _eval(self, ss: np.ndarray, order: int) -> np.ndarray:
        return self._derivs[order](ss)

    def derivatives(self, ss, orders=(0, 1, 2)) -> tuple[np.ndarray, ...]:
        """``tuple(self(ss, k) for k in orders)``; q, q', q'' for a 1-D ``ss`` in one C call where the kernel
        is built (``vs_spline_eval``, scipy's pieces evaluated the same way to rounding)."""
        if tuple(orders) != (0, 1, 2) or _spline_eval is None:
            return super().derivatives(ss, orders)
        ss = np.ascontiguousarray(ss, dtype=float)
        c, knots = self._spline.c, self._spline.x
        out = np.empty((3, len(ss), self.dof))
        at = out.ctypes.data
        _spline_eval(c.shape[1], self.dof, c.ctypes.data, knots.ctypes.data, len(ss), ss.ctypes.data,
                     at, at + 8 * out[0].size, at + 16 * out[0].size)
        return out[0], out[1], out[2]


def position_limit_excursion(path: JointSplinePath, position_limits: np.ndarray) -> tuple[float, int, float] | None:
    """(s, joint index, q in rad) of the first place where the spline leaves ``position_limits`` (dof, 2)
    between its waypoints, checked densely (a spline may overshoot them); None if it never does."""
    s = np.linspace(*path.path_interval, max(200, 20 * len(path.waypoints)))
    q = path(s)
    bad = (q < position_limits[:, 0]) | (q > position_limits[:, 1])
    if not bad.any():
        return None
    k, j = np.argwhere(bad)[0]
    return float(s[k]), int(j), float(q[k, j])
