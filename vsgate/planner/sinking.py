"""The velocity sinking (VS) algorithm on a grid (the paper's section 3, made exact).

State: x_i = ṡ(s_i)² at grid points s_0 < … < s_N. Between grid points s̈ is constant,
u_i = (x_{i+1} − x_i) / (2Δ_i), so x is linear in s on each segment (the paper's
"directional differentiation" A_p). Stages:

1. **AVC** from the x-only rows (joint velocity limits, eq. 11–12).
2. **ATC** from the acceleration and torque rows (eq. 13–16): the largest x at which the
   admissible s̈ interval is non-empty. ``atc="exact"`` computes it in closed form (pairwise
   intersection of the row bounds, a quadratic in ṡ when viscous friction is present);
   ``atc="scan"`` is the paper's Table 1 scan over ``scan_levels`` values of ṡ in
   [0, AVC].
3. **MMV** = min(AVC, ATC) (eq. 17).
4. **PMV** = min(MMV, V1, V2): V1 forward from rest at s_0 with the largest admissible
   s̈, V2 backward from rest at s_N with the smallest, each clipped by MMV. ``pmv="paper"``
   integrates each only until it meets the MMV and concatenates (the paper's Figure 4),
   leaving the MMV's own inadmissible slopes to the sinking; ``pmv="full"`` (default)
   integrates over the whole path, which leaves the sinking only the junctions.
5. **Sinking**: every segment whose s̈ leaves [A_min, A_max] gets its ending point lowered
   (s̈ too large, the paper's A_pm, step 5) or its starting point lowered (s̈ too small,
   A_pl, step 4), repeated until no segment violates. ``sinking="exact"`` lowers each
   offending point to exactly the largest admissible value (a root of a quadratic in
   ṡ); ``sinking="step"`` is the paper's "slightly down": ṡ × (1 − sink_step) per
   iteration. One iteration = one pass over all offending segments at once, as in the
   paper's steps 3–6; the count is reported.

Segment constraints: with ``discretization="collocation"`` (the paper) the rows of point i
hold for (u_i, x_i); with ``"interpolation"`` (default) also the rows of point i+1 hold for
(u_i, x_{i+1}), so the constant s̈ of a segment is admissible at both of its ends.

Every row, after multiplying by 2Δ_i, is an inequality in the two end points of a segment::

    p2·x_i + p1·√x_i + q2·x_{i+1} + q1·√x_{i+1} ≤ W

which is what the passes and the sinking work on (``SegmentRows``). Nothing divides by
the row's s̈ coefficient, so points where some q'_j = 0 need no special case.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vsgate.planner.constraints import Rows
from vsgate.errors import InfeasibleError, StuckError
from vsgate.planner import kernel as _kernel

#: relative tolerance of a segment inequality before it counts as violated
VIOLATION_TOL = 1e-9


@dataclass
class VsOptions:
    """Method options; ``VsOptions.paper()`` is the paper's variant."""

    atc: str = "exact"  # "exact" | "scan"
    sinking: str = "exact"  # "exact" | "step"
    discretization: str = "interpolation"  # "interpolation" | "collocation"
    scan_levels: int = 1000
    sink_step: float = 0.005
    pmv: str = "full"  # "full": V1, V2 over the whole path | "paper": each until it meets the MMV
    refine_rounds: int = 8  # re-splits of the caps that replace ṡ²-dominated rows (see SegmentRows.decouple)
    refine_tolerance: float = 1e-4  # stop re-splitting once a round gains less than this (relative duration)
    max_iterations: int = 100_000
    backend: str = "auto"  # "auto" (C kernel when built) | "c" | "python" (the reference)

    @classmethod
    def paper(cls) -> "VsOptions":
        return cls(atc="scan", sinking="step", discretization="collocation", pmv="paper")


@dataclass
class GridProfile:
    """The result on the grid. x = ṡ² (s-units²/s²); curves are ṡ (s-units/s)."""

    s: np.ndarray
    x: np.ndarray
    avc: np.ndarray
    atc: np.ndarray
    mmv: np.ndarray
    pmv: np.ndarray
    iterations: int
    sunk_points: int
    history: list[np.ndarray] = field(default_factory=list)
    refine_rounds: int = 0

    @property
    def sd(self) -> np.ndarray:
        return np.sqrt(self.x)

    def segment_accelerations(self) -> np.ndarray:
        return np.diff(self.x) / (2.0 * np.diff(self.s))

    def duration(self) -> float:
        return float(segment_durations(self.s, self.x).sum())


def segment_durations(s: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Δt_i = 2Δs_i / (ṡ_i + ṡ_{i+1}) for constant s̈ on each segment."""
    sd = np.sqrt(np.maximum(x, 0.0))
    denom = sd[:-1] + sd[1:]
    with np.errstate(divide="ignore"):
        return np.where(denom > 0, 2.0 * np.diff(s) / np.where(denom > 0, denom, 1.0), np.inf)


# ----------------------------------------------------------------------------------------------
# closed-form bound of one inequality

def max_x(rho: np.ndarray, gamma: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Largest x = y² ≥ 0 such that ρ − δ·y − γ·y² ≥ 0 holds for all y in [0, √x].

    Requires ρ ≥ 0 (the condition holds at rest); returns +inf where it holds for every y.
    """
    rho, gamma, delta = np.broadcast_arrays(np.asarray(rho, float), np.asarray(gamma, float), np.asarray(delta, float))
    if not delta.any():  # no viscous term: ρ − γ·x ≥ 0
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(gamma > 0, np.where(rho > 0, rho / np.where(gamma > 0, gamma, 1.0), 0.0), np.inf)
    y = np.full(rho.shape, np.inf)
    disc = delta * delta + 4.0 * gamma * rho
    sq = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        # gamma > 0: one non-negative root (the larger one)
        pos = gamma > 0
        stable = 2.0 * rho / (delta + sq)  # used where delta >= 0 (no cancellation)
        direct = (sq - delta) / (2.0 * gamma)  # used where delta < 0
        y = np.where(pos & (delta >= 0), np.where(rho > 0, stable, 0.0), y)
        y = np.where(pos & (delta < 0), direct, y)
        # gamma < 0: h is convex; the first positive root exists only if delta > 0 and disc >= 0
        neg = (gamma < 0) & (delta > 0) & (disc >= 0)
        y = np.where(neg, stable, y)
        # gamma == 0: linear
        lin = (gamma == 0) & (delta > 0)
        y = np.where(lin, rho / np.where(lin, delta, 1.0), y)
    return y * y


# ----------------------------------------------------------------------------------------------
# AVC, ATC

def _is_x_only(rows: Rows) -> np.ndarray:
    scale = 1.0 + np.abs(rows.b) + np.abs(rows.e)
    return np.abs(rows.a) <= 1e-12 * scale


def static_feasibility(rows: Rows, s: np.ndarray) -> None:
    """Rest must be admissible at every grid point: lo ≤ 0 ≤ hi for every row with s̈ = ṡ = 0.

    Otherwise (e.g. gravity alone exceeds a torque limit) raise InfeasibleError naming s and joint.
    """
    bad = (rows.lo > 0) | (rows.hi < 0)
    if np.any(bad):
        i, r = np.argwhere(bad)[0]
        side = rows.hi[i, r] if rows.hi[i, r] < 0 else rows.lo[i, r]
        raise InfeasibleError(
            f"infeasible at s = {s[i]:.6g}: holding the path at rest already violates the {rows.limit[r]} limit "
            f"of joint {rows.joint[r] + 1} (margin {side:.4g}); e.g. gravity alone exceeds the torque limit there")


def avc_atc_exact(rows: Rows, backend: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """(AVC², ATC²) per grid point from the rows, in closed form; +inf where unbounded."""
    if _kernel.use(backend):
        return _kernel.avc_atc(rows)
    x_only = _is_x_only(rows)
    n, m = rows.a.shape
    # x-only rows: hi − e·y − b·y² ≥ 0 and −lo + e·y + b·y² ≥ 0
    with np.errstate(invalid="ignore"):
        up = np.where(x_only, max_x(np.where(np.isfinite(rows.hi), rows.hi, 0.0), rows.b, rows.e), np.inf)
        up = np.where(np.isfinite(rows.hi), up, np.inf)
        dn = np.where(x_only & np.isfinite(rows.lo), max_x(np.where(np.isfinite(rows.lo), -rows.lo, 0.0), -rows.b, -rows.e), np.inf)
    is_vel = np.array([lim == "velocity" for lim in rows.limit])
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
    is_vel = np.array([lim == "velocity" for lim in rows.limit])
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


# ----------------------------------------------------------------------------------------------
# segment inequalities

@dataclass
class SegmentRows:
    """Inequalities p2·x_i + p1·y_i + q2·x_{i+1} + q1·y_{i+1} ≤ W, each (N, K); y = √x.

    ``upper`` marks rows that came from an upper bound on s̈ (too large s̈ violates them:
    the paper lowers the segment's ending point); the others from a lower bound.
    """

    p2: np.ndarray
    p1: np.ndarray
    q2: np.ndarray
    q1: np.ndarray
    W: np.ndarray
    upper: np.ndarray  # (K,) bool
    row: np.ndarray  # (K,) index into the point rows, for messages
    viscous: bool
    caps: np.ndarray  # (N+1,) caps on x that replace the coupled rows (see ``decouple``)

    @classmethod
    def build(cls, rows: Rows, s: np.ndarray, discretization: str, mid_rows: Rows | None = None,
              mmv: np.ndarray | None = None, backend: str = "auto") -> "SegmentRows":
        """Inequalities of every segment from the point rows (and the midpoint rows, if given).

        ``mid_rows`` (N, m) are the rows at the segment midpoints, where ṡ² is
        (x_i + x_{i+1}) / 2 and s̈ the segment's u_i: with them the profile is admissible
        between grid points too, not only at them (velocity rows included).
        """
        if discretization not in ("interpolation", "collocation"):
            raise ValueError(f"unknown discretization {discretization!r}")
        if mmv is not None and _kernel.use(backend):
            f = _kernel.build_segments(rows, s, discretization == "interpolation", mid_rows, mmv)
            viscous = bool(np.any(rows.e != 0)) or (mid_rows is not None and bool(np.any(mid_rows.e != 0)))
            out = cls(f["p2"], f["p1"], f["q2"], f["q1"], f["W"], f["upper"], f["row"], viscous, f["caps"])
            if len(f["coupled"][0]):
                out._coupled = f["coupled"]
            return out
        out = cls._build(rows, s, discretization, mid_rows)
        out.decouple(mmv, rows)
        return out

    @classmethod
    def _build(cls, rows: Rows, s: np.ndarray, discretization: str, mid_rows: Rows | None) -> "SegmentRows":
        keep = np.array([lim != "velocity" for lim in rows.limit])
        idx = np.nonzero(keep)[0]
        a, b, e, lo, hi = (arr[:, keep] for arr in (rows.a, rows.b, rows.e, rows.lo, rows.hi))
        two_d = 2.0 * np.diff(s)[:, None]
        # rows of the left point, evaluated with (u_i, x_i); times 2Δ:
        # a·(x_{i+1} − x_i) + 2Δ·b·x_i + 2Δ·e·y_i ≤ 2Δ·hi   and the mirrored lower side
        aL, bL, eL, loL, hiL = a[:-1], b[:-1], e[:-1], lo[:-1], hi[:-1]
        zero = np.zeros_like(aL)
        p2 = [two_d * bL - aL, aL - two_d * bL]
        p1 = [two_d * eL, -two_d * eL]
        q2 = [aL, -aL]
        q1 = [zero, zero]
        W = [two_d * hiL, -two_d * loL]
        upper = [np.ones(len(idx), bool), np.zeros(len(idx), bool)]
        rix = [idx, idx]
        if discretization == "interpolation":
            aR, bR, eR, loR, hiR = a[1:], b[1:], e[1:], lo[1:], hi[1:]
            p2 += [-aR, aR]
            p1 += [zero, zero]
            q2 += [aR + two_d * bR, -aR - two_d * bR]
            q1 += [two_d * eR, -two_d * eR]
            W += [two_d * hiR, -two_d * loR]
            upper += [np.ones(len(idx), bool), np.zeros(len(idx), bool)]
            rix += [idx, idx]
        elif discretization != "collocation":
            raise ValueError(f"unknown discretization {discretization!r}")
        viscous = bool(np.any(e != 0))
        if mid_rows is not None:
            # a·(x_{i+1} − x_i) + Δ·b·(x_i + x_{i+1}) + Δ·e·(y_i + y_{i+1}) ≤ 2Δ·hi, and mirrored
            aM, bM, eM, loM, hiM = mid_rows.a, mid_rows.b, mid_rows.e, mid_rows.lo, mid_rows.hi
            half = 0.5 * two_d
            up_ok, lo_ok = np.isfinite(hiM), np.isfinite(loM)
            p2 += [np.where(up_ok, half * bM - aM, 0.0), np.where(lo_ok, aM - half * bM, 0.0)]
            q2 += [np.where(up_ok, aM + half * bM, 0.0), np.where(lo_ok, -aM - half * bM, 0.0)]
            p1 += [np.where(up_ok, half * eM, 0.0), np.where(lo_ok, -half * eM, 0.0)]
            q1 += [np.where(up_ok, half * eM, 0.0), np.where(lo_ok, -half * eM, 0.0)]
            W += [np.where(up_ok, two_d * hiM, 1.0), np.where(lo_ok, -two_d * loM, 1.0)]
            m = aM.shape[1]
            upper += [np.ones(m, bool), np.zeros(m, bool)]
            rix += [np.arange(m), np.arange(m)]
            viscous = viscous or bool(np.any(eM != 0))
        return cls(np.hstack(p2), np.hstack(p1), np.hstack(q2), np.hstack(q1), np.hstack(W),
                   np.concatenate(upper), np.concatenate(rix), viscous, np.full(len(s), np.inf))

    _coupled: tuple = ()

    @property
    def has_coupled(self) -> bool:
        return bool(self._coupled)

    def coupled_caps(self, Mi: np.ndarray, Mj: np.ndarray) -> np.ndarray:
        """Caps (N+1,) replacing the coupled inequalities, split in the ratio of the estimates.

        Mi, Mj: the estimate of x at the starting and ending point of each coupled entry
        (per entry, or per grid point when given as an (N+1,) profile, see ``refine``).
        """
        seg, W, p2, q2, p1, q1 = self._coupled
        lam = max_x(W, p2 * Mi + q2 * Mj, p1 * np.sqrt(Mi) + q1 * np.sqrt(Mj))
        caps = np.full(self.W.shape[0] + 1, np.inf)
        with np.errstate(invalid="ignore"):  # an end estimated at rest stays at rest (no inf·0)
            np.minimum.at(caps, seg, np.where(Mi > 0, lam * Mi, 0.0))
            np.minimum.at(caps, seg + 1, np.where(Mj > 0, lam * Mj, 0.0))
        return caps

    def refined_caps(self, x: np.ndarray) -> np.ndarray:
        """Caps split in the ratio of a feasible profile x: every cap ≥ x, so re-solving never loses."""
        seg = self._coupled[0]
        return self.coupled_caps(x[seg], x[seg + 1])

    @staticmethod
    def _own_bound(rows: Rows, pt: np.ndarray, r: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """ṡ²-only bound of point row r at grid point pt on the given side (+inf if none)."""
        b, e, lo, hi = rows.b[pt, r], rows.e[pt, r], rows.lo[pt, r], rows.hi[pt, r]
        with np.errstate(invalid="ignore", divide="ignore"):
            up = np.where(b > 0, max_x(np.maximum(np.nan_to_num(hi, posinf=0.0), 0.0), b, e), np.inf)
            dn = np.where(b < 0, max_x(np.maximum(np.nan_to_num(-lo, posinf=0.0), 0.0), -b, -e), np.inf)
        return np.where(upper, up, dn)

    def decouple(self, mmv: np.ndarray | None = None, rows: Rows | None = None) -> None:
        """Make every inequality monotone so that the feasible profiles form a lattice.

        An inequality with p2 > 0 and q2 > 0 (raising either end tightens it) appears where a
        row is dominated by its ṡ² term, |b| > |a| / 2Δ, e.g. where q'_j crosses zero and the
        joint's acceleration is ≈ q''_j ṡ². Such a row couples the two ends the wrong way: a
        forward pass would zig-zag and the sinking would have no greatest solution to reach.
        It is replaced by caps (x_i, x_{i+1}) ≤ λ·(M_i, M_{i+1}) that imply it, λ the largest
        factor for which the inequality holds at the caps. M estimates where x will be at the
        two grid points: the smaller of the pointwise MMV and the row's own ṡ²-only bound
        (hi/b, what the row becomes as its s̈ coefficient vanishes), so the caps follow the
        curve that really binds and the loss is of second order in Δ (without either: equal caps).
        An inequality with p2 ≤ 0 and q2 ≤ 0 (and p1, q1 ≤ 0) holds for all x ≥ 0 given W ≥ 0
        (rest is admissible) and is dropped.
        """
        coupled = (self.p2 > 0) & (self.q2 > 0)
        slack = (self.p2 <= 0) & (self.q2 <= 0) & (self.p1 <= 0) & (self.q1 <= 0) & (self.W >= 0)
        seg, k = np.nonzero(coupled)
        if seg.size:
            W = np.maximum(self.W[seg, k], 0.0)
            p2, q2, p1, q1 = self.p2[seg, k], self.q2[seg, k], self.p1[seg, k], self.q1[seg, k]
            Mi = np.ones(seg.size) if mmv is None else mmv[seg]
            Mj = np.ones(seg.size) if mmv is None else mmv[seg + 1]
            ok = np.isfinite(Mi) & np.isfinite(Mj) & (Mi > 0) & (Mj > 0)
            Mi, Mj = np.where(ok, Mi, 1.0), np.where(ok, Mj, 1.0)
            if rows is not None:
                r, up = self.row[k], self.upper[k]
                Xi, Xj = self._own_bound(rows, seg, r, up), self._own_bound(rows, seg + 1, r, up)
                good = np.isfinite(Xi) & np.isfinite(Xj) & (Xi > 0) & (Xj > 0)
                # x never exceeds the MMV: the smaller of the two is the better estimate of x
                Mi = np.where(good, np.where(ok, np.minimum(Xi, Mi), Xi), Mi)
                Mj = np.where(good, np.where(ok, np.minimum(Xj, Mj), Xj), Mj)
            self._coupled = (seg, W, p2, q2, p1, q1)
            self.caps = self.coupled_caps(Mi, Mj)
        neutral = coupled | slack
        for arr in (self.p2, self.p1, self.q2, self.q1):
            arr[neutral] = 0.0
        self.W[neutral] = 1.0

    # --- evaluation on a subset of segments
    def lhs(self, seg: np.ndarray, x: np.ndarray) -> np.ndarray:
        xi, xj = x[seg][:, None], x[seg + 1][:, None]
        out = self.p2[seg] * xi + self.q2[seg] * xj
        if self.viscous:
            out = out + self.p1[seg] * np.sqrt(xi) + self.q1[seg] * np.sqrt(xj)
        return out

    def violation(self, seg: np.ndarray, x: np.ndarray) -> np.ndarray:
        """(len(seg), K) bool: inequality violated beyond the relative tolerance."""
        lhs = self.lhs(seg, x)
        xi, xj = x[seg][:, None], x[seg + 1][:, None]
        scale = np.abs(self.W[seg]) + np.abs(self.p2[seg]) * xi + np.abs(self.q2[seg]) * xj
        return lhs - self.W[seg] > VIOLATION_TOL * scale

    def rho_forward(self, seg, x):
        """W − p2·x_i − p1·y_i: the budget left for the ending point of each segment."""
        xi = x[seg][:, None]
        r = self.W[seg] - self.p2[seg] * xi
        return r - self.p1[seg] * np.sqrt(xi) if self.viscous else r

    def rho_backward(self, seg, x):
        """W − q2·x_{i+1} − q1·y_{i+1}: the budget left for the starting point."""
        xj = x[seg + 1][:, None]
        r = self.W[seg] - self.q2[seg] * xj
        return r - self.q1[seg] * np.sqrt(xj) if self.viscous else r

    def forward_bound(self, seg, x) -> np.ndarray:
        """Largest x_{i+1} the inequalities allow given x_i (per segment; +inf if none binds)."""
        rho = self.rho_forward(seg, x)
        b = np.where(rho >= 0, max_x(np.maximum(rho, 0.0), self.q2[seg], self.q1[seg]), np.inf)
        return b.min(axis=1)

    def backward_bound(self, seg, x) -> np.ndarray:
        """Largest x_i the inequalities allow given x_{i+1}."""
        rho = self.rho_backward(seg, x)
        b = np.where(rho >= 0, max_x(np.maximum(rho, 0.0), self.p2[seg], self.p1[seg]), np.inf)
        return b.min(axis=1)


# ----------------------------------------------------------------------------------------------
# PMV and sinking

def forward_pass(seg_rows: SegmentRows, cap: np.ndarray, x0: float, backend: str = "auto",
                 stop_at_cap: bool = False) -> np.ndarray:
    """V1: from x_0 = x0, each x_{i+1} as large as segment i and the cap allow.

    With ``stop_at_cap`` the integration ends where it first meets the cap (the paper's V1,
    concatenated with the MMV); otherwise it runs over the whole path.
    """
    x = cap.copy()
    x[0] = min(x0, cap[0])
    if _kernel.use(backend):
        return _kernel.forward_pass(seg_rows, x, stop_at_cap)
    for i in range(len(x) - 1):
        b = seg_rows.forward_bound(np.array([i]), x)[0]
        if b < x[i + 1]:
            x[i + 1] = b
        elif stop_at_cap:
            break
    return x


def backward_pass(seg_rows: SegmentRows, cap: np.ndarray, xN: float, backend: str = "auto",
                  stop_at_cap: bool = False) -> np.ndarray:
    """V2: from x_N = xN backwards, each x_i as large as segment i and the cap allow."""
    x = cap.copy()
    x[-1] = min(xN, cap[-1])
    if _kernel.use(backend):
        return _kernel.backward_pass(seg_rows, x, stop_at_cap)
    for i in range(len(x) - 2, -1, -1):
        b = seg_rows.backward_bound(np.array([i]), x)[0]
        if b < x[i]:
            x[i] = b
        elif stop_at_cap:
            break
    return x


def sink(seg_rows: SegmentRows, x: np.ndarray, options: VsOptions, history: list | None = None) -> tuple[np.ndarray, int, int]:
    """Iterative velocity sinking until every segment's s̈ is admissible at its ends.

    Returns (x, iterations, number of distinct points lowered).
    """
    if options.sinking == "exact" and history is None and _kernel.use(options.backend):
        return _kernel.sink(seg_rows, x.copy(), options.max_iterations)
    x = x.copy()
    n_seg = len(x) - 1
    active = np.arange(n_seg)
    lowered = np.zeros(len(x), bool)
    iterations = 0
    while active.size:
        viol = seg_rows.violation(active, x)
        bad_seg = viol.any(axis=1)
        if not bad_seg.any():
            break
        iterations += 1
        if iterations > options.max_iterations:
            raise InfeasibleError(f"velocity sinking did not converge in {options.max_iterations} iterations")
        segs = active[bad_seg]
        v = viol[bad_seg]
        new = x.copy()
        rho_b = seg_rows.rho_backward(segs, x)
        rho_f = seg_rows.rho_forward(segs, x)
        p2, q2 = seg_rows.p2[segs], seg_rows.q2[segs]
        # which end to lower for each violated inequality (paper steps 4 and 5): s̈ too large ->
        # the ending point; s̈ too small -> the starting point; the other end where that cannot help
        can_b = (p2 > 0) & (rho_b >= 0)
        can_f = q2 > 0
        use_f = v & can_f & (seg_rows.upper[None, :] | ~can_b)
        use_b = v & ~use_f & can_b
        stuck = v & ~use_f & ~use_b
        if stuck.any():
            r = np.argwhere(stuck)[0]
            raise StuckError(int(segs[r[0]]), int(seg_rows.row[r[1]]))
        if options.sinking == "exact":  # lower to exactly the largest admissible value
            bf = np.where(use_f, np.where(rho_f >= 0, max_x(np.maximum(rho_f, 0.0), q2, seg_rows.q1[segs]), 0.0),
                          np.inf).min(axis=1)
            bb = np.where(use_b, max_x(np.maximum(rho_b, 0.0), p2, seg_rows.p1[segs]), np.inf).min(axis=1)
        else:  # the paper's "slightly down": ṡ × (1 − sink_step)
            f2 = (1.0 - options.sink_step) ** 2
            bf = np.where(use_f.any(axis=1), x[segs + 1] * f2, np.inf)
            bb = np.where(use_b.any(axis=1), x[segs] * f2, np.inf)
        np.minimum.at(new, segs + 1, bf)
        np.minimum.at(new, segs, bb)
        changed = np.nonzero(new < x)[0]
        lowered[changed] = True
        x = new
        if history is not None:
            history.append(x.copy())
        # segments touching a changed point
        touch = np.unique(np.concatenate([changed - 1, changed]))
        active = touch[(touch >= 0) & (touch < n_seg)]
    return x, iterations, int(lowered.sum())


class VelocitySinking:
    """The algorithm object (toppra style): rows on a grid + options; ``run(cap)`` solves.

    AVC, ATC and the segment inequalities are computed once; ``run`` can be called again
    with a lower cap (the planner's repair of between-grid-point excess) at the cost of the
    passes and the sinking only.
    """

    def __init__(self, rows: Rows, s: np.ndarray, options: VsOptions, x_start: float = 0.0, x_end: float = 0.0,
                 mid_rows: Rows | None = None):
        self.rows, self.s, self.options = rows, s, options
        self.x_start, self.x_end = x_start, x_end
        static_feasibility(rows, s)
        if mid_rows is not None:
            static_feasibility(mid_rows, 0.5 * (s[:-1] + s[1:]))
        avc, atc_exact = avc_atc_exact(rows, options.backend)
        if options.atc == "scan":
            finite = np.isfinite(avc)
            sd_max = np.sqrt(np.where(finite, avc, np.max(avc[finite]) if finite.any() else 1.0))
            atc = atc_scan(rows, sd_max, options.scan_levels)
        elif options.atc == "exact":
            atc = atc_exact
        else:
            raise ValueError(f"unknown atc method {options.atc!r}")
        self.avc, self.atc = avc, atc
        self.mmv = np.minimum(avc, atc)
        if not np.all(np.isfinite(self.mmv)):
            i = int(np.argmin(np.isfinite(self.mmv)))
            raise InfeasibleError(f"no velocity limit binds at s = {s[i]:.6g}: the path does not move any joint there")
        self.seg_rows = SegmentRows.build(rows, s, options.discretization, mid_rows, self.mmv, options.backend)

    def run(self, cap: np.ndarray | None = None, keep_history: bool = False) -> GridProfile:
        """Solve; with coupled rows, re-split their caps by the solution until it stops improving.

        Each re-split gives caps ≥ the current solution (it satisfies the coupled rows), so the
        next solution is at least as fast: the rounds only ever gain (``refine_rounds``).
        """
        base = self.mmv if cap is None else np.minimum(self.mmv, cap)
        best = self._run(np.minimum(base, self.seg_rows.caps), keep_history)
        if not self.seg_rows.has_coupled:
            return best
        t_best = best.duration()
        for r in range(1, self.options.refine_rounds + 1):
            cand = self._run(np.minimum(base, self.seg_rows.refined_caps(best.x)), keep_history)
            t = cand.duration()
            if not t < t_best * (1 - 1e-9):
                break
            gain = 1 - t / t_best
            cand.refine_rounds = r
            best, t_best = cand, t
            if gain < self.options.refine_tolerance:
                break
        return best

    def _describe_row(self, segment: int, row: int) -> str:
        s = self.s
        return (f"between s = {s[segment]:.6g} and s = {s[segment + 1]:.6g} the {self.rows.limit[row]} limit of joint "
                f"{self.rows.joint[row] + 1} cannot be met by lowering the path velocity; use a finer grid")

    def _check_moving(self, g: GridProfile) -> GridProfile:
        """Refuse a profile that stops inside the path (a degenerate result of a coarse grid)."""
        inner = g.x[1:-1]
        scale = max(float(np.max(g.x)), 1e-300)
        if inner.size and (np.min(inner) <= 1e-12 * scale or not np.isfinite(g.duration())):
            i = int(np.argmin(inner)) + 1
            raise InfeasibleError(f"the velocity profile comes to rest inside the path at s = {self.s[i]:.6g} "
                                  f"(ṡ = {np.sqrt(max(g.x[i], 0.0)):.3g}); the grid is too coarse for these limits "
                                  f"there: use more grid segments")
        return g

    def _run(self, mmv: np.ndarray, keep_history: bool) -> GridProfile:
        try:
            return self._check_moving(self._run_once(mmv, keep_history))
        except StuckError as exc:
            raise InfeasibleError(self._describe_row(exc.segment, exc.row)) from None

    def _run_once(self, mmv: np.ndarray, keep_history: bool) -> GridProfile:
        stop = self.options.pmv == "paper"
        v1 = forward_pass(self.seg_rows, mmv, self.x_start, self.options.backend, stop)
        v2 = backward_pass(self.seg_rows, mmv, self.x_end, self.options.backend, stop)
        pmv = np.minimum(mmv, np.minimum(v1, v2))
        history: list[np.ndarray] | None = [pmv.copy()] if keep_history else None
        x, iterations, sunk = sink(self.seg_rows, pmv, self.options, history)
        return GridProfile(s=self.s, x=x, avc=np.sqrt(self.avc), atc=np.sqrt(self.atc), mmv=np.sqrt(mmv),
                           pmv=np.sqrt(pmv), iterations=iterations, sunk_points=sunk, history=history or [])


def solve(rows: Rows, s: np.ndarray, options: VsOptions, x_start: float = 0.0, x_end: float = 0.0,
          cap: np.ndarray | None = None, keep_history: bool = False) -> GridProfile:
    """Run all VS stages on point rows over grid s. ``cap`` optionally lowers the MMV further."""
    return VelocitySinking(rows, s, options, x_start, x_end).run(cap, keep_history)
