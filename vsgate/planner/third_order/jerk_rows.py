"""The linear rows of the jerk-limited LP (``vsgate.planner.third_order.jerk``), as flat arrays.

Variables z = (u_1 … u_{N−1}, x_1 … x_{N−1}): s̈ and ṡ² at the inner grid points (u_0 = u_N = 0,
x_0 = x_N = 0). At a fraction f of each segment, (s̈, ṡ², path-jerk factor k) are linear in at most
four variables, u_i, u_{i+1}, x_i, x_{i+1} (``PointMap``). Every row is α·s̈ + β·ṡ² + γ·k ≤ rhs there,
so a set of rows is (R, 4) column indices and (R, 4) coefficients (``RowSet``): built, evaluated at a
candidate z and turned into a sparse matrix without a Python loop over rows. The LP's candidate rows
(tens of thousands, of which the LP takes a few thousand) are kept as (α, β, γ, rhs) per row and the
point they sit at (``RowBlocks``): evaluated from each point's (s̈, ṡ², k), the (R, 4) coefficients
formed only for the rows taken; the jerk rows' structure is built once per grid (``JerkTangents``).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from vsgate.planner.constraint.constraints import Rows


@dataclass
class PointMap:
    """(s̈, ṡ², k) at fraction f of every segment i: coefficients (N, 4) on the variables ``cols`` (N, 4).

    Interior segments: s̈ = (1−f)u_i + f·u_{i+1}, ṡ² = x_i + fΔ(2−f)·u_i + f²Δ·u_{i+1} (the exact quadratic),
    k = (u_{i+1} − u_i)/Δ with path jerk s⃛ = ṡ·k. End segments: their inner node's (u_e, x_e), or rest at
    the path's end (their path jerk is the ramp's, a constant: see ``jerk._rows_ends``).
    """

    f: float
    cols: np.ndarray
    U: np.ndarray
    X: np.ndarray
    K: np.ndarray
    at_rest: np.ndarray  # (N,) bool: the point is the path's start or end (s̈ = ṡ = 0)

    @classmethod
    def build(cls, h: np.ndarray, f: float) -> "PointMap":
        N = len(h)
        n_in = N - 1  # inner nodes 1..N-1: u at columns 0..N-2, x at N-1..2N-3
        i = np.arange(N)
        node_a, node_b = np.clip(i, 1, N - 1), np.clip(i + 1, 1, N - 1)
        cols = np.stack([node_a - 1, node_b - 1, n_in + node_a - 1, n_in + node_b - 1], 1)
        U, X, K = (np.zeros((N, 4)) for _ in range(3))
        U[:, 0], U[:, 1] = 1.0 - f, f
        X[:, 0], X[:, 1], X[:, 2] = h * f * (2.0 - f), h * f * f, 1.0
        K[:, 0], K[:, 1] = -1.0 / h, 1.0 / h
        at_rest = np.zeros(N, bool)
        for seg, rest in ((0, f == 0.0), (N - 1, f == 1.0)):  # the end segments: (u_e, x_e) at their inner node
            w = 0.0 if rest else 1.0
            U[seg], X[seg], K[seg] = (w, 0, 0, 0), (0, 0, w, 0), 0.0
            cols[seg] = cols[seg, [0, 0, 2, 2]] if seg == 0 else cols[seg, [1, 1, 3, 3]]
            at_rest[seg] = rest
        return cls(f, cols, U, X, K, at_rest)

    def ref(self, xr: np.ndarray) -> np.ndarray:
        """x_ref (N,) at this point from x_ref at the grid points: linear inside, the inner node's at the ends."""
        out = (1.0 - self.f) * xr[:-1] + self.f * xr[1:]
        out[0], out[-1] = xr[1], xr[-2]
        return np.where(self.at_rest, 0.0, out)


@dataclass
class RowSet:
    """Rows Σ_k vals[r, k]·z[cols[r, k]] ≤ rhs[r], each on segment seg[r], of one kind (limit row, side, point)."""

    cols: np.ndarray
    vals: np.ndarray
    rhs: np.ndarray
    seg: np.ndarray
    kind: np.ndarray

    @staticmethod
    def of(p: PointMap, alpha: np.ndarray, beta: np.ndarray, gamma: np.ndarray, rhs: np.ndarray,
           keep: np.ndarray) -> "RowSet":
        """Rows α·s̈ + β·ṡ² + γ·k ≤ rhs at point p; α…rhs, keep: (N, m), one column per limit row."""
        vals = alpha[..., None] * p.U[:, None] + beta[..., None] * p.X[:, None] + gamma[..., None] * p.K[:, None]
        cols = np.broadcast_to(p.cols[:, None], vals.shape)
        seg = np.broadcast_to(np.arange(len(p.cols))[:, None], keep.shape)
        kind = np.broadcast_to(np.arange(keep.shape[1])[None, :], keep.shape)
        return RowSet(cols[keep], vals[keep], rhs[keep], seg[keep], kind[keep])

    @staticmethod
    def concat(sets: list["RowSet"]) -> "RowSet":
        """One set; kinds renumbered so that rows of different sets never share one."""
        kinds, offset = [], 0
        for r in sets:
            kinds.append(r.kind + offset)
            offset += int(r.kind.max()) + 1 if len(r.kind) else 0
        cols, vals, rhs, seg = (np.concatenate([getattr(r, a) for r in sets]) for a in ("cols", "vals", "rhs", "seg"))
        return RowSet(cols, vals, rhs, seg, np.concatenate(kinds))

    def excess(self, z: np.ndarray) -> np.ndarray:
        """lhs − rhs at z, relative to max(|rhs|, 1e-9)."""
        return ((self.vals * z[self.cols]).sum(1) - self.rhs) / np.maximum(np.abs(self.rhs), 1e-9)

    def matrix(self, sel: np.ndarray, n_var: int) -> tuple[sparse.csr_matrix, np.ndarray]:
        n = int(sel.sum())
        A = sparse.csr_matrix((self.vals[sel].ravel(), (np.repeat(np.arange(n), 4), self.cols[sel].ravel())),
                              shape=(n, n_var))
        return A, self.rhs[sel]


@dataclass
class Block:
    """Rows α·s̈ + β·ṡ² + γ·k ≤ rhs at point p, one column per limit row: α…rhs, keep (N, m)."""

    p: PointMap
    alpha: np.ndarray
    beta: np.ndarray
    gamma: np.ndarray
    rhs: np.ndarray
    keep: np.ndarray


class RowBlocks:
    """The kept rows of several blocks as one candidate set (the interface of ``RowSet``: rhs, seg, kind,
    excess, take), without the (R, 4) coefficient arrays: a row's lhs at z is α·s̈ + β·ṡ² + γ·k of its
    point's state, and the coefficients are formed only for the rows taken into the LP. Row r of block
    b is its r-th kept (segment, column) in row-major order, as ``RowSet.of`` numbers them."""

    def __init__(self, blocks: list[Block]):
        points: dict[int, int] = {}
        for b in blocks:
            points.setdefault(id(b.p), len(points))
        maps = {id(b.p): b.p for b in blocks}
        order = sorted(maps, key=points.get)
        # each point's maps stacked (P·N, 4): row p·N + i is point p on segment i
        self.U, self.X, self.K, self.cols = (np.concatenate([getattr(maps[k], a) for k in order])
                                             for a in ("U", "X", "K", "cols"))
        flat = [np.flatnonzero(b.keep) for b in blocks]
        width = [b.keep.shape[1] for b in blocks]
        kind0 = np.concatenate([[0], np.cumsum(width)])
        n = blocks[0].keep.shape[0]
        kept = [[getattr(b, a).ravel()[f] for b, f in zip(blocks, flat)] for a in ("alpha", "beta", "gamma", "rhs")]
        self.alpha, self.beta, self.gamma, self.rhs = (np.concatenate(k) for k in kept)
        self.seg = np.concatenate([f // w for f, w in zip(flat, width)])
        self.kind = np.concatenate([f % w + k for f, w, k in zip(flat, width, kind0)])
        self.at = self.seg + n * np.concatenate([np.full(len(f), points[id(b.p)]) for b, f in zip(blocks, flat)])
        self.scale = np.maximum(np.abs(self.rhs), 1e-9)

    def __len__(self) -> int:
        return len(self.rhs)

    def join(self, other: "RowBlocks") -> "RowBlocks":
        """This set's rows, then other's (kinds and points renumbered after this set's)."""
        out = RowBlocks.__new__(RowBlocks)
        for a in ("U", "X", "K", "cols", "alpha", "beta", "gamma", "rhs", "seg", "scale"):
            setattr(out, a, np.concatenate([getattr(self, a), getattr(other, a)]))
        out.kind = np.concatenate([self.kind, other.kind + (int(self.kind.max()) + 1 if len(self.kind) else 0)])
        out.at = np.concatenate([self.at, other.at + len(self.U)])
        return out

    def excess(self, z: np.ndarray) -> np.ndarray:
        """lhs − rhs at z, relative to max(|rhs|, 1e-9)."""
        zc = z[self.cols]
        su, sx, sk = (np.einsum("ij,ij->i", m, zc)[self.at] for m in (self.U, self.X, self.K))
        return (self.alpha * su + self.beta * sx + self.gamma * sk - self.rhs) / self.scale

    def take(self, idx: np.ndarray, n_var: int) -> tuple[sparse.csr_matrix, np.ndarray]:
        """(A, b) of rows idx, in that order (coefficients as ``RowSet.of`` forms them)."""
        at = self.at[idx]
        vals = (self.alpha[idx, None] * self.U[at] + self.beta[idx, None] * self.X[at]
                + self.gamma[idx, None] * self.K[at])
        A = sparse.csr_matrix((vals.ravel(), self.cols[at].ravel(), np.arange(0, 4 * len(idx) + 1, 4)),
                              shape=(len(idx), n_var))
        A.sum_duplicates()  # the end segments' rows repeat a column (PointMap.build); HiGHS wants each once
        return A, self.rhs[idx]


def second_order_rows(rows: Rows, p: PointMap, xr: np.ndarray, keep_seg: np.ndarray) -> list[Block]:
    """lo ≤ a·s̈ + b·ṡ² + e·ṡ ≤ hi at point p (rows (N, m) there); e·ṡ by the tangent or chord of √x at x_ref.

    √x ≤ (x + x_ref)/(2√x_ref) for every x, √x ≥ x/√x_ref for x ≤ x_ref (x_ref: the upper bound of x
    there): each side takes the bound that makes the row harder, so the linear row implies the true one.
    """
    root = np.sqrt(np.maximum(xr, 1e-300))[:, None]
    sets = []
    for bound, sign in ((rows.hi, 1.0), (rows.lo, -1.0)):
        se = sign * rows.e
        tangent = se > 0
        beta = sign * rows.b + np.where(tangent, se / (2.0 * root), se / root)
        rhs = sign * np.where(np.isfinite(bound), bound, 0.0) - np.where(tangent, 0.5 * se * root, 0.0)
        keep = np.isfinite(bound) & keep_seg[:, None]
        sets.append(Block(p, sign * rows.a, beta, np.zeros_like(beta), rhs, keep))
    return sets


def jerk_rows(p: PointMap, dq: np.ndarray, ddq: np.ndarray, dddq: np.ndarray, jerk: np.ndarray, x0: np.ndarray,
              end_jerk: tuple[float, float]) -> list[Block]:
    """|√x·L| ≤ J per limited joint at point p, L = q'·k + 3q''·s̈ + q'''·ṡ² (q-derivatives (N, dof) there).

    ±L ≤ J/√x is the hypograph of a convex function of x; its tangent at x0,
    ±L ≤ 1.5·J/√x0 − J/(2·x0^1.5)·x, lies below it for every x > 0, so the linear row implies the
    true one wherever x ends up, and is exact at x = x0 (rows scaled by √x0). On the end segments the
    path jerk is the ramp's constant j (≤ ``end_jerk``): |q'|·j is taken off J there, and k has no
    coefficient.
    """
    J, keep = _jerk_limit(p, dq, jerk, end_jerk)
    root = np.sqrt(np.maximum(x0, 1e-300))[:, None]
    slope = J / (2.0 * root * root)
    return [Block(p, sign * 3.0 * root * ddq, sign * root * dddq + slope, sign * root * dq, 1.5 * J, keep)
            for sign in (1.0, -1.0)]


def _jerk_limit(p: PointMap, dq: np.ndarray, jerk: np.ndarray, end_jerk: tuple[float, float]):
    """(J (N, dof) rad/s³ less the end ramps' share, which (segment, joint) has a row) at point p."""
    limited = np.isfinite(jerk)
    J = np.broadcast_to(np.where(limited, jerk, 0.0), dq.shape).copy()
    J[0] -= np.abs(dq[0]) * end_jerk[0]
    J[-1] -= np.abs(dq[-1]) * end_jerk[1]
    return J, np.broadcast_to(limited, dq.shape) & ~p.at_rest[:, None]


class JerkTangents:
    """The jerk rows of every point (``jerk_rows``) for any x0 of one grid: which rows exist, their
    columns and bounds do not depend on x0, so that structure is built once and each x0 only forms the
    tangents' coefficients (the same expressions as ``jerk_rows``, so the same numbers)."""

    def __init__(self, points: list[PointMap], derivs: list[tuple], jerk: np.ndarray, end_jerk: tuple[float, float]):
        self.points = points
        parts = []
        for k, (p, (dq, ddq, dddq)) in enumerate(zip(points, derivs)):
            J, keep = _jerk_limit(p, dq, jerk, end_jerk)
            r, c = np.divmod(np.flatnonzero(keep), keep.shape[1])
            for side, sign in enumerate((1.0, -1.0)):  # jerk_rows' blocks, in its order
                parts.append((np.full(len(r), sign), k * len(p.cols) + r, ddq[r, c], dddq[r, c], dq[r, c], J[r, c],
                              r, (2 * k + side) * keep.shape[1] + c))
        self.sign, self.at, self.ddq, self.dddq, self.dq, self.J, seg, kind = (np.concatenate(a) for a in zip(*parts))
        # the RowBlocks of jerk_rows' blocks at every point, without forming them
        rows = self.structure = RowBlocks.__new__(RowBlocks)
        rows.U, rows.X, rows.K, rows.cols = (np.concatenate([getattr(p, a) for p in points])
                                             for a in ("U", "X", "K", "cols"))
        rows.rhs, rows.seg, rows.kind, rows.at = 1.5 * self.J, seg, kind, self.at
        rows.scale = np.maximum(np.abs(rows.rhs), 1e-9)
        rows.alpha = rows.beta = rows.gamma = np.zeros(len(rows.rhs))  # formed per x0 by after()
        self._joined: tuple | None = None

    def coefficients(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(α, β, γ) of every jerk row for tangents at x0 (N + 1,)."""
        root = np.sqrt(np.maximum(np.concatenate([p.ref(x0) for p in self.points])[self.at], 1e-300))
        slope = self.J / (2.0 * root * root)
        return self.sign * 3.0 * root * self.ddq, self.sign * root * self.dddq + slope, self.sign * root * self.dq

    def after(self, first: RowBlocks, x0: np.ndarray) -> RowBlocks:
        """``first``'s rows, then the jerk rows with tangents at x0 (the join built once per ``first``)."""
        if self._joined is None or self._joined[0] is not first:
            self._joined = (first, first.join(self.structure))
        out = copy.copy(self._joined[1])
        for name, tail in zip(("alpha", "beta", "gamma"), self.coefficients(x0)):
            setattr(out, name, np.concatenate([getattr(first, name), tail]))
        return out
