"""The limit curves of the (s, ṡ) plane at each grid point: AVC, ATC (paper, eq. 11–17).

* AVC² from the x-only rows of the joint velocity limits (eq. 11–12);
* ATC² from the acceleration and torque rows (eq. 13–16): the largest x = ṡ² at which the
  admissible s̈ interval is non-empty, in closed form (``avc_atc``: pairwise intersection of the
  row bounds, a quadratic in ṡ with viscous friction) or by the paper's Table 1 scan (``atc_scan``);
* ``static_feasibility``: rest must be admissible at every point.

Units: x in s-units²/s², rows as in ``vsgate.planner.constraint.constraints``. ``avc_atc`` is the Python
reference of the C kernel's ``vs_avc_atc``.
"""
from __future__ import annotations

import numpy as np

from vsgate.errors import InfeasibleError
from vsgate.planner.vs.bounds import max_x
from vsgate.planner.constraint.constraints import Rows


def _is_x_only(rows: Rows) -> np.ndarray:
    scale = 1.0 + np.abs(rows.b) + np.abs(rows.e)
    return np.abs(rows.a) <= 1e-12 * scale


def static_feasibility(rows: Rows, s: np.ndarray) -> None:
    """Rest must be admissible at every grid point: lo ≤ 0 ≤ hi for every row with s̈ = ṡ = 0.

    Otherwise (e.g. gravity alone exceeds a torque limit) raise InfeasibleError naming s and joint.
    """
    if not (rows.lo.max(initial=-np.inf) > 0 or rows.hi.min(initial=np.inf) < 0):
        return  # the common case in two reductions; where it fails, find the first point and row
    bad = (rows.lo > 0) | (rows.hi < 0)
    if np.any(bad):
        i, r = np.argwhere(bad)[0]
        side = rows.hi[i, r] if rows.hi[i, r] < 0 else rows.lo[i, r]
        raise InfeasibleError(
            f"infeasible at s = {s[i]:.6g}: holding the path at rest already violates the {rows.limit[r]} limit "
            f"of joint {rows.joint[r] + 1} (margin {side:.4g}); e.g. gravity alone exceeds the torque limit there")


def avc_atc(rows: Rows) -> tuple[np.ndarray, np.ndarray]:
    """(AVC², ATC²) per grid point from the rows, in closed form; +inf where unbounded (the Python reference)."""
    x_only = _is_x_only(rows)
    n, m = rows.a.shape
    # x-only rows: hi − e·y − b·y² ≥ 0 and −lo + e·y + b·y² ≥ 0
    with np.errstate(invalid="ignore"):
        up = np.where(x_only, max_x(np.where(np.isfinite(rows.hi), rows.hi, 0.0), rows.b, rows.e), np.inf)
        up = np.where(np.isfinite(rows.hi), up, np.inf)
        dn = np.where(x_only & np.isfinite(rows.lo), max_x(np.where(np.isfinite(rows.lo), -rows.lo, 0.0), -rows.b, -rows.e), np.inf)
    is_vel = rows.velocity_mask
    xo_bound = np.minimum(up, dn)
    avc = np.min(np.where(is_vel, xo_bound, np.inf), axis=1) if m else np.full(n, np.inf)
    atc = np.min(np.where(is_vel, np.inf, xo_bound), axis=1) if m else np.full(n, np.inf)

    # rows with s̈ coefficient: normalise to s̈ + β·x + ε·y ∈ [L, H]
    act = ~x_only & ~is_vel[None, :]
    a = np.where(act, rows.a, 1.0)
    flip = a < 0
    beta = rows.b / a
    eps = rows.e / a
    L = np.where(flip, rows.hi / a, rows.lo / a)
    H = np.where(flip, rows.lo / a, rows.hi / a)
    # inactive rows: make them never binding
    L = np.where(act, L, -np.inf)
    H = np.where(act, H, np.inf)
    beta = np.where(act, beta, 0.0)
    eps = np.where(act, eps, 0.0)
    # pair (j upper, k lower): (H_j − L_k) − (β_j − β_k)·x − (ε_j − ε_k)·y ≥ 0
    rho = H[:, :, None] - L[:, None, :]
    gamma = beta[:, :, None] - beta[:, None, :]
    delta = eps[:, :, None] - eps[:, None, :]
    finite = np.isfinite(rho)
    with np.errstate(invalid="ignore"):
        pair = max_x(np.where(finite, np.maximum(rho, 0.0), 0.0), gamma, delta)
    pair = np.where(finite, pair, np.inf)
    atc = np.minimum(atc, pair.reshape(n, -1).min(axis=1))
    return avc, atc


def atc_scan(rows: Rows, sd_max: np.ndarray, levels: int) -> np.ndarray:
    """The paper's Table 1: ATC² by scanning ṡ ∈ linspace(0, sd_max, levels) at each point.

    ATC is the last scanned ṡ at which the admissible s̈ interval is still non-empty (the
    paper's δ = 0). ``sd_max`` (per point) is the scan's upper end, the paper's ṡ_max(n).
    """
    n, m = rows.a.shape
    is_vel = rows.velocity_mask
    keep = ~is_vel
    a, b, e, lo, hi = (arr[:, keep] for arr in (rows.a, rows.b, rows.e, rows.lo, rows.hi))
    x_only = np.abs(a) <= 1e-12 * (1.0 + np.abs(b) + np.abs(e))
    out = np.empty(n)
    frac = np.linspace(0.0, 1.0, levels)
    for i in range(n):
        sd = frac * sd_max[i]
        x = sd * sd
        mid = b[i] * x[:, None] + e[i] * sd[:, None]  # (levels, rows)
        rlo = lo[i] - mid
        rhi = hi[i] - mid
        ai = np.where(x_only[i], 1.0, a[i])
        u_hi = np.where(x_only[i], np.inf, np.where(ai > 0, rhi / ai, rlo / ai)).min(axis=1)
        u_lo = np.where(x_only[i], -np.inf, np.where(ai > 0, rlo / ai, rhi / ai)).max(axis=1)
        ok = (u_lo <= u_hi) & np.all(~x_only[i] | ((rlo <= 0) & (rhi >= 0)), axis=1)
        # the first level where the interval closes ends the scan
        first_bad = np.argmin(ok) if not ok.all() else levels
        out[i] = x[max(first_bad - 1, 0)]
    return out
