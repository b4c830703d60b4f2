"""Third order: joint jerk limits on top of the second-order velocity-sinking profile.

Joint jerk along a path (ṡ ≥ 0)::

    q⃛_j = q'_j·s⃛ + 3·q''_j·ṡ·s̈ + q'''_j·ṡ³,   |q⃛_j| ≤ J_j (rad/s³)

The unknowns are x_i = ṡ² and u_i = s̈ at the grid points, with s̈ continuous and linear in s inside
each interior segment and a constant path-jerk ramp from and to rest on the first and the last
(``jerk_trajectory``). Then s⃛ = ṡ·(u_{i+1} − u_i)/Δ_i inside a segment, and every joint jerk is
√x times a linear function L of (u, x).

**The second-order VS profile bounds every jerk-limited one** (the paper's MVC argument one order
up: a jerk-limited motion also satisfies every velocity, acceleration and torque row, and the VS
profile is the greatest that does), so x ≤ x_VS is imposed and linearizes the viscous terms. The
jerk rows ±L ≤ J/√x are linearized by the tangent of the convex J/√x at x0, which lies below it for
every x: feasible wherever the LP puts x, exact where x = x0. The first round takes x0 = x_VS, i.e.
it is exact where the profile stays on the MVC and conservative exactly where the paper's sinking
would lower it (around the switches); the next round re-linearizes at the first round's x
(sequential linear programming; every round is feasible, rounds stop when one gains less than
``tolerance``). Each round is one LP (HiGHS) maximizing the linearized travel-time gain
Σ w_i·x_i, w_i = Δ̄_i / x0_i^1.5, solved by cutting planes over the rows that can bind: one HiGHS
model per round, each batch of cuts added to it and re-solved by dual simplex from the last basis
(``jerk_lp``), and each re-linearization started from the last round's rows and basis (only the
jerk tangents' coefficients change, ``jerk_rows.JerkTangents``): the rounds after the first cost a
few pivots each.

Rows, per segment at its start, midpoint and end (the midpoint from the exact quadratic x(s) and
linear s̈(s)): every second-order row (velocity, acceleration, torque; viscous e·ṡ by the tangent
or chord of √x), the jerk rows of every joint with a limit, and x ≤ x_VS. q''' is taken inside each
segment (a relative 1e-7 from its ends), so a cubic spline's jump of q''' at a knot is seen from
both sides, never averaged; no C3 path is needed. The planner's sample check covers what lies
between the three points.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from vsgate.errors import InfeasibleError
from vsgate.planner.constraint.constraints import PathPoints, Rows
from vsgate.planner.third_order.jerk_lp import drop_rows, make_lp
from vsgate.planner.third_order.jerk_grid import on_grid, refine, row_bounds, sub_grid, sub_rows
from vsgate.planner.third_order.jerk_rows import Block, JerkTangents, PointMap, RowBlocks, RowSet, second_order_rows
from vsgate.planner.third_order.jerk_trajectory import JerkTimedProfile
from vsgate.planner.trajectory import TimedProfile

#: fraction of a segment between an evaluation point and the segment's end (one-sided q''')
_INSIDE = 1e-7
#: share of the tightest joint's jerk limit the end ramps' path jerk takes (the rest: the ṡ terms)
END_JERK_SHARE = 0.9
#: relative margin on every row's bound: the rows hold at three points of a segment, and s̈ linear in s
#: with the quadratic ṡ² between them can bulge past a bound by up to about this (servo samples are checked)
ROW_MARGIN = 1e-3
#: chords of the end segments' reachable set (see ThirdOrder._rows_ends)
END_CHORDS = 8
#: a row within this relative distance of its bound at the reference state starts in the LP
NEAR = 0.05
#: relative excess over a bound that adds a row to the next LP
CUT_TOLERANCE = 1e-7
MAX_CUTTING_ROUNDS = 30
#: reduced method: sub-grid refinements where a planner row (grid point or midpoint) exceeds its bound by more than
REFINE_TOLERANCE = 2e-4
REFINEMENTS = 2
#: segments on each side of a violated row whose rows join the next LP
CUT_SPREAD = 25
#: up to this many segments, the first solve of a round starts from jerk_lp's chain basis (about half the pivots
#: of the all-slack start, each dearer as N grows: faster up to ~130 segments, slower at ~200, measured)
CHAIN_START_MAX = 128
#: fractions along the segment where rows are imposed
_POINTS = (0.0, 0.25, 0.5, 0.75, 1.0)
#: of them, where the kinematic rows (velocity, acceleration: no dynamics needed) are added to the grid's
_QUARTERS = (1, 3)


@dataclass
class JerkOptions:
    """Rounds of the LP (see the module docstring)."""

    rounds: int = 2  # LP rounds (re-linearizations); every round's result is feasible on its own
    tolerance: float = 1e-3  # stop when a round gains less than this (relative duration)
    #: "reduced" (default): the LP on a sub-grid of the planner's grid (``jerk_reduced``), one round;
    #: "lp": the LP on the planner's whole grid (every grid point a variable), ``rounds`` rounds
    method: str = "reduced"
    coarse: int = 16  # reduced: planner segments per sub-grid segment in the middle of the path
    #: reduced: a second round (re-linearized at the first's x) only when the first one's duration exceeds
    #: the second-order one by more than this (the jerk tangents at x_VS are then far from where x landed)
    relinearize: float = 0.03


@dataclass
class LpStart:
    """Where a round of the LP ended: its candidate rows in the model's order, and its optimal basis."""

    order: np.ndarray
    basis: object
    near: np.ndarray  # (len(order),) bool: the row was within NEAR of its bound at the round's solution

    def rows(self, n_first: int) -> tuple[np.ndarray, object]:
        """(order, basis) without the rows far from binding: those are basic (not at a bound), so the rest is
        a basis of the smaller model, and the cutting planes put back any that the next round violates.
        n_first: the model's rows before the candidates' (continuity, end segments)."""
        return self.order[self.near], drop_rows(self.basis, n_first, self.near)


@dataclass
class JerkProfile:
    """The jerk-limited grid profile: x = ṡ², u = s̈ at the grid points, and its timing."""

    s: np.ndarray
    x: np.ndarray
    u: np.ndarray
    timed: JerkTimedProfile
    rounds: int

    def duration(self) -> float:
        return self.timed.duration


class ThirdOrder:
    """The LP of one problem: path derivatives and point maps built once, rows per x_ref.

    Only the rows that can bind go into each LP (cutting planes): those within ``NEAR`` of their bound
    at the reference state, then every row the LP's solution violates, until it violates none; the
    result is the optimum of the LP with all rows.
    """

    def __init__(self, path, s: np.ndarray, rows: Rows, mid_rows: Rows, jerk: np.ndarray,
                 options: JerkOptions | None = None, kinematic: tuple = ()):
        self.s, self.rows, self.mid_rows = s, rows, mid_rows
        self.jerk = np.asarray(jerk, dtype=float)
        self.options = options or JerkOptions()
        if self.options.method not in ("reduced", "lp"):
            raise ValueError(f"jerk method: 'reduced' or 'lp', got {self.options.method!r}")
        self.N = N = len(s) - 1
        if N < 3:
            raise InfeasibleError("jerk limits need a grid of at least 3 segments")
        self.path, self.kinematic = path, kinematic
        if self.options.method == "reduced":
            return  # built on its sub-grid by solve (jerk_reduced)
        self.h = np.diff(s)
        self.nv = 2 * (N - 1)  # u_1..u_{N-1}, then x_1..x_{N-1}
        self.points = [PointMap.build(self.h, f) for f in _POINTS]
        self.derivs = [self._derivatives(path, f) for f in _POINTS]
        # velocity/acceleration rows at the quarter points too: s̈ varies inside a segment now, and a
        # fast change of s̈ (the LP may zig-zag where nothing binds) bulges ṡ² between the three points
        self.quarter_rows = [Rows.stack([c.rows(PathPoints(self.s[:-1] + _POINTS[k] * self.h, self.derivs[k][0],
                                                           self.derivs[k][0], self.derivs[k][1])) for c in kinematic])
                             for k in _QUARTERS] if kinematic else []
        self.node_rows = Rows(*(arr[:-1] for arr in (rows.a, rows.b, rows.e, rows.lo, rows.hi)), rows.limit, rows.joint)
        self.A_eq, self.b_eq = self._continuity()
        self.j_end = self._end_jerk(path)
        self.end_rows, self.end_bounds = self._rows_ends()

    def _derivatives(self, path, f: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q', q'', q''' at fraction f of every segment, q''' from inside the segment (one-sided at knots)."""
        g = min(max(f, _INSIDE), 1.0 - _INSIDE)
        ss = self.s[:-1] + g * self.h
        shared = getattr(path, "derivatives", None)  # paths that share work between the orders (one lookup)
        return tuple(shared(ss, (1, 2, 3))) if shared is not None else (path(ss, 1), path(ss, 2), path(ss, 3))

    def _col(self, node: np.ndarray, which: str) -> np.ndarray:
        return (node - 1) + (0 if which == "u" else self.N - 1)

    def _continuity(self) -> tuple[sparse.csr_matrix, np.ndarray]:
        """x_{i+1} − x_i = Δ_i·(u_i + u_{i+1}) on the interior segments (s̈ linear in s)."""
        i = np.arange(1, self.N - 1)
        r = np.repeat(np.arange(len(i)), 4)
        c = np.stack([self._col(i + 1, "x"), self._col(i, "x"), self._col(i, "u"), self._col(i + 1, "u")], 1).ravel()
        v = np.stack([np.ones(len(i)), -np.ones(len(i)), -self.h[i], -self.h[i]], 1).ravel()
        return sparse.csr_matrix((v, (r, c)), shape=(len(i), self.nv)), np.zeros(len(i))

    def _end_jerk(self, path) -> tuple[float, float]:
        """The end ramps' largest path jerk j: END_JERK_SHARE of what the tightest joint allows at each end."""
        dq = np.abs(path(self.s[[0, -1]], 1))
        with np.errstate(divide="ignore"):
            j = END_JERK_SHARE * np.min(np.where(dq > 0, self.jerk / dq, np.inf), axis=1)
        return float(j[0]), float(j[1])

    def _rows_ends(self) -> tuple[tuple, list]:
        """1.5Δ·|u_e| ≤ x_e ≤ g(|u_e|), |u_e| ≤ u_cap: what a ramp of path jerk ≤ j then constant s̈ reaches.

        g(u) = 2Δu − u⁴/(12j²) (see jerk_trajectory) is concave: x_e ≤ each chord line of its
        piecewise-linear interpolant on [0, u_cap] keeps (u_e, x_e) inside the reachable set;
        u_cap = (6Δj²)^(1/3) is where the whole segment is ramp.
        """
        parts, bounds = [], []
        for node, h, j, sign in ((1, self.h[0], self.j_end[0], 1.0), (self.N - 1, self.h[-1], self.j_end[1], -1.0)):
            u_cap = (6.0 * h * j * j) ** (1 / 3)
            uu = np.linspace(0.0, u_cap, END_CHORDS + 1)
            g = 2.0 * h * uu - uu ** 4 / (12.0 * j * j)
            slope = np.diff(g) / np.diff(uu)
            cu, cx = self._col(np.array([node]), "u")[0], self._col(np.array([node]), "x")[0]
            vals = np.concatenate([[[1.5 * h * sign, -1.0]], np.stack([-slope * sign, np.ones(END_CHORDS)], 1)])
            parts.append(RowSet(np.tile([cu, cx, cu, cx], (END_CHORDS + 1, 1)), np.hstack([vals, np.zeros_like(vals)]),
                                np.concatenate([[0.0], g[:-1] - slope * uu[:-1]]), np.zeros(END_CHORDS + 1, int),
                                np.arange(END_CHORDS + 1)))
            bounds.append((cu, (0.0, u_cap) if sign > 0 else (-u_cap, 0.0)))
        ends = RowSet.concat(parts)
        return ends.matrix(np.ones(len(ends.rhs), bool), self.nv), bounds

    def candidates(self, x_upper: np.ndarray, x0: np.ndarray) -> RowBlocks:
        """Every row of the LP except the end segments' own: bound x_upper (N+1,), jerk tangents at x0 (N+1,)."""
        if getattr(self, "_tangents", None) is None:
            self._tangents = JerkTangents(self.points, self.derivs, self.jerk * (1.0 - ROW_MARGIN), self.j_end)
        return self._tangents.after(self._second_order(x_upper), x0)

    def _second_order(self, x_upper: np.ndarray) -> RowBlocks:
        """The rows that depend on x_upper only (second order, x ≤ bound between nodes), kept for the next
        round on the same x_upper: only the jerk tangents move with x0."""
        cached = getattr(self, "_second_cache", None)
        if cached is not None and np.array_equal(cached[0], x_upper):
            return cached[1]
        node, mid = self.points[0], self.points[2]
        seg = np.arange(self.N)
        blocks = (second_order_rows(self.node_rows, node, node.ref(x_upper), seg > 0)
                  + second_order_rows(self.mid_rows, mid, mid.ref(x_upper), seg >= 0))
        for r, k in zip(self.quarter_rows, _QUARTERS):
            blocks += second_order_rows(r, self.points[k], self.points[k].ref(x_upper), seg >= 0)
        for b in blocks:
            b.rhs = b.rhs - ROW_MARGIN * np.abs(b.rhs)
        one = np.ones((self.N, 1))
        inside = ((seg > 0) & (seg < self.N - 1))[:, None]
        blocks.append(Block(mid, 0.0 * one, one, 0.0 * one, mid.ref(x_upper)[:, None], inside))  # x ≤ bound between nodes
        self._second_cache = (np.array(x_upper), RowBlocks(blocks))
        return self._second_cache[1]

    def _reference(self, x: np.ndarray, u: np.ndarray | None) -> np.ndarray:
        """z of a reference state; without u, s̈ at a node = the mean of its two segments' (the VS profile)."""
        if u is None:
            seg_u = np.diff(x) / (2.0 * self.h)
            u = np.concatenate([[0.0], 0.5 * (seg_u[:-1] + seg_u[1:]), [0.0]])
        return np.concatenate([u[1:-1], x[1:-1]])

    def _solve_once(self, x_upper: np.ndarray, x0: np.ndarray, z_ref: np.ndarray,
                    active: np.ndarray | None = None, start: LpStart | None = None):
        """The LP linearized at x0 by cutting planes from the rows near binding at z_ref (plus ``active``, the
        previous round's rows: the candidates keep their order); ``start``: an earlier round's rows and
        basis on the same candidates, its rows first. Returns (x, u, the rows it used, its LpStart)."""
        rows = self.candidates(x_upper, x0)
        near = rows.excess(z_ref) > -NEAR
        active = near if active is None else near | active
        order, basis = (np.zeros(0, int), None) if start is None else start.rows(len(self.b_eq) + len(self.end_rows[1]))
        active[order] = True
        in_order = np.zeros(len(active), bool)
        in_order[order] = True
        extra = np.flatnonzero(active & ~in_order)
        if basis is None:  # no start: every row in the model at once
            order, extra = np.concatenate([order, extra]), extra[:0]
        cost, lb, ub = self._objective(x_upper, x0)
        A, b = rows.take(order, self.nv)
        if basis is None and self.N <= CHAIN_START_MAX:
            basis = "chain"  # a cold start with the s̈ columns basic (jerk_lp._chain_basis)
        lp = make_lp(cost, lb, ub, self.A_eq, self.b_eq, [self.end_rows[0], A], np.concatenate([self.end_rows[1], b]),
                     basis=basis)
        if len(extra):  # after the start's basis: their slacks join it as basic
            lp.add(*rows.take(extra, self.nv))
            order = np.concatenate([order, extra])
        for n_lp in range(1, MAX_CUTTING_ROUNDS + 1):
            z = lp.solve()
            excess = rows.excess(z)
            violated = (excess > CUT_TOLERANCE) & ~active  # the LP's own rows hold to its tolerance
            if not violated.any():
                break
            new = np.flatnonzero(self._spread(rows, violated) & ~active)
            far = excess[order] < -NEAR  # basic, so the basis stays one; no longer active, so checked again
            if far.any():
                lp.delete(len(self.end_rows[1]) + np.flatnonzero(far))
                active[order[far]] = False
                order = order[~far]
            lp.add(*rows.take(new, self.nv))  # re-solved from the last basis (jerk_lp)
            active[new] = True
            order = np.concatenate([order, new])
        self.last_start = LpStart(order, lp.basis(), excess[order] > -NEAR)  # the next re-linearization starts there
        return (np.concatenate([[0.0], np.maximum(z[self.N - 1:], 0.0), [0.0]]),
                np.concatenate([[0.0], z[: self.N - 1], [0.0]]), active, self.last_start)

    def _objective(self, x_upper: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cost, lower, upper bounds) of the LP linearized at x0: the travel-time gain Σ w_i·x_i, maximized."""
        w = 0.5 * (self.h[:-1] + self.h[1:]) / np.maximum(x0[1:-1], 1e-300) ** 1.5
        cost = np.concatenate([np.zeros(self.N - 1), -w / w.max()])
        lb = np.concatenate([np.full(self.N - 1, -np.inf), np.zeros(self.N - 1)])
        ub = np.concatenate([np.full(self.N - 1, np.inf), x_upper[1:-1]])
        for col, (lo, hi) in self.end_bounds:
            lb[col], ub[col] = lo, hi
        return cost, lb, ub

    def _spread(self, rows: RowBlocks, violated: np.ndarray) -> np.ndarray:
        """The rows of each violated kind on the CUT_SPREAD segments either side: the dip below the MVC
        that made them bind spreads along the same limit from there."""
        n_kind = int(rows.kind.max()) + 1
        near = np.zeros((n_kind, self.N))
        near[rows.kind[violated], rows.seg[violated]] = 1.0
        spread = getattr(self, "cut_spread", CUT_SPREAD)
        window = np.ones(2 * spread + 1)
        kinds = np.unique(rows.kind[violated])
        for k in kinds:
            near[k] = np.convolve(near[k], window)[spread:spread + self.N]
        return near[rows.kind, rows.seg] > 0

    def solve(self, x_upper: np.ndarray) -> JerkProfile:
        """Rounds of the LP from x_ref = the second-order profile (the upper bound), see the module docstring;
        with method "reduced" the same LP on a sub-grid (``jerk_reduced``), mapped back onto this grid."""
        if self.options.method == "reduced":
            return self._solve_reduced(np.asarray(x_upper, dtype=float))
        best: JerkProfile | None = None
        x_upper = np.asarray(x_upper, dtype=float)
        x0, z_ref, active, start = x_upper, self._reference(x_upper, None), None, None
        for r in range(1, self.options.rounds + 1):
            x, u, active, start = self._solve_once(x_upper, x0, z_ref, active, start)
            try:
                cand = JerkProfile(self.s, x, u, JerkTimedProfile(self.s, x, u), r)
            except ValueError as exc:
                raise InfeasibleError(f"jerk-limited profile: {exc}; use more grid segments") from None
            gain = 1.0 if best is None else 1.0 - cand.duration() / best.duration()
            if best is None or gain > 0:
                best = cand
            if gain < self.options.tolerance:
                break
            x0, z_ref = np.maximum(x, 1e-3 * x_upper), self._reference(x, u)
        return best

    def relinearize(self, x_upper: np.ndarray, prof: JerkProfile, t2: float, options: JerkOptions) -> JerkProfile:
        """Up to ``options.rounds`` more rounds, re-linearized at the last x, while the profile is more than
        ``options.relinearize`` longer than the second-order one t2 and a round gains ≥ ``options.tolerance``."""
        for r in range(options.rounds):
            if prof.duration() <= (1.0 + options.relinearize) * t2:
                break
            x, u, _, _ = self._solve_once(x_upper, np.maximum(prof.x, 1e-3 * x_upper), self._reference(prof.x, prof.u),
                                          start=getattr(self, "last_start", None))
            try:
                cand = JerkProfile(self.s, x, u, JerkTimedProfile(self.s, x, u), prof.rounds + 1)
            except ValueError:
                break
            gain = 1.0 - cand.duration() / prof.duration()
            prof = cand if gain > 0 else prof
            if gain < options.tolerance:
                break
        return prof

    def _solve_reduced(self, x_upper: np.ndarray) -> JerkProfile:
        """One LP round on the sub-grid (``jerk_grid``), then the same motion on this grid.

        On the sub-grid the planner's rows hold at the sub-grid points and segment midpoints (the planner's
        own rows there) and quarter points (kinematic rows), the jerk rows at five points per segment:
        s̈ linear on a sub-grid segment is linear on each of its planner segments, so the profile is
        exactly one of this grid's (``on_grid``), which the planner's sample check then verifies.
        """
        idx = sub_grid(self.N, self.options.coarse)
        knots = getattr(self.path, "knots", None)  # q‴ jumps there: the planner segments around each knot
        if knots is not None and len(knots) > 2:
            at = np.clip(np.searchsorted(self.s, np.asarray(knots[1:-1])), 1, self.N - 1)
            idx = np.union1d(idx, np.clip(np.concatenate([at - 2, at - 1, at, at + 1]), 0, self.N))
        t2 = TimedProfile(self.s, x_upper).duration
        bounds = (row_bounds(self.rows), row_bounds(self.mid_rows))  # refine checks the planner's rows each pass
        for n_pass in range(REFINEMENTS + 1):
            node, mid = sub_rows(self.rows, self.mid_rows, idx)
            opts = JerkOptions(rounds=1, tolerance=self.options.tolerance, method="lp")
            inner = ThirdOrder(self.path, self.s[idx], node, mid, self.jerk, opts, kinematic=self.kinematic)
            inner.cut_spread = max(2, CUT_SPREAD * len(idx) // max(self.N, 1))
            coarse = inner.solve(x_upper[idx])
            x, u = on_grid(self.s, idx, coarse.x, coarse.u)
            finer = refine(idx, self.s, self.rows, self.mid_rows, x, u, REFINE_TOLERANCE, bounds)
            if finer is None or n_pass == REFINEMENTS:
                # re-linearized only where this sub-grid's profile is the answer: a finer sub-grid starts again
                # from x_upper, so re-linearizing one that is refined anyway would be wasted
                first, coarse = coarse, inner.relinearize(x_upper[idx], coarse, t2, self.options)
                if coarse is not first:
                    x, u = on_grid(self.s, idx, coarse.x, coarse.u)
                    finer = refine(idx, self.s, self.rows, self.mid_rows, x, u, REFINE_TOLERANCE, bounds)
            if finer is None or n_pass == REFINEMENTS:
                break
            idx = finer
        x = np.minimum(x, x_upper)  # the sub-grid LP's x ≤ x_upper holds at its own points; 1 ulp here
        try:
            return JerkProfile(self.s, x, u, JerkTimedProfile(self.s, x, u), coarse.rounds)
        except ValueError as exc:  # as the whole-grid LP says it (a planner error, not a crash)
            raise InfeasibleError(f"jerk-limited profile: {exc}; use more grid segments") from None
