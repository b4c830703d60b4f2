"""Path constraints in the (s, ṡ) plane (paper, eq. 13), toppra-style composable objects.

Every constraint turns joint limits into two-sided rows at each grid point s_i::

    lo  ≤  a(s)·s̈ + b(s)·ṡ² + e(s)·ṡ  ≤  hi

``a``, ``b``, ``e``, ``lo``, ``hi`` are arrays of shape (n_points, n_rows). The ``e·ṡ``
term carries viscous friction, which is linear in ṡ (not ṡ²); toppra cannot express
it, the velocity sinking method works on ṡ directly and can. Rows whose ``a`` is
(numerically) zero bound ṡ alone: the joint velocity rows are of that kind.

Units: s is the path coordinate of the path object (rad for joint splines, m for
Cartesian paths); ṡ in s-units/s; rows are in the constrained quantity's unit
(rad²/s² for velocity rows, rad/s² for acceleration rows, N·m for torque rows).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from vsgate.planner.constraint.dynamics import InverseDynamics


@dataclass(frozen=True)
class PathPoints:
    """A path evaluated on a grid: s (n,), q, q', q'' (n, dof)."""

    s: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray

    @classmethod
    def of(cls, path, s: np.ndarray) -> "PathPoints":
        # derivatives(): all three at once where the path has it, the same values grid_rows uses
        q, dq, ddq = path.derivatives(s) if hasattr(path, "derivatives") else (path(s, 0), path(s, 1), path(s, 2))
        return cls(s, q, dq, ddq)


@dataclass(frozen=True)
class Rows:
    """Two-sided rows lo ≤ a·s̈ + b·ṡ² + e·ṡ ≤ hi, each (n_points, n_rows).

    ``limit`` names the limit kind of each row ("velocity", "acceleration", "torque") and
    ``joint`` its joint index, for error messages and utilization reports.
    """

    a: np.ndarray
    b: np.ndarray
    e: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    limit: tuple[str, ...]
    joint: tuple[int, ...]

    def __getstate__(self) -> dict:
        # a copy or a pickle (the re-timing process gets rows this way) drops the C kernel's addresses of these
        # arrays (``c_addresses``, set by ``rows_kernel``): they mean nothing in another process or for new arrays
        return {k: v for k, v in self.__dict__.items() if k != "c_addresses"}

    @functools.cached_property  # the rows' arrays never change; cached in the instance __dict__ (frozen is fine)
    def velocity_mask(self) -> np.ndarray:
        """(n_rows,) bool: the rows of joint velocity limits (x-only rows that make the AVC)."""
        return np.array([lim == "velocity" for lim in self.limit], dtype=bool)

    @staticmethod
    def stack(parts: list["Rows"]) -> "Rows":
        return Rows(
            a=np.hstack([p.a for p in parts]),
            b=np.hstack([p.b for p in parts]),
            e=np.hstack([p.e for p in parts]),
            lo=np.hstack([p.lo for p in parts]),
            hi=np.hstack([p.hi for p in parts]),
            limit=sum((p.limit for p in parts), ()),
            joint=sum((p.joint for p in parts), ()),
        )


class Constraint:
    """Base class. ``rows(points)`` gives the constraint rows on a grid."""

    limit: str = ""

    def rows(self, pts: PathPoints) -> Rows:  # pragma: no cover - abstract
        raise NotImplementedError

    def values(self, q, qd, qdd) -> np.ndarray:
        """The constrained quantity at trajectory samples (n, dof), e.g. joint velocity."""
        raise NotImplementedError

    def bounds(self) -> np.ndarray:
        """Per-joint symmetric bound (dof,) on ``values``: |value| ≤ bound."""
        raise NotImplementedError

    def utilization(self, q, qd, qdd) -> np.ndarray:
        """|value| / bound at each sample, (n, dof)."""
        return np.abs(self.values(q, qd, qdd)) / self.bounds()


class JointVelocityConstraint(Constraint):
    """|q̇_j| = |q'_j(s)|·ṡ ≤ v_j (rad/s); as rows: q'_j² · ṡ² ≤ v_j² (paper, eq. 11)."""

    limit = "velocity"

    def __init__(self, vmax: np.ndarray):
        self.vmax = np.asarray(vmax, dtype=float)

    def rows(self, pts: PathPoints) -> Rows:
        n, dof = pts.dq.shape
        zero = np.zeros((n, dof))
        return Rows(zero, pts.dq ** 2, zero, np.full((n, dof), -np.inf), np.broadcast_to(self.vmax ** 2, (n, dof)).copy(),
                    (self.limit,) * dof, tuple(range(dof)))

    def values(self, q, qd, qdd):
        return qd

    def bounds(self):
        return self.vmax


class JointAccelerationConstraint(Constraint):
    """|q̈_j| = |q'_j s̈ + q''_j ṡ²| ≤ α_j (rad/s², paper eq. 3)."""

    limit = "acceleration"

    def __init__(self, amax: np.ndarray):
        self.amax = np.asarray(amax, dtype=float)

    def rows(self, pts: PathPoints) -> Rows:
        n, dof = pts.dq.shape
        amax = np.broadcast_to(self.amax, (n, dof))
        return Rows(pts.dq, pts.ddq, np.zeros((n, dof)), -amax, amax.copy(), (self.limit,) * dof, tuple(range(dof)))

    def values(self, q, qd, qdd):
        return qdd

    def bounds(self):
        return self.amax


class JointTorqueConstraint(Constraint):
    """|τ_j| ≤ τmax_j (N·m) with τ = M(q)q̈ + C(q,q̇)q̇ + g(q) + F_c·sign(q̇) + F_v·q̇.

    Along the path (paper eqs. 4–8): τ = d(s)s̈ + c(s)ṡ² + g(s) + F_c sign(q'(s)) + F_v q'(s) ṡ,
    using ṡ ≥ 0 so sign(q̇) = sign(q'). Where q'_j = 0 the Coulomb term is taken at its
    worst sign on each side (static friction is anywhere in [−F_c, F_c]).
    d, c, g come from Pinocchio's RNEA in one batch.
    """

    limit = "torque"

    def __init__(self, model, tau_max: np.ndarray, coulomb: np.ndarray | None = None,
                 viscous: np.ndarray | None = None, inverse_dynamics: InverseDynamics | None = None):
        self.tau_max = np.asarray(tau_max, dtype=float)
        dof = len(self.tau_max)
        self.coulomb = np.zeros(dof) if coulomb is None else np.asarray(coulomb, dtype=float)
        self.viscous = np.zeros(dof) if viscous is None else np.asarray(viscous, dtype=float)
        self.dynamics = inverse_dynamics or InverseDynamics(model)

    @property
    def has_viscous(self) -> bool:
        return bool(np.any(self.viscous > 0))

    def rows(self, pts: PathPoints) -> Rows:
        n, dof = pts.dq.shape
        d, c, g = self.dynamics.path_coefficients(pts.q, pts.dq, pts.ddq)
        sign = np.sign(pts.dq)
        fc_hi = self.coulomb * np.where(sign == 0, 1.0, sign)    # worst case pushing τ up
        fc_lo = self.coulomb * np.where(sign == 0, -1.0, sign)   # worst case pushing τ down
        hi = self.tau_max - g - fc_hi
        lo = -self.tau_max - g - fc_lo
        return Rows(d, c, self.viscous * pts.dq, lo, hi, (self.limit,) * dof, tuple(range(dof)))

    def values(self, q, qd, qdd):
        return self.dynamics(q, qd, qdd) + self.coulomb * np.sign(qd) + self.viscous * qd

    def bounds(self):
        return self.tau_max
