"""Segment inequalities: every limit row of a segment as one inequality in its two end points.

With s̈ constant on segment i, u_i = (x_{i+1} − x_i) / (2Δ_i) and x = ṡ² linear in s, every row
(times 2Δ_i) becomes::

    p2·x_i + p1·√x_i + q2·x_{i+1} + q1·√x_{i+1} ≤ W

``SegmentRows`` holds them, (N, K) arrays, built from the point rows (``discretization``:
"collocation" = the rows of point i at (u_i, x_i), the paper; "interpolation" = also the rows of
point i+1 at (u_i, x_{i+1})) and the midpoint rows; ``decouple`` replaces the ṡ²-dominated rows by
caps. The evaluation helpers (budgets, bounds of one end given the other, violation) are what the
passes and the sinking use. Nothing divides by a row's s̈ coefficient, so points where some
q'_j = 0 need no special case.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vsgate.planner.vs.bounds import max_x
from vsgate.planner.constraint.constraints import Rows

#: relative tolerance of a segment inequality before it counts as violated
VIOLATION_TOL = 1e-9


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
              mmv: np.ndarray | None = None) -> "SegmentRows":
        """Inequalities of every segment from the point rows (and the midpoint rows, if given).

        ``mid_rows`` (N, m) are the rows at the segment midpoints, where ṡ² is
        (x_i + x_{i+1}) / 2 and s̈ the segment's u_i: with them the profile is admissible
        between grid points too, not only at them (velocity rows included). The Python
        reference of the C kernel's ``vs_build``.
        """
        if discretization not in ("interpolation", "collocation"):
            raise ValueError(f"unknown discretization {discretization!r}")
        out = cls._build(rows, s, discretization, mid_rows)
        out.decouple(mmv, rows)
        return out

    @classmethod
    def _build(cls, rows: Rows, s: np.ndarray, discretization: str, mid_rows: Rows | None) -> "SegmentRows":
        keep = ~rows.velocity_mask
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
        caps = np.full(len(self.caps), np.inf)  # N + 1; not W's shape: C-built rows would build W for it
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
