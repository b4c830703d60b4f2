"""Batched rigid-body dynamics with Pinocchio.

Joint torques τ (N·m) from q (rad), q̇ (rad/s), q̈ (rad/s²) for many configurations at
once with ``pin.rneaInParallel``; gravity is the model's (base frame, −z, 9.81 m/s²
unless the URDF says otherwise). Arrays are row-major ``(n, dof)`` at this interface.
"""
from __future__ import annotations

import numpy as np


class InverseDynamics:
    """τ = M(q) q̈ + C(q, q̇) q̇ + g(q), evaluated in batches."""

    def __init__(self, model, threads: int | None = None):
        import pinocchio as pin

        self._pin = pin
        self.model = model
        # one thread by default: on a 2-core controller the other core belongs to the servo cycle, and
        # a second RNEA thread competing for it costs more than it saves (see tools/bench_planner.py)
        self.threads = threads or 1
        self._pool = pin.ModelPool(model, self.threads)
        # the path coefficients in one C sweep per point where the kernel covers the model (vsgate.planner.constraint.rnea);
        # Pinocchio otherwise, and for more than one thread
        from vsgate.planner.constraint.rnea import RneaKernel

        self._coefficients = RneaKernel.of(model) if self.threads == 1 else None

    def __call__(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """q, qd, qdd of shape (n, dof) -> τ of shape (n, dof)."""
        q = np.asfortranarray(np.asarray(q, dtype=float).T)
        qd = np.asfortranarray(np.asarray(qd, dtype=float).T)
        qdd = np.asfortranarray(np.asarray(qdd, dtype=float).T)
        return np.asarray(self._pin.rneaInParallel(self.threads, self._pool, q, qd, qdd)).T

    def path_coefficients(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray):
        """Coefficients of τ(s) = d(s)·s̈ + c(s)·ṡ² + g(s) along a path (paper eqs. 5–7).

        q = q(s), dq = q'(s), ddq = q''(s), each (n, dof). Returns (d, c, g), each (n, dof):
        g = RNEA(q, 0, 0), d = RNEA(q, 0, q') − g = M q', c = RNEA(q, q', q'') − g = M q'' + C(q, q') q'.
        """
        if self._coefficients is not None:
            return self._coefficients(q, dq, ddq)
        n = len(q)
        zero = np.zeros_like(q)
        tau = self(np.concatenate([q, q, q]), np.concatenate([zero, zero, dq]), np.concatenate([zero, dq, ddq]))
        g = tau[:n]
        return tau[n:2 * n] - g, tau[2 * n:] - g, g
