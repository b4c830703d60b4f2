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

Segment constraints (``vsgate.planner.vs.segments``): with ``discretization="collocation"`` (the
paper) the rows of point i hold for (u_i, x_i); with ``"interpolation"`` (default) also the rows of
point i+1 hold for (u_i, x_{i+1}), so the constant s̈ of a segment is admissible at both of its ends.

This module holds the options (``VsOptions``), the result (``GridProfile``) and the algorithm object
(``VelocitySinking``) that runs the stages; the stages themselves are in ``limit_curves`` (1–3),
``segments``, ``pmv`` (4) and ``sink`` (5), with their C twins behind ``backend.make_backend``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vsgate.errors import InfeasibleError, StuckError
from vsgate.planner.vs.backend import Backend, make_backend
from vsgate.planner.constraint.constraints import Rows
from vsgate.planner.vs.limit_curves import atc_scan, static_feasibility
from vsgate.planner.vs.spacing import DEFAULT_SPACING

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
    #: the jerk stage's method where the profile has jerk limits (``vsgate.planner.third_order.jerk.JerkOptions.method``):
    #: "vs" (third-order velocity sinking, ``jerk_vs``) | "reduced" (the LP on a sub-grid) | "lp" (the LP on the whole
    #: grid); no effect on second-order plans
    jerk: str = "vs"
    #: where the grid points lie (``vsgate.planner.vs.spacing``): "auto" | "graded" towards the rest ends | "uniform"
    spacing: str = DEFAULT_SPACING

    @classmethod
    def paper(cls) -> "VsOptions":
        return cls(atc="scan", sinking="step", discretization="collocation", pmv="paper", spacing="uniform")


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


class VelocitySinking:
    """The algorithm object (toppra style): rows on a grid + options; ``run(cap)`` solves.

    AVC, ATC and the segment inequalities are computed once; ``run`` can be called again
    with a lower cap (the planner's repair of between-grid-point excess) at the cost of the
    passes and the sinking only.
    """

    def __init__(self, rows: Rows, s: np.ndarray, options: VsOptions, x_start: float = 0.0, x_end: float = 0.0,
                 mid_rows: Rows | None = None, rest_points: np.ndarray | None = None):
        self.rows, self.s, self.options = rows, s, options
        self.x_start, self.x_end = x_start, x_end
        # interior grid indices where the path is meant to be at rest (a program's exact stops): ṡ = 0 is
        # forced there by a cap of 0 and is not a degenerate result
        self.rest_points = np.zeros(0, dtype=int) if rest_points is None else np.asarray(rest_points, dtype=int)
        static_feasibility(rows, s)
        if mid_rows is not None:
            static_feasibility(mid_rows, 0.5 * (s[:-1] + s[1:]))
        self.backend: Backend = make_backend(options.backend)  # chosen once, here
        avc, atc_exact = self.backend.avc_atc(rows)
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
        self.seg_rows = self.backend.build_segments(rows, s, options.discretization, mid_rows, self.mmv)
        self._fast = None  # (Δs, rest mask, AVC, ATC) for the backend's whole solve, made on first use

    def run(self, cap: np.ndarray | None = None, keep_history: bool = False) -> GridProfile:
        """Solve; with coupled rows, re-split their caps by the solution until it stops improving.

        Each re-split gives caps ≥ the current solution (it satisfies the coupled rows), so the
        next solution is at least as fast: the rounds only ever gain (``refine_rounds``).
        """
        base = self.mmv if cap is None else np.minimum(self.mmv, cap)
        if self.rest_points.size:
            base = base.copy()
            base[self.rest_points] = 0.0
        solve = getattr(self.backend, "solve", None)
        if solve is not None and self.options.sinking == "exact" and not keep_history:
            return self._solve(solve, base)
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

    def _solve(self, solve, base: np.ndarray) -> GridProfile:
        """``run`` in one call of the backend's whole solve (the C kernel's ``vs_solve``), same result."""
        o = self.options
        if self._fast is None:
            rest = None
            if self.rest_points.size:
                rest = np.zeros(len(self.s), np.uint8)
                rest[self.rest_points] = 1
            self._fast = (np.ascontiguousarray(np.diff(self.s), dtype=float), rest, np.sqrt(self.avc), np.sqrt(self.atc))
        ds, rest, avc, atc = self._fast
        try:
            x, pmv, cap, it, sunk, rounds, moving = solve(self.seg_rows, base, ds, rest, self.x_start, self.x_end,
                                                          o.pmv == "paper", o.max_iterations, o.refine_rounds,
                                                          o.refine_tolerance)
        except StuckError as exc:
            raise InfeasibleError(self._describe_row(exc.segment, exc.row)) from None
        g = GridProfile(s=self.s, x=x, avc=avc, atc=atc, mmv=np.sqrt(cap), pmv=np.sqrt(pmv), iterations=it,
                        sunk_points=sunk, refine_rounds=rounds)
        return g if moving else self._check_moving(g)

    def _describe_row(self, segment: int, row: int) -> str:
        s = self.s
        return (f"between s = {s[segment]:.6g} and s = {s[segment + 1]:.6g} the {self.rows.limit[row]} limit of joint "
                f"{self.rows.joint[row] + 1} cannot be met by lowering the path velocity; use a finer grid")

    def _check_moving(self, g: GridProfile) -> GridProfile:
        """Refuse a profile that stops inside the path (a degenerate result of a coarse grid)."""
        inner = g.x[1:-1]
        if self.rest_points.size:
            keep = np.ones(len(g.x), bool)
            keep[self.rest_points] = False
            inner = g.x[keep][1:-1]
        scale = max(float(np.max(g.x)), 1e-300)
        if inner.size and (np.min(inner) <= 1e-12 * scale or not np.isfinite(g.duration())):
            i = int(np.argmin(np.where(np.isin(np.arange(len(g.x)), self.rest_points), np.inf, g.x)[1:-1])) + 1
            # the advice must be true: where the limits themselves leave no speed (MVC ≈ 0), no grid helps
            advice = ("the grid is too coarse for these limits there: use more grid segments"
                      if self.mmv[i] > 1e-12 * scale else
                      f"the limits themselves allow almost no speed there (MVC ṡ = "
                      f"{np.sqrt(max(self.mmv[i], 0.0)):.3g}), which more grid segments cannot change: move the path "
                      f"away from there or raise the limit")
            raise InfeasibleError(f"the velocity profile comes to rest inside the path at s = {self.s[i]:.6g} "
                                  f"(ṡ = {np.sqrt(max(g.x[i], 0.0)):.3g}); {advice}")
        return g

    def _run(self, mmv: np.ndarray, keep_history: bool) -> GridProfile:
        try:
            return self._check_moving(self._run_once(mmv, keep_history))
        except StuckError as exc:
            raise InfeasibleError(self._describe_row(exc.segment, exc.row)) from None

    def _run_once(self, mmv: np.ndarray, keep_history: bool) -> GridProfile:
        stop = self.options.pmv == "paper"
        v1, v2 = mmv.copy(), mmv.copy()
        v1[0], v2[-1] = min(self.x_start, mmv[0]), min(self.x_end, mmv[-1])
        v1 = self.backend.forward_pass(self.seg_rows, v1, stop)
        v2 = self.backend.backward_pass(self.seg_rows, v2, stop)
        pmv = np.minimum(mmv, np.minimum(v1, v2))
        history: list[np.ndarray] | None = [pmv.copy()] if keep_history else None
        step = self.options.sink_step if self.options.sinking == "step" else None
        x, iterations, sunk = self.backend.sink(self.seg_rows, pmv, self.options.max_iterations, step, history)
        return GridProfile(s=self.s, x=x, avc=np.sqrt(self.avc), atc=np.sqrt(self.atc), mmv=np.sqrt(mmv),
                           pmv=np.sqrt(pmv), iterations=iterations, sunk_points=sunk, history=history or [])


def solve(rows: Rows, s: np.ndarray, options: VsOptions, x_start: float = 0.0, x_end: float = 0.0,
          cap: np.ndarray | None = None, keep_history: bool = False) -> GridProfile:
    """Run all VS stages on point rows over grid s. ``cap`` optionally lowers the MMV further."""
    return VelocitySinking(rows, s, options, x_start, x_end).run(cap, keep_history)
