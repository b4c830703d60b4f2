"""The velocity sinking of a robot program, one stretch between exact stops at a time.

At an exact stop the plan is at rest (x = ṡ² = 0, a cap of 0 in the one-run solve), so nothing the
VS stages do on one side of it reaches the other: the forward pass restarts from 0 there, the backward
pass ends in 0, and every sinking step and refine re-split is local to a segment (only whether a refine
round is kept depends on the whole program's duration: decided here as in one run). Solving each stretch
[stop_k, stop_{k+1}] as a path of its own, at rest at both ends, therefore gives the same profile as
one run over the whole program, while its rows (a few MB per 1000 segments) stay in the cache (issue 20
item 4 measured one run at 1.51 × the moves' sum). Measured here (docs/bench-program.txt, a loaded host)
it did not pay: one run was already 0.975 × the moves' CPU, this 0.98 ×, and the VS stage alone costs more
stretch by stretch (setting up a VelocitySinking per stretch; with refine rounds each stretch is solved
twice, once alone, once in lockstep). ``tests/test_program_speed.py`` checks the two agree.

``SegmentedSinking`` has the interface ``vsgate.planner.planning.solve_problem`` uses of a
``VelocitySinking`` (``run(cap)``, ``backend``, ``s``, ``rows``, ``avc``, ``atc``, ``mmv``); the grid profile
it returns is on the program's whole grid (x at a stop 0, the count of iterations the largest of the
stretches', as the one-run solve counts them: every iteration sinks all stretches at once).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from vsgate.planner.constraint.constraints import Rows
from vsgate.planner.vs.sinking import GridProfile, VelocitySinking, VsOptions


def stretches(n_points: int, rest_points: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) grid index of each stretch between the path's ends and its interior rest points."""
    inner = sorted({int(i) for i in rest_points if 0 < int(i) < n_points - 1})
    bounds = [0, *inner, n_points - 1]
    return list(zip(bounds[:-1], bounds[1:]))


def take_rows(rows: Rows, sel: slice) -> Rows:
    """The rows of grid points ``sel`` (views: a stretch's rows are contiguous in the program's arrays)."""
    return Rows(rows.a[sel], rows.b[sel], rows.e[sel], rows.lo[sel], rows.hi[sel], rows.limit, rows.joint)


class SegmentedSinking:
    """One ``VelocitySinking`` per stretch between exact stops (see the module docstring).

    The re-splits of coupled caps (``VelocitySinking.run``'s refine rounds) are judged on the whole program,
    as in one run: round r of every stretch, then the program's duration decides whether the round is kept and
    whether another follows (``VsOptions.refine_tolerance`` on its relative gain). Judged stretch by stretch,
    a round more or less on some stretch would move the duration by ~1e-8 relative.
    """

    def __init__(self, rows: Rows, s: np.ndarray, options: VsOptions, mid_rows: Rows | None = None,
                 rest_points: np.ndarray | None = None):
        self.rows, self.s, self.options = rows, s, options
        self.rest_points = np.zeros(0, dtype=int) if rest_points is None else np.asarray(rest_points, dtype=int)
        self.spans = stretches(len(s), self.rest_points)
        self.parts = [VelocitySinking(take_rows(rows, slice(a, b + 1)), s[a:b + 1], options,
                                      mid_rows=None if mid_rows is None else take_rows(mid_rows, slice(a, b)))
                      for a, b in self.spans]
        self._first = dataclasses.replace(options, refine_rounds=0)  # a stretch's first solve only (lockstep)
        self.backend = self.parts[0].backend
        self.avc = self._joined([p.avc for p in self.parts])
        self.atc = self._joined([p.atc for p in self.parts])
        self.mmv = self._joined([p.mmv for p in self.parts])

    def _joined(self, arrays: list[np.ndarray]) -> np.ndarray:
        """Per-stretch arrays on the whole grid: at a stop, the stretch that starts there (its x is 0 on both)."""
        return np.concatenate([arr[:-1] for arr in arrays[:-1]] + [arrays[-1]])

    def run(self, cap: np.ndarray | None = None) -> GridProfile:
        """Every stretch solved at rest at both ends (``cap``: the whole grid's, as ``VelocitySinking.run``).

        First each stretch with its own refine rounds: if none kept a round, none of their round-1 candidates
        was shorter by 1e-9 relative, so neither was their sum, and one run would have kept none either: done.
        Otherwise the rounds again in lockstep, judged on the whole program (see the class docstring)."""
        caps = [None if cap is None else cap[a:b + 1] for a, b in self.spans]
        own = [p.run(c) for p, c in zip(self.parts, caps)]
        if all(g.refine_rounds == 0 for g in own):
            return self._profile(own, 0)
        for p in self.parts:
            p.options = self._first
        try:
            best = [p.run(c) for p, c in zip(self.parts, caps)]
            coupled = [p.seg_rows.has_coupled for p in self.parts]
            rounds, t_best = 0, sum(g.duration() for g in best)
            for r in range(1, self.options.refine_rounds + 1):
                cand = [_with_caps(p, c, p.seg_rows.refined_caps(g.x)) if k else g
                        for p, c, g, k in zip(self.parts, caps, best, coupled)]
                t = sum(g.duration() for g in cand)
                if not t < t_best * (1 - 1e-9):
                    break
                gain = 1 - t / t_best
                best, t_best, rounds = cand, t, r
                if gain < self.options.refine_tolerance:
                    break
        finally:
            for p in self.parts:
                p.options = self.options
        return self._profile(best, rounds)

    def _profile(self, parts: list[GridProfile], rounds: int) -> GridProfile:
        """The stretches' profiles as one on the whole grid."""
        return GridProfile(s=self.s, x=self._joined([g.x for g in parts]), avc=self._joined([g.avc for g in parts]),
                           atc=self._joined([g.atc for g in parts]), mmv=self._joined([g.mmv for g in parts]),
                           pmv=self._joined([g.pmv for g in parts]), iterations=max(g.iterations for g in parts),
                           sunk_points=sum(g.sunk_points for g in parts), refine_rounds=rounds)


def _with_caps(part: VelocitySinking, cap: np.ndarray | None, caps: np.ndarray) -> GridProfile:
    """``part.run(cap)`` (its first solve only) with ``caps`` in place of its rows' coupled caps: one refine
    round, as ``VelocitySinking.run`` makes it (min(base, refined caps)), in the backend's one-call solve."""
    rows = part.seg_rows
    own = rows.caps
    rows.caps = caps
    try:
        return part.run(cap)
    finally:
        rows.caps = own
