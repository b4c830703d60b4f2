"""The jerk stage in a rescaled path parameter σ = (s − s_0)/c, c ≈ the path's length: well-conditioned numbers.

A tiny move (a 1e-7 rad joint move) has ṡ² ~ 1e-12 and grid steps ~ 1e-10 in s: HiGHS's absolute tolerances
(~1e-7) and the kernel's 1e-300 floors then decide, not the rows. In σ ∈ [0, 1] the same problem reads
(q(σ) = q(s_0 + c·σ)):

    d^k q/dσ^k = c^k · d^k q/ds^k,   σ̇² = ṡ²/c²,   σ̈ = s̈/c,   a·s̈ + b·ṡ² + e·ṡ = (c·a)·σ̈ + (c²·b)·σ̇² + (c·e)·σ̇

so rows scale their coefficients (a, b, e) by (c, c², c) and keep their bounds; joint jerk limits are unchanged.
Times are the same in both parameters, so a profile found in σ maps back exactly: x = c²·x_σ, u = c·u_σ.
"""
from __future__ import annotations

import numpy as np

from vsgate.planner.constraint.constraints import Rows


class ScaledPath:
    """path in σ = (s − s0)/c: derivatives of order k times c^k (the interface of the planner's paths)."""

    def __init__(self, path, s0: float, c: float):
        self.path, self.s0, self.c = path, float(s0), float(c)
        self.path_interval = np.array([0.0, (float(path.path_interval[1]) - self.s0) / self.c]) \
            if hasattr(path, "path_interval") else None

    def _s(self, sigma):
        return self.s0 + self.c * np.asarray(sigma, dtype=float)

    def __call__(self, sigma, order: int = 0) -> np.ndarray:
        return self.path(self._s(sigma), order) * self.c ** order

    def derivatives(self, sigma, orders=(0, 1, 2)) -> tuple[np.ndarray, ...]:
        shared = getattr(self.path, "derivatives", None)
        ss = self._s(sigma)
        vals = shared(ss, tuple(orders)) if shared is not None else tuple(self.path(ss, k) for k in orders)
        return tuple(v * self.c ** k for v, k in zip(vals, orders))


def scaled_rows(rows: Rows, c: float) -> Rows:
    """rows in σ: coefficients (a, b, e) × (c, c², c), bounds unchanged."""
    return Rows(rows.a * c, rows.b * (c * c), rows.e * c, rows.lo, rows.hi, rows.limit, rows.joint)


def scale_of(s: np.ndarray) -> float:
    """c: the power of two nearest the grid's length (1 where it has none). A power of two scales every number
    exactly, so the rescaled problem is the same one bit for bit, but for the kernel's absolute floors (1e-300)
    and HiGHS's absolute tolerances, which are what the scaling is for."""
    length = float(s[-1] - s[0])
    return float(2.0 ** np.round(np.log2(length))) if np.isfinite(length) and length > 0 else 1.0
