"""The shortest paths the planner builds: one set of limits for the request validator and the paths.

The validator (``vsgate.planner.spec.request``, ``program_request``) refuses exactly what the path classes
(``vsgate.planner.geometry.paths``, ``cartesian``, ``program_build``) cannot build, with these same numbers, so
a request never passes validation and then fails in the path ("line start and end coincide"). Kept
free of numpy/scipy imports: the validator runs in the command line's and the gateway's fast paths.
"""
from __future__ import annotations

import math
from typing import Sequence

#: the smallest step between consecutive joint waypoints (rad, Euclidean norm over the joints); a 1e-8 rad
#: move is still a move (second order plans it), a smaller step is a duplicate waypoint
MIN_WAYPOINT_STEP = 1e-9
#: the shortest Cartesian path (m): a line's length, an arc's radius and an arc's length r·|sweep|. Below it
#: the IK's tolerance (1e-10 m) is no longer small against the path, and its joint derivatives are noise
MIN_CARTESIAN_LENGTH = 1e-6
#: the smallest arc sweep (rad)
MIN_SWEEP = 1e-9
#: the smallest blend radius of a program's corner (m on Cartesian moves, rad on joint moves; 0 is an exact
#: stop): through a smaller one the plan passes at almost no speed and the sinking refuses it as a stop
#: inside the path at every grid (measured: 1e-8 m and 1e-7 rad do, 1e-6 plans at grids 10 … 1000)
MIN_BLEND = 1e-6


def waypoint_step(a: Sequence[float], b: Sequence[float]) -> float:
    """|b − a| (rad, Euclidean norm) between two joint configurations."""
    return math.sqrt(sum((float(y) - float(x)) ** 2 for x, y in zip(a, b)))


def short_line(length: float) -> str | None:
    """Why a line of ``length`` m cannot be built, or None if it can."""
    if not length >= MIN_CARTESIAN_LENGTH:
        return f"the line is {length:.3g} m long; the shortest line is {MIN_CARTESIAN_LENGTH:g} m"
    return None


def short_arc(radius: float, sweep: float) -> tuple[str, str] | None:
    """(field, why) if an arc of ``radius`` m and ``sweep`` rad cannot be built (its radius, its sweep, its
    length r·|sweep|), else None."""
    if not radius >= MIN_CARTESIAN_LENGTH:
        return "radius", f"must be ≥ {MIN_CARTESIAN_LENGTH:g} m, got {radius:g}"
    if not abs(sweep) >= MIN_SWEEP:
        return "sweep", f"must be non-zero (at least {MIN_SWEEP:g} rad in magnitude), got {sweep:g}"
    if not radius * abs(sweep) >= MIN_CARTESIAN_LENGTH:
        return "sweep", (f"{sweep:g} rad on radius {radius:g} m is an arc {radius * abs(sweep):.3g} m long; the "
                         f"shortest arc is {MIN_CARTESIAN_LENGTH:g} m")
    return None
