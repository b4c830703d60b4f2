"""Stops along the path from many states at once: the stop table of a running motion.

:meth:`vsgate.planner.retiming.retime.Retimer.profile` at factor 0 computes one stop along the path (a forward pass at
the minimum admissible s̈ from (s0, ṡ0) to rest) in a few milliseconds, most of it numpy overhead on small
arrays (the rows of the partial first segment, its inequalities). A servo loop that must hand a stop over in
the next cycle needs one for every sample ahead, one per cycle, so they are computed here for a batch of
states in one go, with the same arithmetic:

- on the stop grid (:attr:`Retimer.stopper`: plan segments split where their rows change, as
  :meth:`Retimer.profile` stops);
- the rows at every start s0 and at the midpoints of the partial first segments, interpolated as
  :func:`vsgate.planner.retiming.retime_data.rows_at` does, for all starts at once (:func:`rows_at_many`);
- the first segments' inequalities in one :meth:`SegmentRows._build` over pairs of points, and their
  smallest admissible end x (the coupled rows that ``decouple`` turns into caps only bound x from above, so
  the lower bound needs no decoupling);
- the forward pass over the plan's segments for every state in step (the linear bounds of
  ``Retimer._fast``), each state leaving when rest becomes reachable, and its last segment's stopping
  distance (the rows at both ends and the midpoint);
- the samples of all the stops: one path evaluation, one torque evaluation and one limit check (1.001) for
  all of them, then split per stop.

The profiles equal :meth:`Retimer.profile`'s to rounding (tests/test_stop_grid.py). Plans with viscous
friction rows (no linear bounds) fall back to one :meth:`Retimer.profile` per state.
"""
from __future__ import annotations

import numpy as np

from vsgate.errors import InfeasibleError
from vsgate.planner.constraint.constraints import Rows
from vsgate.planner.retiming.retime import SAMPLE_TOLERANCE, Retimer
from vsgate.planner.retiming.retime_data import RetimeData, rows_at_many, u_lower_many  # noqa: F401 - rows_at_many: here for callers
from vsgate.planner.samples import SampledTrajectory
from vsgate.planner.vs.segments import SegmentRows
from vsgate.planner.trajectory import TimedProfile

FIELDS = ("a", "b", "e", "lo", "hi")


def _interleave(a: Rows, b: Rows) -> Rows:
    """Points a0, b0, a1, b1, … (each (B, R) -> (2B, R))."""
    parts = []
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        z = np.empty((2 * x.shape[0], x.shape[1]))
        z[0::2], z[1::2] = x, y
        parts.append(z)
    return Rows(*parts, a.limit, a.joint)


def partial_segment_rows(r: Retimer, s0: np.ndarray, i: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q2, p2, W) of the inequalities of the partial segment from s0 to s_{i+1} for every start (rows at s0,
    at s_{i+1} and at the partial segment's midpoint, as :meth:`Retimer._first_segment` builds them): row by
    row q2·x1 ≤ W − p2·x0 between x0 = ṡ² at s0 and x1 at s_{i+1}."""
    d = r.data
    end = d.s[i + 1]
    start_rows = rows_at_many(d, s0)
    end_rows = Rows(*(getattr(d.rows, f)[i + 1] for f in FIELDS), d.rows.limit, d.rows.joint)
    points = _interleave(start_rows, end_rows)
    grid = np.empty(2 * len(s0))
    grid[0::2], grid[1::2] = s0, end
    mids = rows_at_many(d, np.repeat(0.5 * (s0 + end), 2)[:-1])  # the odd segments join two starts: unused
    seg = SegmentRows._build(points, grid, d.options.discretization, mids)
    k = np.arange(0, 2 * len(s0), 2)
    return seg.q2[k], seg.p2[k], seg.W[k]


def _first_lower(r: Retimer, s0: np.ndarray, i: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Smallest admissible x at s_{i+1} from x0 at s0 inside segment i, for every start (the inequalities
    :meth:`Retimer._first_segment` builds: rows at s0, at s_{i+1} and at the partial segment's midpoint)."""
    q2, p2, W = partial_segment_rows(r, s0, i)
    low = q2 < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(low, (p2 * x0[:, None] - W) / np.where(low, -q2, 1.0), -np.inf)
    return np.maximum(bound.max(axis=1), 0.0)


def _stop_distance_many(r: Retimer, i: np.ndarray, s: np.ndarray, x: np.ndarray) -> np.ndarray:
    """:meth:`Retimer._stop_distance` for every state."""
    d = r.data
    span = np.maximum(d.s[i + 1] - s, 0.0)
    u = np.maximum(np.maximum(u_lower_many(d.rows, i, x), u_lower_many(d.mid, i, 0.5 * x)),
                   u_lower_many(d.rows, i + 1, np.zeros_like(x)))
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.where(u < 0.0, np.minimum(span, x / (2.0 * -np.where(u < 0.0, u, -1.0))), span)
    return np.where((x <= 0.0) | (span <= 0.0), 0.0, dist)


def stop_profiles(r: Retimer, s0: np.ndarray, sd0: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(s, x) grid profiles of the stops along the path from every state (s0, ṡ0): ``Retimer.profile(s, ṡ, 0)``,
    on the stop grid as that one (:attr:`Retimer.stopper`)."""
    r = r.stopper
    d = r.data
    s0 = np.clip(np.asarray(s0, float), d.s[0], d.s[-1])
    x0 = np.maximum(np.asarray(sd0, float), 0.0) ** 2
    if r._fast is None:
        return [r.profile(float(a), float(np.sqrt(b)), 0.0) for a, b in zip(s0, x0)]
    out: list = [None] * len(s0)
    trivial = (s0 >= d.s[-1]) | (x0 == 0.0)
    for b in np.nonzero(trivial)[0]:
        out[b] = (np.array([s0[b]]), np.array([0.0]))
    idx = np.nonzero(~trivial)[0]
    if not idx.size:
        return out
    s0, x0 = s0[idx], x0[idx]
    i = d.segment(s0)
    # onto the grid point when s0 is one to rounding (Retimer._start)
    snap = (d.s[i + 1] - s0 <= 1e-9 * (d.s[i + 1] - d.s[i])) & (i + 1 < len(d.s) - 1)
    i = np.where(snap, i + 1, i)
    s0 = np.where(snap, d.s[i], s0)
    partial = s0 > d.s[i]
    la, lb = r._low  # the rows that bound x from below, packed (Retimer._low)
    first_lo = np.zeros(len(s0))
    if partial.any():
        first_lo[partial] = _first_lower(r, s0[partial], i[partial], x0[partial])
    n_last = len(d.s) - 1
    lo0 = np.where(partial, first_lo, np.maximum((la[i] * x0[:, None] + lb[i]).max(axis=1), 0.0))
    xs, ends, at_end = _stop_pass(la, lb, i, x0, lo0, n_last)
    s_end = np.where(at_end, np.nan, 0.0)  # nan: ends on the last grid point
    b = np.nonzero(~at_end)[0]
    if b.size:  # rest is reachable in segment i + ends: its stopping distance
        seg = i[b] + ends[b]
        here = np.where(ends[b] == 0, s0[b], d.s[np.minimum(seg, n_last)])
        s_end[b] = here + _stop_distance_many(r, seg, here, xs[ends[b], b])
    for n, b in enumerate(idx):
        out[b] = _assemble(d, s0[n], int(i[n]), int(ends[n]), xs[:ends[n] + 1, n], s_end[n])
    return out


def _stop_pass(la: np.ndarray, lb: np.ndarray, i: np.ndarray, x0: np.ndarray, lo0: np.ndarray, n_last: int):
    """The forward pass at the minimum admissible s̈ for every state in step: from x0 in segment i, x at the
    end of each segment max(0, max(la·x + lb)) (lo0 for the first) until it is 0 (rest is reachable in that
    segment) or the path's end is reached. (xs, ends, at_end): xs[j, n] the x of state n at the start of its
    j-th segment, ends[n] its last step, at_end[n] whether it reached the path's end. The active states are
    only compacted when one leaves: a step costs a handful of array operations (the stop grid is fine)."""
    xs = np.empty((int(n_last - i.min()) + 2, len(x0)))
    xs[0] = x0
    ends, at_end = np.zeros(len(x0), int), np.zeros(len(x0), bool)
    a, seg, lo = np.arange(len(x0)), i.copy(), lo0
    next_end = int((n_last - seg).min())  # the first step at which a state reaches the path's end
    j = 0
    while True:
        xs[j + 1, a] = lo
        stop = lo <= 0.0
        if stop.any():
            ends[a[stop]] = j
            keep = ~stop
            a, seg, lo = a[keep], seg[keep], lo[keep]
            if not a.size:
                break
        j += 1
        seg += 1
        if j >= next_end:
            end = seg >= n_last
            ends[a[end]], at_end[a[end]] = j, True
            a, seg, lo = a[~end], seg[~end], lo[~end]
            if not a.size:
                break
            next_end = j + int((n_last - seg).min())
        lo = (la[seg] * lo[:, None] + lb[seg]).max(axis=1)  # ≥ 0: the packed rows end with x ≥ 0
    return xs, ends, at_end


def _assemble(d: RetimeData, s0: float, i: int, j: int, xs: list[float], s_end: float):
    grid = np.concatenate([[s0], d.s[i + 1:i + j + 1]])
    x = np.asarray(xs, float)
    if np.isnan(s_end):  # ran to the path's end
        return grid, np.maximum(x, 0.0)
    if not s_end > grid[j]:  # at rest already, to rounding
        return grid[:j + 1], np.append(x[:j], 0.0)
    return np.append(grid[:j + 1], s_end), np.append(x[:j + 1], 0.0)


def sample_many(profiles: list[tuple[np.ndarray, np.ndarray]], period: float):
    """(s, ṡ, s̈, sizes) of every grid profile (s, x) sampled at t = k·period, k = 1…K, the last at its end at
    rest (as :meth:`Retimer.sample` with ``first=1`` samples one through :class:`TimedProfile`), for all the
    profiles in one pass; ``sizes`` the number of samples of each."""
    lens = np.array([len(p[0]) for p in profiles])
    S = np.concatenate([p[0] for p in profiles]).astype(float)
    X = np.maximum(np.concatenate([p[1] for p in profiles]).astype(float), 0.0)
    ends = np.cumsum(lens) - 1  # the last grid point of each profile
    starts = ends - lens + 1
    within = np.ones(len(S) - 1, bool)
    within[ends[:-1]] = False  # no segment from one profile to the next
    seg = np.nonzero(within)[0]
    sdg = np.sqrt(X)
    ds = S[seg + 1] - S[seg]
    denom = sdg[seg] + sdg[seg + 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        dt = np.where(denom > 0, 2.0 * ds / np.where(denom > 0, denom, 1.0), np.inf)
        u = np.where(ds > 0, (X[seg + 1] - X[seg]) / (2.0 * np.where(ds > 0, ds, 1.0)), 0.0)
    if not np.all(np.isfinite(dt)):
        raise InfeasibleError("a stop profile comes to rest before its end")
    owner = np.searchsorted(ends, seg)  # profile of each segment
    duration = np.bincount(owner, weights=dt, minlength=len(profiles))
    offset = np.concatenate([[0.0], np.cumsum(duration + 1.0)[:-1]])  # profiles apart in one time line
    t_start = offset[owner] + (np.cumsum(dt) - dt - np.concatenate([[0.0], np.cumsum(duration)])[owner])
    n = np.where(lens < 2, 1, np.maximum(1, np.ceil(duration / period - 1e-9).astype(int)))
    who = np.repeat(np.arange(len(profiles)), n)
    k = np.arange(len(who)) - np.repeat(np.cumsum(n) - n, n) + 1
    t_local = np.minimum(k * period, duration[who])
    i = np.clip(np.searchsorted(t_start, offset[who] + t_local, side="right") - 1, 0, len(seg) - 1) if len(seg) else \
        np.zeros(len(who), int)
    single = lens[who] < 2
    if len(seg):
        tau = offset[who] + t_local - t_start[i]
        g = seg[i]
        sd = np.maximum(sdg[g] + u[i] * tau, 0.0)
        s = np.clip(S[g] + sdg[g] * tau + 0.5 * u[i] * tau * tau, S[g], S[g + 1])
        sdd = u[i].copy()
    else:
        s, sd, sdd = np.zeros(len(who)), np.zeros(len(who)), np.zeros(len(who))
    last = np.cumsum(n) - 1
    s[last], sd[last], sdd[last] = S[ends], 0.0, 0.0
    s[single], sd[single], sdd[single] = S[starts][who[single]], 0.0, 0.0
    return s, sd, sdd, n


def stop_tails(r: Retimer, s0: np.ndarray, sd0: np.ndarray) -> list[SampledTrajectory | str]:
    """The samples of the stops along the path from every state (each from one period after its state, the
    last at rest; as :meth:`Retimer.retime` at factor 0), checked against every limit (1.001); a stop that
    fails its check is the error message instead."""
    profiles = stop_profiles(r, s0, sd0)
    period = r.data.period
    ss, sd, sdd, sizes = sample_many(profiles, period)
    path = r.data.path
    q, dq, ddq = path(ss, 0), path(ss, 1), path(ss, 2)
    qd = dq * sd[:, None]
    qdd = dq * sdd[:, None] + ddq * (sd * sd)[:, None]
    tau = r.torque.values(q, qd, qdd)
    whole = SampledTrajectory(q=q, period=period, qd=qd, qdd=qdd, tau=tau, s=ss, sd=sd, sdd=sdd)
    peak = r.utilization(whole).max(axis=1)
    out: list = []
    start = 0
    for n in sizes:
        stop = start + int(n)
        worst = float(peak[start:stop].max())
        if worst > SAMPLE_TOLERANCE:
            out.append(f"re-timed samples reach {worst:.4f} of a limit near s = {ss[start + int(np.argmax(peak[start:stop]))]:.6g}")
        else:
            out.append(SampledTrajectory(q=q[start:stop], period=period, qd=qd[start:stop], qdd=qdd[start:stop],
                                         tau=tau[start:stop], s=ss[start:stop], sd=sd[start:stop],
                                         sdd=sdd[start:stop]))
        start = stop
    return out


def first_part(r: Retimer, s0: float, sd0: float, factor: float, samples: int) -> SampledTrajectory:
    """An override's first splice, short to compute: the rest at ``factor`` (as :meth:`Retimer.retime`) for its
    first ``samples`` samples, then from the last of them a stop along the path (so that, spliced alone, it
    ends at rest on the path); the whole rest re-timed from a sample before the stop replaces it later. The
    whole rest when it is that short anyway. Checked against every limit (1.001)."""
    s, x = r.profile(s0, sd0, factor)
    period = r.data.period
    if len(s) < 2 or TimedProfile(s, x).duration <= (samples + 1) * period:
        return r.sample(s, x, first=1)
    ss, sd, sdd = TimedProfile(s, x).at(np.arange(1, samples + 1) * period)
    head = r._samples(ss, sd, sdd)
    stop = check_tail(stop_tails(r, ss[-1:], sd[-1:])[0])
    whole = SampledTrajectory(period=period, **{k: np.concatenate([getattr(head, k), getattr(stop, k)])
                                                for k in ("q", "qd", "qdd", "tau", "s", "sd", "sdd")})
    r._check(whole)
    return whole


def check_tail(tail: SampledTrajectory | str) -> SampledTrajectory:
    """A tail of :func:`stop_tails`, or InfeasibleError with its message."""
    if isinstance(tail, str):
        raise InfeasibleError(tail)
    return tail

