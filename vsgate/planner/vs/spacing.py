"""Where the N + 1 grid points lie on the path: uniform, or graded towards the ends where the path is at rest.

Why grade: leaving rest, the time-optimal ṡ² grows linearly in s (s̈ at its bound) only over the
acceleration distance, until a velocity (or other) limit takes over. At a small N that distance is often
much shorter than one uniform segment, and a grid profile has one constant s̈ per segment: the first
segment has to spread the acceleration from rest over its whole length, which costs about h / (2·ṡ_cruise)
at each end (0.3–0.75 % of the duration on UR10 joint paths at N = 100, more than anything else the grid
loses). ``"graded"`` makes the segments at a rest end geometrically shorter (ratio ``RATIO`` over
``LEVELS`` segments, the shortest about h_mid / 29) and keeps the rest uniform, so the same N resolves the
start and the stop; every row and check is the same on any grid. At a large N the acceleration distance
spans many segments anyway and grading changes little (N = 1000: below 0.01 % on the benchmark cases).

``"uniform"`` is the paper's grid (and the paper variant's default). ``"auto"`` (the default) is "graded" for
second-order plans and "uniform" for jerk-limited ones: a jerk-limited profile ramps its acceleration up from
rest over a distance the uniform grid resolves, the jerk stage grades its own sub-grid at the ends
(``jerk_grid``), and on the benchmark's cases a graded planner grid made the jerk-limited plans 0.2–1.6 %
longer. Units: those of s.
"""
from __future__ import annotations

import functools

import numpy as np

SPACINGS = ("auto", "graded", "uniform")
#: what a plan uses unless its request's method says otherwise (the paper variant: "uniform")
DEFAULT_SPACING = "auto"
#: segments graded at each rest end (fewer on a short grid, see ``_levels``)
LEVELS = 10
#: length ratio of neighbouring graded segments
RATIO = 1.4


def resolve(spacing: str, third_order: bool) -> str:
    """The spacing a plan uses: "auto" made concrete ("uniform" with jerk limits, else "graded")."""
    if spacing not in SPACINGS:
        raise ValueError(f"grid spacing: one of {', '.join(SPACINGS)}, got {spacing!r}")
    if spacing != "auto":
        return spacing
    return "uniform" if third_order else "graded"


def _levels(n: int, ends: int) -> int:
    """Graded segments per end: at most LEVELS, and at most a quarter of the grid over the graded ends."""
    return 0 if ends == 0 else min(LEVELS, n // (4 * ends))


def grid_points(lo: float, hi: float, n: int, spacing: str = DEFAULT_SPACING,
                rest_ends: tuple[bool, bool] = (True, True)) -> np.ndarray:
    """The n + 1 grid points from lo to hi (both included, increasing); "auto" is "graded" here (the caller
    resolves it for jerk-limited plans, ``resolve``).

    ``rest_ends`` says at which ends the path is at rest (a plan's start and end, a program's exact stops);
    only those are graded. ``"uniform"`` ignores it.
    """
    spacing = resolve(spacing, third_order=False)
    m = _levels(n, sum(rest_ends)) if spacing == "graded" else 0
    if m == 0:
        return np.linspace(lo, hi, n + 1)
    s = lo + (hi - lo) * _unit_graded(n, m, tuple(bool(e) for e in rest_ends))
    s[-1] = hi  # exactly, not to rounding
    return s


@functools.lru_cache(maxsize=64)
def _unit_graded(n: int, m: int, rest_ends: tuple[bool, bool]) -> np.ndarray:
    """The graded grid on [0, 1] (read only: callers scale a copy)."""
    graded = RATIO ** -np.arange(m, 0, -1.0)  # shortest first, in units of the middle segment
    head = graded if rest_ends[0] else np.zeros(0)
    tail = graded[::-1] if rest_ends[1] else np.zeros(0)
    middle = n - len(head) - len(tail)
    h = np.concatenate([head, np.ones(middle), tail]) / (middle + head.sum() + tail.sum())
    unit = np.concatenate([[0.0], np.cumsum(h)])
    unit[-1] = 1.0
    unit.flags.writeable = False
    return unit


def with_midpoints(s: np.ndarray, spacing: str) -> np.ndarray:
    """(2N + 1,) the grid points at even entries and the segment midpoints at odd ones."""
    if spacing == "uniform":  # as the planner always made it: the same midpoints to the last bit
        s2 = np.linspace(s[0], s[-1], 2 * len(s) - 1)
    else:
        s2 = np.empty(2 * len(s) - 1)
        s2[1::2] = 0.5 * (s[:-1] + s[1:])
    s2[::2] = s
    return s2
