"""Validation of ``"path": {"kind": "program", ...}``: the structure of a robot program.

Schema (units: rad for joints, m for positions, quaternions (x, y, z, w) in the base frame)::

    {"kind": "program",
     "start": [6 × rad],                          # required: where the program (its first move) starts
     "moves": [                                   # 1 … MAX_MOVES moves, in order
        {"kind": "joint", "target": [6 × rad]}                 # straight in joint space to the target
      | {"kind": "joint", "waypoints": [[6 × rad], ...]}       # a C2 spline through them; the last is the end
      | {"kind": "linear", "target": [x, y, z], "orientation": [x, y, z, w]}   # orientation optional
      | {"kind": "circular", "via": [x, y, z], "end": [x, y, z]}               # arc through 3 points
      | {"kind": "circular", "center": [x, y, z], "normal": [0, 0, 1], "sweep": rad},
        # every move: "blend": radius at its end (m for linear/circular, rad for joint; 0 = exact stop),
        # "limits": {"velocity_scale": …} (replaces the request's scales on this move, key by key);
        # circular moves take "orientation" too
     ]}

Only structure and numbers are checked here (and, given a profile, the joint limits of every joint
configuration); geometry (zero length, blend room, reachability) is checked where the program is built
(``vsgate.planner.programs.program_build``), with the same ``path.moves[k].field`` names.
"""
from __future__ import annotations

import math
from typing import Any

from vsgate.planner.spec.fields import (LIMIT_FIELDS, check_fields, fail, joint_vector, limit_scales, number,
                                   unit_quaternion, vector)
from vsgate.planner.geometry.shortest import MIN_BLEND

MAX_MOVES = 1000
COMMON_MOVE_FIELDS = {"kind", "blend", "limits"}
MOVE_FIELDS = {
    "joint": COMMON_MOVE_FIELDS | {"target", "waypoints"},
    "linear": COMMON_MOVE_FIELDS | {"target", "orientation"},
    "circular": COMMON_MOVE_FIELDS | {"via", "end", "center", "normal", "sweep", "orientation"},
}
PROGRAM_FIELDS = {"kind", "start", "moves"}


def parse_program(p: dict, profile, scales: dict[str, float]) -> dict:
    """The validated program dict; every move gets its effective ``limits`` (the request's ``scales``
    where the move gives none) and its ``blend`` (0.0 when absent)."""
    check_fields(p, PROGRAM_FIELDS, "path.")
    dof = profile.dof if profile is not None else None
    if "start" not in p:
        fail("path.start", "missing (the joint configuration the program starts from, rad)")
    start = joint_vector(p["start"], profile, dof, "path.start")
    dof = len(start)
    moves = p.get("moves")
    if not isinstance(moves, list) or not moves:
        fail("path.moves", "must be a non-empty list of moves")
    if len(moves) > MAX_MOVES:
        fail("path.moves", f"at most {MAX_MOVES} moves, got {len(moves)}")
    out = [_parse_move(m, profile, dof, scales, f"path.moves[{k}]") for k, m in enumerate(moves)]
    if out[-1]["blend"] > 0:
        fail(f"path.moves[{len(out) - 1}].blend", "the last move ends the program at rest; "
             "a blend needs a following move (remove \"blend\")")
    return {"kind": "program", "start": start, "moves": out}


def _parse_move(m: Any, profile, dof: int, scales: dict, where: str) -> dict:
    if not isinstance(m, dict):
        fail(where, "must be an object with a \"kind\"")
    kind = m.get("kind")
    if kind not in MOVE_FIELDS:
        fail(f"{where}.kind", f"must be one of {', '.join(MOVE_FIELDS)}, got {kind!r}")
    check_fields(m, MOVE_FIELDS[kind], f"{where}.")
    out: dict = {"kind": kind}
    if kind == "joint":
        _joint_move(m, profile, dof, where, out)
    elif kind == "linear":
        if "target" not in m:
            fail(f"{where}.target", "missing (the tool point to move to, [x, y, z] m)")
        out["target"] = vector(m["target"], 3, f"{where}.target")
    else:
        _circular_move(m, where, out)
    if "orientation" in m:
        out["orientation"] = unit_quaternion(m["orientation"], f"{where}.orientation")
    blend = number(m.get("blend", 0.0), f"{where}.blend")
    if blend != 0 and not blend >= MIN_BLEND:
        unit = "rad" if kind == "joint" else "m"
        fail(f"{where}.blend", f"must be 0 (an exact stop) or at least {MIN_BLEND:g} {unit} (a smaller blend "
             f"passes the corner at almost no speed), got {blend:g}")
    out["blend"] = blend
    out["limits"] = limit_scales(m.get("limits", {}), f"{where}.limits", scales)
    return out


def _joint_move(m: dict, profile, dof: int, where: str, out: dict) -> None:
    if ("target" in m) == ("waypoints" in m):
        fail(f"{where}.target", "missing: a joint move needs a \"target\" configuration or a list of "
             "\"waypoints\" (not both)")
    if "target" in m:
        out["waypoints"] = [joint_vector(m["target"], profile, dof, f"{where}.target")]
        return
    wps = m["waypoints"]
    if not isinstance(wps, list) or not wps:
        fail(f"{where}.waypoints", "must be a non-empty list of joint configurations (the last is the end)")
    out["waypoints"] = [joint_vector(w, profile, dof, f"{where}.waypoints[{i}]") for i, w in enumerate(wps)]


def _circular_move(m: dict, where: str, out: dict) -> None:
    if "via" in m or "end" in m:
        for f in ("via", "end"):
            if f not in m:
                fail(f"{where}.{f}", "missing (an arc through a via point to an end point needs both)")
            out[f] = vector(m[f], 3, f"{where}.{f}")
        for f in ("center", "normal", "sweep"):
            if f in m:
                fail(f"{where}.{f}", "not with \"via\"/\"end\" (give either via + end or center + sweep)")
        return
    if "center" not in m:
        fail(f"{where}.via", "missing: a circular move needs \"via\" + \"end\" or \"center\" + \"sweep\"")
    out["center"] = vector(m["center"], 3, f"{where}.center")
    out["normal"] = vector(m.get("normal", [0.0, 0.0, 1.0]), 3, f"{where}.normal")
    if math.hypot(*out["normal"]) < 1e-9:
        fail(f"{where}.normal", "must be a non-zero vector")
    if "sweep" not in m:
        fail(f"{where}.sweep", "missing (rad; positive turns counter-clockwise about the normal)")
    out["sweep"] = number(m["sweep"], f"{where}.sweep")
    if abs(out["sweep"]) < 1e-9:
        fail(f"{where}.sweep", "must be non-zero (rad)")


__all__ = ["parse_program", "MOVE_FIELDS", "PROGRAM_FIELDS", "MAX_MOVES", "LIMIT_FIELDS"]
