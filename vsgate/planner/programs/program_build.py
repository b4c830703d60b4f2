"""From a validated program (``vsgate.planner.spec.program_request``) to its ``ProgramPath``.

The moves are built in order, each from where the previous one ends (the first from ``start``): a joint
move is a ``JointSplinePath`` from the current configuration through its waypoints; a Cartesian move
starts at the current tool pose (forward kinematics), follows its curve (``vsgate.planner.geometry.curves``) and
is solved by IK seeded with the current configuration, so the branch carries over from move to move. A
move with an ``orientation`` turns the tool by slerp over its part between the blend zones
(``SlerpOrientation``); without one the tool keeps the orientation it starts with.

Corners: move k blends into move k+1 when its ``blend`` > 0 and both are joint moves or both are
Cartesian (linear/circular); every other corner is an exact stop. Room: each neighbour is cut where it
is at distance r from the corner (``blend.distance_cut``: tool point in m, joint vector in rad); on a
move the blend at its start is served first, so blend k must find its cut on move k after that blend's
cut, and on move k+1 anywhere. Two blends may meet (nothing of the move is left between them). Errors
are PathError (geometry: zero length, room, reach, limits) naming ``path.moves[k].field``; a blend that
does not fit names the largest radius that does.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vsgate.errors import PathError
from vsgate.planner.geometry.blend import BlendError, JointBlendPath, QuinticCurve, corner_blend, distance_cut, max_distance
from vsgate.planner.geometry.cartesian import quaternion_to_rotation
from vsgate.planner.geometry.curves import CurvePath, LineCurve, arc_about, arc_through
from vsgate.planner.geometry.ik import ToolKinematics
from vsgate.planner.geometry.orientation import FixedOrientation, SlerpOrientation
from vsgate.planner.geometry.paths import JointSplinePath, position_limit_excursion
from vsgate.planner.programs.program import Piece, ProgramPath, SubPath
from vsgate.planner.geometry.shortest import MIN_CARTESIAN_LENGTH

#: a move shorter than this (m or rad) is a zero-length move (m: the paths' own limit, ``vsgate.planner.geometry.shortest``)
MIN_LENGTH = MIN_CARTESIAN_LENGTH
#: grid segments of a blend, as a fraction of the request's per-move grid (at least MIN_BLEND_GRID)
BLEND_GRID_SHARE = 0.25
MIN_BLEND_GRID = 8


@dataclass
class BuiltMove:
    """One move built in full (before trimming): its path from s = 0 to ``length``, and its trims."""

    index: int
    family: str  # "joint" | "cartesian"
    path: object
    length: float
    trim_start: float  # s where the blend at its start ends (0 without one)
    trim_end: float  # path length the blend at its end takes (0 without one)
    end_room: float  # largest blend radius at its end that fits after its start blend


@dataclass
class Program:
    """The program path and what the report needs: per move its s-span (corners at the blends'
    s-midpoints or at the stops), per blend (move k into k+1) its radius and s-span."""

    path: ProgramPath
    move_spans: list[tuple[float, float]]
    blends: list[dict]


def _family(move: dict) -> str:
    return "joint" if move["kind"] == "joint" else "cartesian"


def blended_corners(moves: list[dict]) -> list[bool]:
    """Per move: does it blend into the next one."""
    return [k + 1 < len(moves) and m["blend"] > 0 and _family(m) == _family(moves[k + 1])
            for k, m in enumerate(moves)]


def build_program(spec: dict, profile, grid: int) -> Program:
    moves = spec["moves"]
    blended = blended_corners(moves)
    kin = ToolKinematics(profile.model, profile.tool_frame)
    q = np.asarray(spec["start"], float)
    built: list[BuiltMove] = []
    for k, m in enumerate(moves):
        r_start = moves[k - 1]["blend"] if k > 0 and blended[k - 1] else 0.0
        r_end = m["blend"] if blended[k] else 0.0
        move = _build_move(k, m, q, kin, profile, r_start, r_end, built)
        built.append(move)
        q = move.path.waypoints[-1] if move.family == "joint" else move.path.samples_q[-1]
    return _assemble(moves, built, blended, profile, grid)


def _trims(k: int, position, length: float, r_start: float, r_end: float, built: list, unit: str
           ) -> tuple[float, float, float]:
    """(s of the cut at the start, path length cut at the end, the room left for the end blend), cuts where
    the move is at the blend radius from its corner (``distance_cut``); PathError if a blend does not fit."""
    start, end = position(np.array([0.0]))[0], position(np.array([length]))[0]
    ts = 0.0
    if r_start > 0:
        cut = distance_cut(position, start, 0.0, length, r_start)
        if cut is None:
            fits = min(built[-1].end_room, max_distance(position, start, 0.0, length))
            raise PathError(f"path.moves[{k - 1}].blend: {r_start:.6g} {unit} is larger than the room: move {k} "
                            f"never gets that far from the corner; the largest radius that fits is {fits:.6g} {unit}")
        ts = cut
    room = max_distance(position, end, ts, length)
    te = 0.0
    if r_end > 0:
        cut = distance_cut(position, end, length, ts, r_end)
        if cut is None:
            taken = f" after the blend at its start" if r_start > 0 else ""
            raise PathError(f"path.moves[{k}].blend: {r_end:.6g} {unit} is larger than the room on move {k}{taken}; "
                            f"the largest radius that fits is {room:.6g} {unit}")
        te = length - cut
    return ts, te, room


def _build_move(k, m, q, kin, profile, r_start, r_end, built) -> BuiltMove:
    where = f"path.moves[{k}]"
    if m["kind"] == "joint":
        path = _joint_move(where, m, q, profile)
        length = float(path.path_interval[1])
        ts, te, room = _trims(k, path, length, r_start, r_end, built, "rad")
        return BuiltMove(k, "joint", path, length, ts, te, room)
    pose = kin.pose(q)
    curve = _curve(where, m, pose.translation)
    ts, te, room = _trims(k, lambda ss: curve.points(ss)[0], curve.length, r_start, r_end, built, "m")
    r0 = pose.rotation
    r1 = quaternion_to_rotation(m["orientation"]) if "orientation" in m else r0
    if np.linalg.norm(r0.T @ r1 - np.eye(3)) < 1e-9:
        law = FixedOrientation(r0)
    else:
        if curve.length - ts - te < MIN_LENGTH:
            raise PathError(f"{where}.orientation: no room to turn the tool: the blends take the whole move")
        law = SlerpOrientation(r0, r1, ts, curve.length - te)
    try:
        path = CurvePath(profile, curve, law, seed=q, breaks=(ts, curve.length - te))
    except PathError as exc:
        raise PathError(f"{where} ({m['kind']}): {exc}") from None
    return BuiltMove(k, "cartesian", path, curve.length, ts, te, room)


def _curve(where: str, m: dict, p0: np.ndarray):
    try:
        if m["kind"] == "linear":
            curve = LineCurve(p0, m["target"])
        elif "via" in m:
            curve = arc_through(p0, m["via"], m["end"])
        else:
            curve = arc_about(p0, m["center"], m["normal"], m["sweep"])
    except ValueError as exc:
        raise PathError(f"{where}.{'via' if 'via' in m else 'center'}: {exc}") from None
    if curve.length < MIN_LENGTH:
        field = "target" if m["kind"] == "linear" else "end"
        raise PathError(f"{where}.{field}: a zero-length move ({curve.length:.3g} m from where the move starts, "
                        f"tool point ({', '.join(f'{v:.4f}' for v in p0)}) m)")
    return curve


def _joint_move(where: str, m: dict, q: np.ndarray, profile) -> JointSplinePath:
    wps = np.vstack([q, np.asarray(m["waypoints"], float)])
    field = "target" if len(m["waypoints"]) == 1 else "waypoints"
    for i in range(1, len(wps)):
        if np.linalg.norm(wps[i] - wps[i - 1]) < MIN_LENGTH:
            name = f"{where}.target" if field == "target" else f"{where}.waypoints[{i - 1}]"
            raise PathError(f"{name}: a zero-length move (equals the configuration before it)")
    path = JointSplinePath(wps)
    out = position_limit_excursion(path, profile.position_limits)
    if out is not None:
        _, j, q = out
        lo, hi = profile.position_limits[j]
        raise PathError(f"{where}.{field}: the spline leaves joint {j + 1} ({profile.joint_names[j]}) limits "
                        f"[{lo:.6g}, {hi:.6g}] between waypoints (q = {q:.6g} rad)")
    return path


def _blend_piece(k: int, a: BuiltMove, b: BuiltMove, radius: float, profile):
    """The blend of move k into move k+1 (a, b) as a path from s = 0."""
    s_in, s_out = a.length - a.trim_end, b.trim_start
    try:
        if a.family == "joint":
            quintic = corner_blend(a.path, s_in, b.path, s_out, a.path(a.length), radius)
            return JointBlendPath(quintic, profile.position_limits)
        corner = a.path.curve.points([a.length])[0][0]
        quintic = corner_blend(a.path, s_in, b.path, s_out, corner, radius,
                               evaluate=lambda p, s, order: p.curve.points([s])[order][0])
    except BlendError as exc:
        raise PathError(f"path.moves[{k}].blend: {exc}") from None
    try:
        return CurvePath(profile, QuinticCurve(quintic), FixedOrientation(a.path.orientation_law.end()),
                         seed=a.path(s_in))
    except PathError as exc:
        raise PathError(f"path.moves[{k}].blend: the blend curve is not reachable: {exc}") from None


def _assemble(moves, built, blended, profile, grid) -> Program:
    pieces: list[Piece] = []
    blend_grid = max(MIN_BLEND_GRID, int(grid * BLEND_GRID_SHARE))
    stops_after: list[int] = []
    for k, b in enumerate(built):
        if b.length - b.trim_start - b.trim_end > 1e-9:  # blends that meet leave nothing of the move between
            pieces.append(Piece("move", k, SubPath(b.path, b.trim_start, b.length - b.trim_end),
                                moves[k]["limits"], grid))
        if blended[k]:
            lim = {key: min(v, moves[k + 1]["limits"][key]) for key, v in moves[k]["limits"].items()}
            pieces.append(Piece("blend", k, _blend_piece(k, b, built[k + 1], moves[k]["blend"], profile),
                                lim, blend_grid))
        elif k + 1 < len(built):
            stops_after.append(len(pieces) - 1)
    path = ProgramPath(pieces)
    path.stops = [pieces[i].end for i in stops_after]
    blends = [{"after_move": p.move, "radius": moves[p.move]["blend"], "s_start": p.start, "s_end": p.end}
              for p in pieces if p.kind == "blend"]
    return Program(path, _move_spans(pieces, len(built), path), blends)


def _move_spans(pieces: list[Piece], n: int, path: ProgramPath) -> list[tuple[float, float]]:
    """Per move (s_start, s_end): corners at the blends' s-midpoints, or where the move's piece ends."""
    corner = [0.0] * (n + 1)
    corner[n] = float(path.path_interval[1])
    for p in pieces:
        if p.kind == "blend":
            corner[p.move + 1] = 0.5 * (p.start + p.end)
        elif p.move + 1 < n and not any(q.kind == "blend" and q.move == p.move for q in pieces):
            corner[p.move + 1] = p.end
    return [(corner[k], corner[k + 1]) for k in range(n)]
