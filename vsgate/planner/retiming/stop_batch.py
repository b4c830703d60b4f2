"""Stops along the path from many states at once: the stop table of a running motion.

:meth:`vsgate.planner.retiming.retime.Retimer.profile` at factor 0 computes one stop along the path (a forward pass at
the minimum admissible s̈ from (s0, ṡ0) to rest) in a few milliseconds, most of it numpy overhead on small
arrays (the rows of the partial first segment, its inequalities). A servo loop that must hand a stop over in
the next cycle needs one for every sample ahead, one per cycle, so they are computed here for a batch of
states in one go, with the same arithmetic:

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

The profiles equal :meth:`Retimer.profile`'s to rounding (tests/test_stop_batch.py). Plans with viscous
friction rows (no linear bounds) fall back to one :meth:`Retimer.profile` per state.
"""
from __future__ import annotations

import numpy as np

from vsgate.errors import InfeasibleError
from vsgate.planner.constraint.constraints import Rows
from vsgate.planner.retiming.retime import SAMPLE_TOLERANCE, Retimer
from vsgate.planner.retiming.retime_data import RetimeData
from vsgate.planner.samples import SampledTrajectory
from vsgate.planner.vs.segments import SegmentRows
from vsgate.planner.trajectory import TimedProfile

FIELDS = ("a", "b", "e", "lo", "hi")


def rows_at_many(data: RetimeData, s: np.ndarray) -> Rows:
    """The rows at path coordinates ``s`` (one point each), as :func:`rows_at` interpolates them."""
    s = np.asarray(s, float)
    i = data.segment(s)
    s0, s1 = data.s[i], data.s[i + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(s1 > s0, (s - s0) / np.where(s1 > s0, s1 - s0, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)[:, None]
    w0, wm, w1 = (1 - t) * (1 - 2 * t), 4 * t * (1 - t), t * (2 * t - 1)
    rest = np.zeros(len(data.s), bool)
    rest[data.rest_points[(data.rest_points >= 0) & (data.rest_points < len(data.s))]] = True
    stop0, stop1 = rest[i][:, None], rest[i + 1][:, None]
    mid_ok = np.isfinite(data.mid.lo[i]) & np.isfinite(data.mid.hi[i])
    out = []
    for name in FIELDS:
        g0, g1 = getattr(data.rows, name)[i], getattr(data.rows, name)[i + 1]
        gm = getattr(data.mid, name)[i]
        with np.errstate(invalid="ignore"):
            both0 = np.isfinite(gm) & np.isfinite(g1)
            g0 = np.where(stop0, np.where(both0, 2.0 * gm - g1, g1), g0)
            both1 = np.isfinite(gm) & np.isfinite(g0)
            g1 = np.where(stop1, np.where(both1, 2.0 * gm - g0, g0), g1)
            same = g0 == g1
            lin = np.where(same, g0, (1 - t) * g0 + t * g1)
            quad = np.where(same & (gm == g0), g0, w0 * g0 + wm * gm + w1 * g1)
            ok = mid_ok & np.isfinite(gm) & np.isfinite(quad)
            out.append(np.where(ok, quad, lin))
    return Rows(*out, data.rows.limit, data.rows.joint)


def _interleave(a: Rows, b: Rows) -> Rows:
    """Points a0, b0, a1, b1, … (each (B, R) -> (2B, R))."""
    parts = []
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        z = np.empty((2 * x.shape[0], x.shape[1]))
        z[0::2], z[1::2] = x, y
        parts.append(z)
    return Rows(*parts, a.limit, a.joint)


def _first_lower(r: Retimer, s0: np.ndarray, i: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Smallest admissible x at s_{i+1} from x0 at s0 inside segment i, for every start (the inequalities
    :meth:`Retimer._first_segment` builds: rows at s0, at s_{i+1} and at the partial segment's midpoint)."""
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
    q2, p2, W = seg.q2[k], seg.p2[k], seg.W[k]
    low = q2 < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(low, (p2 * x0[:, None] - W) / np.where(low, -q2, 1.0), -np.inf)
    return np.maximum(bound.max(axis=1), 0.0)


def _u_lower_many(rows: Rows, i: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Per state, the largest lower bound on s̈ of point i's rows at x = ṡ² (−inf if none)."""
    y = np.sqrt(np.maximum(x, 0.0))[:, None]
    a = rows.a[i]
    rest = rows.b[i] * x[:, None] + rows.e[i] * y
    with np.errstate(divide="ignore", invalid="ignore"):
        lb = np.where(a > 0, (rows.lo[i] - rest) / np.where(a > 0, a, 1.0),
                      np.where(a < 0, (rows.hi[i] - rest) / np.where(a < 0, a, 1.0), -np.inf))
    lb = np.where(np.isfinite(lb), lb, -np.inf)
    return lb.max(axis=1)


def _stop_distance_many(r: Retimer, i: np.ndarray, s: np.ndarray, x: np.ndarray) -> np.ndarray:
    """:meth:`Retimer._stop_distance` for every state."""
    d = r.data
    span = np.maximum(d.s[i + 1] - s, 0.0)
    u = np.maximum(np.maximum(_u_lower_many(d.rows, i, x), _u_lower_many(d.mid, i, 0.5 * x)),
                   _u_lower_many(d.rows, i + 1, np.zeros_like(x)))
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.where(u < 0.0, np.minimum(span, x / (2.0 * -np.where(u < 0.0, u, -1.0))), span)
    return np.where((x <= 0.0) | (span <= 0.0), 0.0, dist)


def stop_profiles(r: Retimer, s0: np.ndarray, sd0: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(s, x) grid profiles of the stops along the path from every state (s0, ṡ0): ``Retimer.profile(s, ṡ, 0)``."""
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
    la, lb = r._fast[0], r._fast[1]
    xs = [x0]  # x at the grid points reached, per step
    x = x0.copy()
    first_lo = np.zeros(len(s0))
    if partial.any():
        first_lo[partial] = _first_lower(r, s0[partial], i[partial], x0[partial])
    active = np.ones(len(s0), bool)
    resting: list[np.ndarray] = []
    ends = np.zeros(len(s0), int)  # step j at which each state leaves
    s_end = np.zeros(len(s0))
    n_last = len(d.s) - 1
    j = 0
    while active.any():
        a = np.nonzero(active)[0]
        seg = i[a] + j
        beyond = seg >= n_last  # the pass reached the path's end (rest there): Retimer.profile's loop ends
        if j == 0:
            lo = np.where(partial[a], first_lo[a], np.maximum((la[seg] * x[a, None] + lb[seg]).max(axis=1), 0.0))
        else:
            safe = np.minimum(seg, n_last - 1)
            lo = np.maximum((la[safe] * x[a, None] + lb[safe]).max(axis=1), 0.0)
        stop = (lo <= 0.0) & ~beyond
        if stop.any():  # rest is reachable in this segment: its stopping distance once the pass is over
            b = a[stop]
            ends[b] = j
            active[b] = False
            resting.append(b)
        done = a[beyond]
        ends[done] = j
        s_end[done] = np.nan  # ends on the last grid point
        active[done] = False
        go = active[a]
        x_next = x.copy()
        x_next[a[go]] = lo[go]
        x = x_next
        xs.append(x.copy())
        j += 1
    if resting:
        b = np.concatenate(resting)
        seg = i[b] + ends[b]
        here = np.where(ends[b] == 0, s0[b], d.s[np.minimum(seg, n_last)])
        x_at = np.array([xs[e][n] for e, n in zip(ends[b], b)])
        s_end[b] = here + _stop_distance_many(r, seg, here, x_at)
    for n, b in enumerate(idx):
        out[b] = _assemble(d, s0[n], int(i[n]), int(ends[n]), [xs[k][n] for k in range(ends[n] + 1)], s_end[n])
    return out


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

