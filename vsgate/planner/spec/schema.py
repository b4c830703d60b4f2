"""The plan request as a JSON Schema (draft 2020-12) document: what ``vsgate schema`` prints.

Written out by hand beside the validator (``vsgate.planner.spec.request``, ``program_request``, ``fields``);
``tests/test_schema.py`` keeps the two in step (the same fields everywhere, the examples and a set of
bad requests judged alike). Checks that need the profile (number of joints, joint limits) or the
geometry (zero-length moves, blend room, reachability) are the validator's and the planner's alone.
"""
from __future__ import annotations

from vsgate.planner.spec.program_request import MAX_MOVES
from vsgate.planner.spec.request import MAX_GRID, MAX_JERK_GRID, MIN_GRID, MIN_JERK_GRID
from vsgate.planner.geometry.shortest import MIN_BLEND, MIN_CARTESIAN_LENGTH

SCHEMA_ID = "https://vsgate.invalid/schema/plan-request.json"


def _num(description: str, **kw) -> dict:
    return {"type": "number", "description": description, **kw}


def _array(items: dict, n: int | None = None, description: str = "", **kw) -> dict:
    out = {"type": "array", "items": items, **kw}
    if n is not None:
        out.update(minItems=n, maxItems=n)
    if description:
        out["description"] = description
    return out


def _object(properties: dict, required: tuple = (), description: str = "", **kw) -> dict:
    out = {"type": "object", "properties": properties, "additionalProperties": False, **kw}
    if required:
        out["required"] = list(required)
    if description:
        out["description"] = description
    return out


NUMBER = {"type": "number"}
VEC3 = _array(NUMBER, 3, "[x, y, z] m, base frame")
JOINTS = _array(NUMBER, description="joint configuration, rad (one number per joint of the profile)", minItems=1)
QUATERNION = _array(NUMBER, 4, "unit quaternion [x, y, z, w], base frame")
SCALE = _num("fraction of the profile's limit", exclusiveMinimum=0, maximum=1)
LIMITS = _object({k: SCALE for k in ("velocity_scale", "acceleration_scale", "torque_scale", "jerk_scale")},
                 description="fractions in (0, 1] of the profile's limits (default 1)")
CARTESIAN_EXTRAS = {"orientation": QUATERNION, "seed": _array(NUMBER, description="IK seed, rad", minItems=1)}


def _kind(name: str) -> dict:
    return {"const": name}


def _paths() -> list[dict]:
    joint = _object({"kind": _kind("joint"), "waypoints": _array(JOINTS, minItems=2)}, ("kind", "waypoints"),
                    "C2 cubic spline through ≥ 2 joint configurations")
    line = _object({"kind": _kind("line"), "start": VEC3, "end": VEC3, **CARTESIAN_EXTRAS}, ("kind", "start", "end"),
                   "straight tool-point line, orientation fixed")
    circle = _object({"kind": _kind("circle"), "center": VEC3, "radius": _num("m", minimum=MIN_CARTESIAN_LENGTH),
                      "normal": VEC3, "start_angle": _num("rad"), "sweep": _num("rad, non-zero"),
                      **CARTESIAN_EXTRAS}, ("kind", "center", "radius"), "circular arc of the tool point")
    return [joint, line, circle, _program()]


def _moves() -> list[dict]:
    common = {"blend": _num(f"radius at the move's end (m for linear/circular, rad for joint; 0: exact stop, else "
                            f"≥ {MIN_BLEND:g})", anyOf=[{"const": 0}, {"minimum": MIN_BLEND}]), "limits": LIMITS}
    joint = _object({"kind": _kind("joint"), "target": JOINTS,
                     "waypoints": _array(JOINTS, description="the last one is the move's end", minItems=1),
                     **common}, ("kind",), "to a configuration, or through waypoints",
                    oneOf=[{"required": ["target"]}, {"required": ["waypoints"]}])
    linear = _object({"kind": _kind("linear"), "target": VEC3, "orientation": QUATERNION, **common},
                     ("kind", "target"), "straight to a tool point; with orientation the tool turns by slerp")
    no_centre = {"not": {"anyOf": [{"required": [f]} for f in ("center", "normal", "sweep")]}}
    circular = _object({"kind": _kind("circular"), "via": VEC3, "end": VEC3, "center": VEC3, "normal": VEC3,
                        "sweep": _num("rad, non-zero"), "orientation": QUATERNION, **common}, ("kind",),
                       "an arc through via to end, or about center by sweep (from where the move starts)",
                       oneOf=[{"required": ["via", "end"], **no_centre},
                              {"required": ["center", "sweep"],
                               "not": {"anyOf": [{"required": ["via"]}, {"required": ["end"]}]}}])
    return [joint, linear, circular]


def _program() -> dict:
    return _object({"kind": _kind("program"), "start": JOINTS,
                    "moves": _array({"oneOf": _moves()}, minItems=1, maxItems=MAX_MOVES)},
                   ("kind", "start", "moves"), "a robot program: moves from start, corners blended or exact stops; "
                   "the last move has no blend")


def _method() -> dict:
    return _object({"variant": {"enum": ["exact", "paper"]}, "atc": {"enum": ["exact", "scan"]},
                    "scan_levels": {"type": "integer", "minimum": 2, "maximum": 100_000},
                    "sinking": {"enum": ["exact", "step"]},
                    "sink_step": _num("fraction of ṡ per iteration", minimum=1e-4, exclusiveMaximum=0.5),
                    "discretization": {"enum": ["interpolation", "collocation"]}, "pmv": {"enum": ["full", "paper"]},
                    "spacing": {"enum": ["auto", "graded", "uniform"],
                                "description": "grid points graded towards the path's rest ends, or uniform; auto: "
                                               "graded for second-order plans, uniform with jerk limits"},
                    "jerk": {"enum": ["vs", "reduced", "lp"],
                             "description": "the jerk stage (profiles with jerk limits): third-order velocity sinking "
                                            "(default), or the LP on a sub-grid or on the whole grid (a reference)"}})


def request_schema() -> dict:
    """The whole request schema as a JSON-serialisable dict."""
    top = _object({
        "profile": {"type": "string", "minLength": 1, "description": "profile name or path to a profile YAML"},
        "path": {"oneOf": _paths()},
        "grid": {"type": "integer", "minimum": MIN_GRID, "maximum": MAX_GRID,
                 "description": f"grid segments (per move of a program); on a profile with jerk limits "
                                f"{MIN_JERK_GRID} … {MAX_JERK_GRID} (the validator checks it with the profile)"},
        "limits": LIMITS,
        "servo_period": {"type": ["number", "null"], "minimum": 1e-4, "maximum": 0.1, "description": "s"},
        "friction": {"type": "boolean"},
        "override": {"type": "number", "minimum": 0.01, "maximum": 1,
                     "description": "speed override: the plan runs at this fraction of the time-optimal speed"},
        "method": _method(),
        "label": {"type": "string", "maxLength": 200},
        "return_samples": {"type": "boolean"},
    }, ("profile", "path"), "a vsgate plan request (units: rad, m, s)")
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": SCHEMA_ID,
            "title": "vsgate plan request", **top}
