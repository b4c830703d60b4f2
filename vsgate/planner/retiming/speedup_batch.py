"""Speed-up parts from many states at once: the first splices of an override that raises the speed, kept ready
beside the stops of a running motion's stop table (:mod:`vsgate.gateway.motion_control.stop_table`).

A part from the state (s0, ṡ0) at factor f is what :meth:`vsgate.planner.retiming.retime.Retimer.profile` does
at f from below the target for a while, then a stop along the path:

- it accelerates at the largest admissible s̈ (x_{k+1} = min(U_k, f²·x*_{k+1}), U_k the largest x_{k+1} the
  inequalities of segment k allow given x_k, x = ṡ²) until it meets f²·x*, then follows it (admissible: f·ṡ*
  scales s̈ by f², every row is linear in (s̈, ṡ²));
- at the first grid point at least ``horizon`` s after its start it stops along the path at the minimum
  admissible s̈ (:func:`vsgate.planner.retiming.stop_batch.stop_profiles` from that grid point), or it ends at
  rest at the path's end when it gets there first;
- its samples (from one period after the state, the last at rest) are checked against every limit (1.001).

All states of a batch go through the forward pass in step (the linear bounds of ``Retimer._fast``); the
partial first segment's upper bound comes from its own inequalities (rows at s0, at s_{i+1}, at the midpoint),
as :func:`vsgate.planner.retiming.stop_batch._first_lower` builds them for the lower bound, capped by the plan's
caps at s_{i+1}. A state already at or above f·ṡ* has no speed-up part (the message says so). Plans without
linear bounds (viscous friction rows) have none either: their override's first part is computed on request.
"""
from __future__ import annotations

import numpy as np

from vsgate.errors import InfeasibleError
from vsgate.planner.retiming.retime import MEET_TOL, SAMPLE_TOLERANCE, Retimer
from vsgate.planner.retiming.stop_batch import partial_segment_rows, sample_many, stop_profiles
from vsgate.planner.samples import SampledTrajectory

#: a state within this of f·ṡ* (relative) is not below it: no speed-up
ABOVE_TOL = 1e-6


def _first_upper(r: Retimer, s0: np.ndarray, i: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Largest admissible x at s_{i+1} from x0 at s0 inside segment i, for every start (the rows with q2 > 0 of
    the partial segment's inequalities, as ``_fast_arrays`` reads them), capped by the plan's caps there."""
    q2, p2, W = partial_segment_rows(r, s0, i)
    high = q2 > 0
    room = W - p2 * x0[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        up = np.where(high & (room >= 0), room / np.where(high, q2, 1.0), np.inf).min(axis=1)
    return np.minimum(up, r.seg.caps[i + 1])


def speedup_profiles(r: Retimer, s0: np.ndarray, sd0: np.ndarray, factor,
                     horizon: float) -> list[tuple[np.ndarray, np.ndarray] | str]:
    """(s, x) grid profiles of the speed-up parts at ``factor`` (one for all, or one per state) from every
    state (s0, ṡ0) (see the module docstring), each ending at rest; a state without one is the reason instead
    (a str)."""
    d = r.data
    if r._fast is None:
        return ["no linear bounds (viscous friction rows): computed on request"] * len(s0)
    la, lb, ua, ub, uw = r._fast
    s0 = np.clip(np.asarray(s0, float), d.s[0], d.s[-1])
    factor = np.broadcast_to(np.asarray(factor, float), s0.shape)
    f2 = factor ** 2
    x0 = np.maximum(np.asarray(sd0, float), 0.0) ** 2
    n_last = len(d.s) - 1
    i = np.minimum(d.segment(s0), n_last - 1)
    snap = (d.s[i + 1] - s0 <= 1e-9 * (d.s[i + 1] - d.s[i])) & (i + 1 < n_last)  # onto the grid point
    i = np.where(snap, i + 1, i)
    s0 = np.where(snap, d.s[i], s0)
    t = (s0 - d.s[i]) / (d.s[i + 1] - d.s[i])
    target0 = f2 * ((1 - t) * d.x[i] + t * d.x[i + 1])
    out: list = [None] * len(s0)
    below = (x0 < target0 * (1 - ABOVE_TOL)) & (s0 < d.s[-1])
    for b in np.nonzero(~below)[0]:
        out[b] = f"already at or above {factor[b]:g} x the time-optimal speed: no speed-up part"
    idx = np.nonzero(below)[0]
    if not idx.size:
        return out
    s0, x0, i, f2 = s0[idx], x0[idx], i[idx], f2[idx]
    partial = s0 > d.s[i]
    first_up = np.full(len(s0), np.inf)
    if partial.any():
        first_up[partial] = _first_upper(r, s0[partial], i[partial], x0[partial])
    xs = [x0.copy()]
    x, met = x0.copy(), np.zeros(len(s0), bool)
    elapsed = np.zeros(len(s0))
    steps = np.zeros(len(s0), int)  # grid points reached after s0
    bad = np.zeros(len(s0), bool)
    active = np.ones(len(s0), bool)
    j = 0
    while active.any():
        a = np.nonzero(active)[0]
        seg = i[a] + j
        want = f2[a] * d.x[seg + 1]
        if j == 0:
            up = np.where(partial[a], first_up[a], _fast_up(r, seg, x[a]))
        else:
            up = _fast_up(r, seg, x[a])
        lo = np.maximum((la[seg] * x[a, None] + lb[seg]).max(axis=1), 0.0)
        nxt = np.where(met[a], want, np.minimum(want, up))
        bad[a] |= ~met[a] & (nxt < lo * (1 - 1e-9) - 1e-300)
        met[a] |= np.abs(nxt - want) <= MEET_TOL * np.maximum(want, 1e-300)
        here = np.where(j == 0, s0[a], d.s[seg])
        root = np.sqrt(x[a]) + np.sqrt(nxt)
        with np.errstate(divide="ignore"):
            elapsed[a] += np.where(root > 0, 2.0 * (d.s[seg + 1] - here) / np.where(root > 0, root, 1.0), np.inf)
        x_next = x.copy()
        x_next[a] = nxt
        x = x_next
        xs.append(x.copy())
        steps[a] = j + 1
        active[a] = ~((seg + 1 >= n_last) | (elapsed[a] >= horizon) | bad[a])
        j += 1
    cut = i + steps  # the grid point each part's stop starts from
    going = (cut < n_last) & ~bad
    stops = stop_profiles(r, d.s[cut[going]], np.sqrt(x[going])) if going.any() else []
    stop_of = dict(zip(np.nonzero(going)[0], stops))
    for n, b in enumerate(idx):
        if bad[n]:
            out[b] = f"no admissible s̈ accelerating from s = {s0[n]:.6g}"
            continue
        grid = np.concatenate([[s0[n]], d.s[i[n] + 1:cut[n] + 1]])
        xg = np.array([xs[k][n] for k in range(steps[n] + 1)])
        if n in stop_of:
            ss, sx = stop_of[n]
            grid, xg = np.concatenate([grid, ss[1:]]), np.concatenate([xg, sx[1:]])
        else:
            xg[-1] = 0.0  # at the path's end, at rest
        out[b] = (grid, np.maximum(xg, 0.0))
    return out


def _fast_up(r: Retimer, seg: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Largest x_{seg+1} the linear bounds of plan segments ``seg`` allow given x_seg = ``x`` (vectorised
    ``Retimer._bounds``'s upper side), capped by the plan's caps."""
    la, lb, ua, ub, uw = r._fast
    room = uw[seg] - ua[seg] * x[:, None]
    with np.errstate(invalid="ignore"):
        up = np.where(room >= 0, room * ub[seg], np.inf).min(axis=1)
    return np.minimum(up, r.seg.caps[seg + 1])


def profile_tails(r: Retimer, profiles: list) -> list[SampledTrajectory | str]:
    """The samples of grid profiles (s, x) ending at rest (each from one period after its start, the last at
    rest), checked against every limit (1.001); an entry that is a str, or that fails its check, is the
    reason instead."""
    good = [j for j, p in enumerate(profiles) if not isinstance(p, str)]
    out: list = list(profiles)
    if not good:
        return out
    period = r.data.period
    try:
        ss, sd, sdd, sizes = sample_many([profiles[j] for j in good], period)
    except InfeasibleError as exc:
        return [p if isinstance(p, str) else str(exc) for p in profiles]
    whole = r._samples(ss, sd, sdd)
    peak = r.utilization(whole).max(axis=1)
    start = 0
    for j, m in zip(good, sizes):
        stop = start + int(m)
        worst = float(peak[start:stop].max())
        if worst > SAMPLE_TOLERANCE:
            where = ss[start + int(np.argmax(peak[start:stop]))]
            out[j] = f"speed-up samples reach {worst:.4f} of a limit near s = {where:.6g}"
        else:
            out[j] = whole.window(start, stop)
        start = stop
    return out


def speedup_tails(r: Retimer, s0: np.ndarray, sd0: np.ndarray, factor,
                  horizon: float) -> list[SampledTrajectory | str]:
    """The samples of the speed-up parts at ``factor`` (one, or one per state) from every state (or why there
    is none)."""
    return profile_tails(r, speedup_profiles(r, s0, sd0, factor, horizon))


def speedup_tails_many(r: Retimer, s0: np.ndarray, sd0: np.ndarray, factors,
                       horizon: float) -> list[list[SampledTrajectory | str]]:
    """Per factor of ``factors``, :func:`speedup_tails` from every state: all in one pass (the states repeated
    once per factor)."""
    s0, sd0 = np.asarray(s0, float), np.asarray(sd0, float)
    n = len(s0)
    f = np.repeat(np.asarray(factors, float), n)
    tails = speedup_tails(r, np.tile(s0, len(factors)), np.tile(sd0, len(factors)), f, horizon)
    return [tails[j * n:(j + 1) * n] for j in range(len(factors))]
