"""Re-timing the rest of a running motion along its own path: stop along the path, speed override, resume.

Everything happens in the (s, x = ṡ²) plane of the plan, with the plan's own constraint rows
(:class:`vsgate.planner.retiming.retime_data.RetimeData`) and the plan's segment inequalities
(:class:`vsgate.planner.vs.segments.SegmentRows`: every limit row at both ends and the midpoint of a segment
with constant s̈), so the re-timed motion is admissible where the plan was.

From the current state (s0, x0), on the grid s0 < s_{i+1} < … < s_N (the first segment partial), one forward
pass moves x towards a **target** T = f²·x* (x* the plan's time-optimal profile, f the override factor):

- above T (f lowered, or a stop: f = 0) it decelerates as hard as the limits allow: x_{k+1} = max(L_k, T_{k+1}),
  L_k the smallest x_{k+1} the inequalities of segment k allow given x_k (the minimum admissible s̈);
- below T (f raised) it accelerates as hard as they allow: x_{k+1} = min(U_k, T_{k+1}), U_k the largest;
- once it meets T it follows T, which is admissible (f·ṡ* scales s̈ by f², every row is linear in
  (s̈, ṡ²), and rest is admissible; viscous friction and gravity make the torque rows the exception that
  the sample check covers).

The deceleration curve starts at or below the running profile and the running profile's s̈ is at least the
minimum admissible, so the curve stays below it (and below the limit curves): the pass never needs to look
ahead. A stop (f = 0) ends inside the segment where rest becomes reachable, at the shortest distance the
segment's rows allow: the stopping distance is that of the minimum admissible s̈ from (s0, ṡ0). A stop runs on
a finer grid than the plan's (:attr:`Retimer.stopper`, on :func:`vsgate.planner.retiming.retime_data.stop_grid`):
a constant s̈ per plan segment meets the worst of the segment's rows, which cost up to +14 % of stopping
distance in a blend where the admissible deceleration falls to zero on the way; the sub-segments (where the
binding row changes along a segment, up to 24 per segment) bring it within 1 % of a fine integration of the
limits (:func:`reference_stopping_distance`; tests/test_stop_grid.py).

Samples of a re-timed rest start one servo period after the state they start from (that sample is already
at the drives) and end on the first sample at or after the end, at rest; they are checked against every
limit (1.001, as the planner's) before anything is sent.
"""
from __future__ import annotations

import numpy as np

from vsgate.errors import InfeasibleError, RequestError
from vsgate.planner.retiming.retime_data import RetimeData, rows_at, slice_rows, stack_points, stop_grid
from vsgate.planner.samples import SampledTrajectory
from vsgate.planner.vs.segments import SegmentRows
from vsgate.planner.trajectory import TimedProfile

#: a sample may exceed a limit by at most this factor (the planner's hand-out bound)
SAMPLE_TOLERANCE = 1.001
#: the lowest override factor (0 is a stop along the path)
MIN_OVERRIDE = 0.01
#: relative closeness of x to the target at which the pass has met it
MEET_TOL = 1e-9


def check_factor(factor: float) -> float:
    """0 (a stop along the path) or 0.01 ≤ f ≤ 1 (a JSON number, not a string or a boolean); anything else is a
    RequestError naming the value."""
    if isinstance(factor, bool) or not isinstance(factor, (int, float, np.floating, np.integer)):
        raise RequestError(f"override.factor: must be a number, got {factor!r}")
    f = float(factor)
    if not np.isfinite(f) or not (f == 0.0 or MIN_OVERRIDE <= f <= 1.0):
        raise RequestError(f"override.factor: must be 0 (stop along the path) or within [{MIN_OVERRIDE}, 1], got {f!r}")
    return f


class Retimer:
    """Re-timing of one planned motion (see the module docstring); ``model`` is the profile's Pinocchio model
    (for the torque check of the samples)."""

    def __init__(self, data: RetimeData, model, stop_data: bool = False):
        self.data = data
        self.model = model
        self._stopper: Retimer | None = self if stop_data else None
        self.constraints = data.constraints(model)
        self.torque = self.constraints[2]
        # the plan's segment inequalities, once; the ṡ²-dominated rows become caps split in the ratio of the
        # plan's own profile, so every cap is at or above it (and above every re-timed profile, which is lower)
        self.seg = SegmentRows.build(data.rows, data.s, data.options.discretization, data.mid, data.x)
        if self.seg.has_coupled:
            self.seg.caps = self.seg.refined_caps(data.x)
        self._fast = _fast_arrays(self.seg)
        self._low = None if self._fast is None else _packed_lower(*self._fast[:2])

    @property
    def stopper(self) -> "Retimer":
        """The Retimer that computes stops along the path: this motion on the stop grid (see the module
        docstring), built on first use; itself when it is that one."""
        if self._stopper is None:
            self._stopper = Retimer(stop_grid(self.data), self.model, stop_data=True)
        return self._stopper

    # ------------------------------------------------------------------ public
    def retime(self, s0: float, sd0: float, factor: float) -> SampledTrajectory:
        """Samples from one period after the state (s0 path units, sd0 path units/s) to rest at the end of the
        path (factor > 0) or along it (factor 0: stop). Raises InfeasibleError if a sample exceeds a limit."""
        s, x = self.profile(s0, sd0, factor)
        return self.sample(s, x, first=1)

    def profile(self, s0: float, sd0: float, factor: float) -> tuple[np.ndarray, np.ndarray]:
        """(s, x) grid of the re-timed rest, from (s0, sd0²): s0, then the plan's grid points after it."""
        d = self.data
        s0 = float(min(max(s0, d.s[0]), d.s[-1]))
        x0 = max(float(sd0), 0.0) ** 2
        f2 = float(factor) ** 2
        if f2 == 0.0 and self.stopper is not self:
            return self.stopper.profile(s0, sd0, 0.0)
        if s0 >= d.s[-1] or (x0 == 0.0 and f2 == 0.0):
            return np.array([s0]), np.array([0.0])
        i, s0 = self._start(s0)
        grid = np.concatenate([[s0], d.s[i + 1:]])
        t = (s0 - d.s[i]) / (d.s[i + 1] - d.s[i])
        nominal = np.concatenate([[(1 - t) * d.x[i] + t * d.x[i + 1]], d.x[i + 1:]])
        target = f2 * nominal
        x = np.empty(len(grid))
        x[0] = x0
        first = self._first_segment(s0, i, nominal[:2]) if s0 > d.s[i] else None
        for j in range(len(grid) - 1):
            if f2 == 0.0:  # stopping: only the smallest next x matters
                lo = first(x[0])[0] if (j == 0 and first is not None) else self._lower(i + j, x[j])
                if lo <= 0.0:
                    s_end = grid[j] + self._stop_distance(i + j, grid[j], x[j])
                    if not s_end > grid[j]:  # at rest already, to rounding (ṡ ≈ 1e-20 at an exact stop)
                        return grid[:j + 1], np.append(x[:j], 0.0)
                    return np.append(grid[:j + 1], s_end), np.append(x[:j + 1], 0.0)
                x[j + 1] = lo
                continue
            lo, up = first(x[0]) if (j == 0 and first is not None) else self._bounds(i + j, x[j])
            want = target[j + 1]
            nxt = min(max(lo, want) if x[j] > target[j] * (1 + MEET_TOL) else want, up)
            if nxt < lo * (1 - 1e-9) - 1e-300:
                raise InfeasibleError(f"re-timing: no admissible s̈ between s = {grid[j]:.6g} and s = {grid[j + 1]:.6g}")
            x[j + 1] = nxt
            if abs(nxt - want) <= MEET_TOL * max(want, 1e-300):
                x[j + 1:] = target[j + 1:]
                break
        return grid, np.maximum(x, 0.0)

    def _start(self, s0: float) -> tuple[int, float]:
        """(segment index, s0) with s0 moved onto a grid point when it is one to rounding (no sliver segment)."""
        d = self.data
        i = int(d.segment(s0))
        if d.s[i + 1] - s0 <= 1e-9 * (d.s[i + 1] - d.s[i]) and i + 1 < len(d.s) - 1:
            return i + 1, float(d.s[i + 1])
        return i, s0

    def _first_segment(self, s0: float, i: int, nominal: np.ndarray):
        """Bounds of the partial segment [s0, s_{i+1}]: its own inequalities, rows interpolated at s0 and
        at its midpoint."""
        d = self.data
        points = stack_points([rows_at(d, s0), slice_rows(d.rows, slice(i + 1, i + 2))])
        mids = rows_at(d, 0.5 * (s0 + d.s[i + 1]))
        seg = SegmentRows.build(points, np.array([s0, d.s[i + 1]]), d.options.discretization, mids, nominal)
        if seg.has_coupled:
            seg.caps = seg.refined_caps(nominal)
        return lambda xi: _generic_bounds(seg, 0, xi)

    def _bounds(self, i: int, xi: float) -> tuple[float, float]:
        """(smallest, largest) x_{i+1} the inequalities of plan segment i allow given x_i = xi."""
        if self._fast is None:
            return _generic_bounds(self.seg, i, xi)
        la, lb, ua, ub, uw = self._fast
        lo = max(0.0, float((la[i] * xi + lb[i]).max()))
        room = uw[i] - ua[i] * xi  # W − p2·x_i of the rows that bound x_{i+1} from above (q2 > 0)
        with np.errstate(invalid="ignore"):
            up = float(np.min(np.where(room >= 0, room * ub[i], np.inf)))
        return lo, min(up, float(self.seg.caps[i + 1]))

    def resume(self, s0: float, factor: float) -> SampledTrajectory:
        """From rest at s0 to rest at the end of the path, time-optimal (velocity sinking on the plan's rows
        from s0 on) × factor; sample 0 is the rest at s0."""
        from vsgate.planner.vs.sinking import VelocitySinking

        d = self.data
        if not d.s[0] <= s0 < d.s[-1]:
            raise RequestError(f"resume: s = {s0:.6g} is not inside the path [{d.s[0]:.6g}, {d.s[-1]:.6g})")
        i, s0 = self._start(float(s0))
        grid, points, mids, rest = self._rest_grid(i, s0)
        algorithm = VelocitySinking(points, grid, d.options, mid_rows=mids, rest_points=rest)
        cap = np.full(len(grid), np.inf)
        for round_ in range(12):
            x = algorithm.run(cap).x * float(factor) ** 2
            samples = self.sample(grid, x, first=0, check=False)
            util = self.utilization(samples)
            peak = util.max(axis=1)
            if peak.max() <= 1.0 + 1e-6:
                return samples
            seg = np.clip(np.searchsorted(grid, samples.s, side="right") - 1, 0, len(grid) - 2)
            bad = peak > 1.0 + 1e-6
            for end in (seg[bad], seg[bad] + 1):
                np.minimum.at(cap, end, x[end] / (float(factor) ** 2) / (peak[bad] * (1 + 1e-4 * 4 ** round_)) ** 2)
        raise InfeasibleError(f"resume from s = {s0:.6g}: servo samples exceed a limit after 12 repair rounds")

    def _rest_grid(self, i: int, s0: float):
        """The grid from rest at s0 (inside segment i) on, its rows and its rest points. When the segment ends at
        rest too (an exact stop, the end of the path), a point halfway is added: from rest to rest needs one."""
        d = self.data
        later = (slice_rows(d.rows, slice(i + 1, None)), slice_rows(d.mid, slice(i + 1, None)))
        ahead = d.rest_points[d.rest_points > i]
        if s0 <= d.s[i]:
            return (d.s[i:], slice_rows(d.rows, slice(i, None)), slice_rows(d.mid, slice(i, None)), ahead - i)
        end = d.s[i + 1]
        if i + 1 in d.rest_points or i + 1 == len(d.s) - 1:
            m = 0.5 * (s0 + end)
            grid = np.concatenate([[s0, m], d.s[i + 1:]])
            points = stack_points([rows_at(d, s0), rows_at(d, m), later[0]])
            mids = stack_points([rows_at(d, 0.5 * (s0 + m)), rows_at(d, 0.5 * (m + end)), later[1]])
            return grid, points, mids, ahead - i + 1
        grid = np.concatenate([[s0], d.s[i + 1:]])
        points = stack_points([rows_at(d, s0), later[0]])
        mids = stack_points([rows_at(d, 0.5 * (s0 + end)), later[1]])
        return grid, points, mids, ahead - i

    # ------------------------------------------------------------------ samples and checks
    def sample(self, s: np.ndarray, x: np.ndarray, first: int = 1, check: bool = True) -> SampledTrajectory:
        """Samples of the grid profile (s, x) at t = k·period, k = first…K, the last at the end at rest."""
        period = self.data.period
        if len(s) < 2:
            ss, sd, sdd = np.array([s[0]]), np.zeros(1), np.zeros(1)
        else:
            timed = TimedProfile(s, x)
            n = max(1, int(np.ceil(timed.duration / period - 1e-9)))
            t = np.arange(first, n + 1) * period
            ss, sd, sdd = timed.at(t)
            ss[-1], sd[-1], sdd[-1] = s[-1], 0.0, 0.0
            if first == 0:
                ss[0], sd[0] = s[0], np.sqrt(max(x[0], 0.0))
        samples = self._samples(ss, sd, sdd)
        if check:
            self._check(samples)
        return samples

    def _samples(self, ss: np.ndarray, sd: np.ndarray, sdd: np.ndarray) -> SampledTrajectory:
        """Joint samples (q, q̇, q̈, τ) of path samples (s, ṡ, s̈)."""
        path = self.data.path
        q, dq, ddq = path(ss, 0), path(ss, 1), path(ss, 2)
        qd = dq * sd[:, None]
        qdd = dq * sdd[:, None] + ddq * (sd * sd)[:, None]
        tau = self.torque.values(q, qd, qdd)
        return SampledTrajectory(q=q, period=self.data.period, qd=qd, qdd=qdd, tau=tau, s=ss, sd=sd, sdd=sdd)

    def _check(self, samples: SampledTrajectory) -> None:
        """InfeasibleError if a sample exceeds a limit by more than SAMPLE_TOLERANCE."""
        util = self.utilization(samples)
        peak = util.max()
        if peak > SAMPLE_TOLERANCE:
            k = int(np.argmax(util.max(axis=1)))
            raise InfeasibleError(f"re-timed samples reach {peak:.4f} of a limit near s = {samples.s[k]:.6g}")

    def utilization(self, samples: SampledTrajectory) -> np.ndarray:
        """(n, 3): per sample the largest |value| / (limit × the move's factor) of velocity, acceleration, torque."""
        seg = self.data.segment(samples.s)
        out = []
        for c in self.constraints:
            factor = self.data.factors[c.limit][seg][:, None]
            values = samples.tau if c.limit == "torque" else c.values(samples.q, samples.qd, samples.qdd)
            out.append((np.abs(values) / c.bounds() / factor).max(axis=1))
        return np.stack(out, axis=1)

    def _lower(self, i: int, xi: float) -> float:
        """Smallest x_{i+1} the inequalities of plan segment i allow given x_i = xi."""
        if self._fast is None:
            return _lower_bound(self.seg, i, xi)
        la, lb = self._low
        return max(0.0, float((la[i] * xi + lb[i]).max()))

    # ------------------------------------------------------------------ stopping
    def _stop_distance(self, i: int, s: float, x: float) -> float:
        """Shortest distance from (s, x) to rest inside plan segment i with constant s̈: the largest lower
        bound on s̈ of the segment's rows at its start (at x), its midpoint (x/2) and its end (at rest)."""
        d = self.data
        span = max(float(d.s[i + 1]) - s, 0.0)
        if x <= 0.0 or span <= 0.0:
            return 0.0
        u = max(_u_lower(d.rows, i, x), _u_lower(d.mid, i, 0.5 * x), _u_lower(d.rows, i + 1, 0.0))
        return span if not u < 0.0 else min(span, x / (2.0 * -u))


def _fast_arrays(seg: SegmentRows):
    """Without viscous rows each bound is linear in x_i: x_{i+1} ≥ la·x_i + lb over the rows with q2 < 0,
    x_{i+1} ≤ (uw − ua·x_i)·ub over those with q2 > 0 (ub = 1/q2), where uw − ua·x_i ≥ 0."""
    if seg.viscous:
        return None
    q2 = seg.q2
    low, high = q2 < 0, q2 > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        la = np.where(low, seg.p2 / np.where(low, -q2, 1.0), 0.0)
        lb = np.where(low, -seg.W / np.where(low, -q2, 1.0), -np.inf)
        ub = np.where(high, 1.0 / np.where(high, q2, 1.0), 0.0)
    ua = np.where(high, seg.p2, 0.0)
    uw = np.where(high, seg.W, 1.0)
    return la, lb, ua, np.where(high, ub, np.inf), uw


def _packed_lower(la: np.ndarray, lb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(la, lb) with each segment's rows that bound x_{i+1} from below first and only as many columns as the
    segment with most of them has (the rest la = 0, lb = −inf), then a column la = lb = 0 (x_{i+1} ≥ 0): the
    same max(0, max(la·x_i + lb)) as one max, at a third of the work in the stop pass (most rows bound
    from above or are neutral)."""
    useful = np.isfinite(lb)
    width = max(1, int(useful.sum(axis=1).max())) if useful.size else 1
    order = np.argsort(~useful, axis=1, kind="stable")[:, :width]
    pla, plb = np.take_along_axis(la, order, axis=1), np.take_along_axis(lb, order, axis=1)
    keep = np.take_along_axis(useful, order, axis=1)
    zero = np.zeros((len(la), 1))
    return (np.ascontiguousarray(np.hstack([np.where(keep, pla, 0.0), zero])),
            np.ascontiguousarray(np.hstack([np.where(keep, plb, -np.inf), zero])))


def _generic_bounds(seg: SegmentRows, j: int, xi: float) -> tuple[float, float]:
    up = float(seg.forward_bound(np.array([j]), np.array([xi] * (j + 1) + [0.0]))[0])
    return _lower_bound(seg, j, xi), min(up, float(seg.caps[j + 1]))


def _lower_bound(seg: SegmentRows, j: int, xi: float) -> float:
    """Smallest x_{j+1} the inequalities of window segment j allow given x_j = xi (0 if rest is allowed)."""
    yi = np.sqrt(xi)
    rho = seg.W[j] - seg.p2[j] * xi - (seg.p1[j] * yi if seg.viscous else 0.0)
    q2, q1 = seg.q2[j], seg.q1[j] if seg.viscous else np.zeros_like(seg.q2[j])
    need = (rho < 0) & ((q2 < 0) | ((q2 == 0) & (q1 < 0)))
    if not need.any():
        return 0.0
    g, dd, r = -q2[need], -q1[need], -rho[need]
    with np.errstate(divide="ignore", invalid="ignore"):
        quad = (-dd + np.sqrt(dd * dd + 4.0 * g * r)) / (2.0 * np.where(g > 0, g, 1.0))
        lin = r / np.where(dd != 0, dd, 1.0)
        y = np.where(g > 0, quad, lin)
    return float(np.max(y) ** 2)


def _u_lower(rows, i: int, x: float) -> float:
    """Largest lower bound on s̈ of point i's rows at x = ṡ² (−inf if none)."""
    y = np.sqrt(max(x, 0.0))
    a, rest = rows.a[i], rows.b[i] * x + rows.e[i] * y
    with np.errstate(divide="ignore", invalid="ignore"):
        lb = np.where(a > 0, (rows.lo[i] - rest) / np.where(a > 0, a, 1.0),
                      np.where(a < 0, (rows.hi[i] - rest) / np.where(a < 0, a, 1.0), -np.inf))
    lb = lb[np.isfinite(lb)]
    return float(lb.max()) if lb.size else -np.inf


def reference_stopping_distance(retimer: Retimer, s0: float, sd0: float, substeps: int = 40) -> float:
    """The shortest stop the limits allow from (s0, sd0), as a yardstick for :meth:`Retimer.retime` at
    factor 0: an integration of dx/ds = 2·s̈_min(s, x) (the midpoint rule: second order) with the
    constraints' own rows (at the bounds times the move's factors) evaluated every 1/``substeps`` of each
    plan segment and halfway (no segments, no interpolated rows). Path units."""
    from vsgate.planner.constraint.constraints import PathPoints, Rows

    d = retimer.data
    x = float(sd0) ** 2
    if x <= 0.0:
        return 0.0
    i = int(d.segment(s0))
    while i < len(d.s) - 1:
        a, b = max(float(s0), float(d.s[i])), float(d.s[i + 1])
        n = max(1, int(np.ceil(substeps * (b - a) / (d.s[i + 1] - d.s[i]) - 1e-9)))
        s_fine, h = a + (b - a) * np.arange(n) / n, (b - a) / n
        at = np.stack([s_fine, s_fine + 0.5 * h], axis=1).ravel()  # each step's start, then its middle
        parts = []
        for c in retimer.constraints:
            rows, f = c.rows(PathPoints.of(d.path, at)), float(d.factors[c.limit][i])
            room = (1.0 - f) * (np.asarray(c.bounds(), float) if c.limit != "velocity" else 0.0)
            parts.append(Rows(rows.a, rows.b, rows.e, rows.lo + room, rows.hi - room, rows.limit, rows.joint))
        rows = Rows(*(np.hstack([getattr(r, k) for r in parts]) for k in ("a", "b", "e", "lo", "hi")),
                    sum((r.limit for r in parts), ()), sum((r.joint for r in parts), ()))
        for k in range(n):
            # s̈_min ≥ 0 where the path admits no deceleration: x then grows, as the stop's does
            u = _u_lower(rows, 2 * k, x)
            if u < 0.0 and x + u * h <= 0.0:  # at rest before the middle of the step
                return float(s_fine[k] - s0 + x / (-2.0 * u))
            u = _u_lower(rows, 2 * k + 1, x + u * h)
            if u < 0.0 and x + 2.0 * u * h <= 0.0:
                return float(s_fine[k] - s0 + x / (-2.0 * u))
            x += 2.0 * u * h
        i += 1
    return float(d.s[-1] - s0)
