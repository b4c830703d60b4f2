"""A robot program as one planning problem: one path, per-move limits, exact stops as rest points.

Rows: every piece (``vsgate.planner.programs.program``) gets its own grid of ``piece.grid`` segments and its
own constraint rows with its move's limit scales, so the work grows linearly with the program. The
grids are laid end to end (at a boundary the rows of the piece starting there), and one VS run solves
the whole program: the exact stops are grid points with a velocity cap of 0 (``rest_points``), the
blends are ordinary stretches of the path; that run goes stretch by stretch between the exact stops
(``vsgate.planner.programs.program_sinking``: the same result, each stretch's rows in the cache). The servo-sample
check divides by the scales of the move each sample is on (``bound_factor``). The report adds per-move and per-blend s and t (``describe``).
"""
from __future__ import annotations

import numpy as np

from vsgate.errors import RequestError
from vsgate.planner.constraint.constraints import (JointAccelerationConstraint, JointTorqueConstraint, JointVelocityConstraint,
                                        Rows)
from vsgate.planner.constraint.dynamics import InverseDynamics
from vsgate.planner.vs.grid_rows import grid_rows
from vsgate.planner.vs.spacing import DEFAULT_SPACING
from vsgate.planner.problem import Problem
from vsgate.planner.programs.program_build import Program, build_program
from vsgate.planner.programs.program_sinking import SegmentedSinking


def limit_constraints(profile, scales: dict, friction: bool, dynamics: InverseDynamics | None = None) -> list:
    """Velocity, acceleration and torque constraints at the given scales (fractions of the profile's)."""
    return [
        JointVelocityConstraint(profile.velocity_limits * scales["velocity_scale"]),
        JointAccelerationConstraint(profile.acceleration_limits * scales["acceleration_scale"]),
        JointTorqueConstraint(profile.model, profile.torque_limits * scales["torque_scale"],
                              coulomb=profile.coulomb_friction if friction else None,
                              viscous=profile.viscous_friction if friction else None, inverse_dynamics=dynamics),
    ]


class ProgramProblem(Problem):
    """``Problem`` over a ``Program``; ``constraints`` are the profile's unscaled limits (the per-move scales
    enter through the rows and ``bound_factor``)."""

    def __init__(self, profile, program: Program, moves: list[dict], friction: bool):
        self.program, self.moves, self.friction = program, moves, friction
        self._dynamics = InverseDynamics(profile.model)
        unit = dict.fromkeys(("velocity_scale", "acceleration_scale", "torque_scale"), 1.0)
        super().__init__(profile, program.path, limit_constraints(profile, unit, friction, self._dynamics),
                         sum(p.grid for p in program.path.pieces), None)
        self._rest = np.zeros(0, dtype=int)
        self._s: np.ndarray | None = None
        self.segmented = True  # solve between exact stops apart (see ``sinking``)

    @property
    def rest_points(self) -> np.ndarray:
        return self._rest

    def grid_rows(self, spacing: str = DEFAULT_SPACING) -> tuple[np.ndarray, Rows, Rows]:
        """Each piece on its own grid, graded (``spacing``) only at the program's start, end and exact stops."""
        parts_s, parts_rows, parts_mid = [], [], []
        pieces = self.path.pieces
        cache: dict[tuple, list] = {}
        stops = {round(x, 12) for x in self.path.stops}
        left_end = None  # rows of the previous piece at its last point
        for i, piece in enumerate(pieces):
            key = tuple(sorted(piece.limits.items()))
            if key not in cache:
                cache[key] = limit_constraints(self.profile, piece.limits, self.friction, self._dynamics)
            starts_at_rest = i == 0 or round(piece.start, 12) in stops
            ends_at_rest = i == len(pieces) - 1 or round(pieces[i + 1].start, 12) in stops
            s, rows, mid = grid_rows(piece.path, cache[key], piece.grid, spacing, (starts_at_rest, ends_at_rest))
            if left_end is not None and round(piece.start, 12) in stops:
                rows = _with_stop_row(left_end, rows)
            last = i == len(pieces) - 1
            keep = slice(None) if last else slice(0, -1)  # the boundary point belongs to the next piece
            left_end = _take(rows, slice(-1, None))
            parts_s.append(s[keep] + piece.start)
            parts_rows.append(_take(rows, keep))
            parts_mid.append(mid)
        s = np.concatenate(parts_s)
        self._s = s
        self._rest = np.searchsorted(s, np.asarray(self.path.stops, float) - 1e-12)
        return s, _concat(parts_rows), _concat(parts_mid)

    def sinking(self, rows: Rows, s: np.ndarray, method, mid: Rows):
        """The VS stretch by stretch between exact stops (``program_sinking``: the same profile as one run,
        at the cost of the moves'); ``segmented = False`` makes it one run over the whole program."""
        if not self.segmented or not self._rest.size:
            return super().sinking(rows, s, method, mid)
        return SegmentedSinking(rows, s, method, mid_rows=mid, rest_points=self._rest)

    def bound_factor(self, limit: str, s: np.ndarray) -> np.ndarray:
        key = f"{limit}_scale"
        if key not in self.path.pieces[0].limits:
            return np.ones(len(s))
        per_piece = np.array([p.limits[key] for p in self.path.pieces])
        return per_piece[self.path.piece_index(s)]

    def describe(self, timed, samples) -> dict:
        """Per move and per blend: s (path units) and t (s, on the servo samples' time axis)."""
        scale = samples.duration / timed.duration if timed.duration > 0 else 1.0

        def t_at(s: float) -> float:
            return float(np.interp(s, timed.s, timed.t) * scale)

        moves = []
        for k, (a, b) in enumerate(self.program.move_spans):
            moves.append({"move": k, "kind": self.moves[k]["kind"], "s_start": a, "s_end": b,
                          "t_start": t_at(a), "t_end": t_at(b), "duration": t_at(b) - t_at(a),
                          "end": _end_kind(k, self.program, len(self.moves))})
        blends = [{**b, "t_start": t_at(b["s_start"]), "t_end": t_at(b["s_end"])} for b in self.program.blends]
        return {"program": {"moves": moves, "blends": blends, "stops": list(self.path.stops),
                            "pieces": len(self.path.pieces)}}


def _end_kind(k: int, program: Program, n: int) -> str:
    if k == n - 1:
        return "end"
    return "blend" if any(b["after_move"] == k for b in program.blends) else "stop"


def _with_stop_row(left: Rows, right: Rows) -> Rows:
    """``right`` with its first point's rows made right for both segments at an exact stop.

    At a stop x = ṡ² = 0, so a row there reads lo ≤ a·s̈ ≤ hi, with the left piece's (a, lo, hi) for the
    segment that arrives (s̈ ≤ 0: only its lower end L binds) and the right piece's for the one that
    leaves (s̈ ≥ 0: only its upper end U binds). The single row L_left ≤ s̈ ≤ U_right is exact for both,
    as L ≤ 0 ≤ U (the path can rest there). Velocity rows (x only) hold at x = 0 whichever side they are.
    """
    a, b, e, lo, hi = (np.array(arr, dtype=float) for arr in (right.a, right.b, right.e, right.lo, right.hi))
    kin = ~right.velocity_mask
    up = _u_bounds(right, upper=True)
    down = _u_bounds(left, upper=False)
    both_free = ~np.isfinite(up) & ~np.isfinite(down)
    sel = kin & ~both_free
    a[0, sel], b[0, kin], e[0, kin] = 1.0, 0.0, 0.0
    lo[0, sel], hi[0, sel] = down[sel], up[sel]
    free = kin & both_free  # no bound on s̈ from either side: a neutral row that holds for every s̈
    a[0, free], lo[0, free], hi[0, free] = 0.0, -1.0, 1.0
    return Rows(a, b, e, lo, hi, right.limit, right.joint)


def _u_bounds(rows: Rows, upper: bool) -> np.ndarray:
    """Per row at the first point of ``rows`` (at x = 0): the upper (or lower) end of its s̈ interval."""
    a, lo, hi = rows.a[0], rows.lo[0], rows.hi[0]
    eps = 1e-12 * max(1.0, float(np.abs(a).max()))
    with np.errstate(divide="ignore", invalid="ignore"):
        if upper:
            out = np.where(a > eps, hi / a, np.where(a < -eps, lo / a, np.inf))
        else:
            out = np.where(a > eps, lo / a, np.where(a < -eps, hi / a, -np.inf))
    return np.where(np.isnan(out), np.inf if upper else -np.inf, out)


def _take(rows: Rows, sel) -> Rows:
    return Rows(rows.a[sel], rows.b[sel], rows.e[sel], rows.lo[sel], rows.hi[sel], rows.limit, rows.joint)


def _concat(parts: list[Rows]) -> Rows:
    first = parts[0]
    return Rows(*(np.ascontiguousarray(np.vstack([getattr(p, f) for p in parts])) for f in ("a", "b", "e", "lo", "hi")),
                first.limit, first.joint)


def program_problem(req, profile) -> ProgramProblem:
    """Build the program of a validated request (``req.path["kind"] == "program"``)."""
    if profile.jerk_limits is not None:
        raise RequestError(f"path.kind: programs are planned second order; profile {profile.name} has jerk "
                           f"limits, which programs do not support yet")
    program = build_program(req.path, profile, req.grid)
    return ProgramProblem(profile, program, req.path["moves"], req.friction)
