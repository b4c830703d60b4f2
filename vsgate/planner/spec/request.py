"""The plan request: one JSON schema for the Python API, the CLI and Zenoh.

Every error is a :class:`~vsgate.errors.RequestError` (or PathError/ProfileError) whose
message names the field, e.g. ``path.waypoints[2][4]: 3.9 rad outside joint 5 limits``.
Units: rad, m, s; scales are fractions of the profile's limits in (0, 1].

Schema (see README.md for examples)::

    {
      "profile": "ur10",                             # required
      "path": {"kind": "joint", "waypoints": [[6 × rad], ...]}          # ≥ 2 waypoints
            | {"kind": "line", "start": [x, y, z], "end": [x, y, z]}    # m, base frame
            | {"kind": "circle", "center": [x, y, z], "radius": r, "normal": [0, 0, 1],
               "start_angle": 0.0, "sweep": 6.283}                     # rad
            # line/circle also take "orientation": [x, y, z, w] and "seed": [6 × rad]
            | {"kind": "program", "start": [6 × rad], "moves": [...]}  # see vsgate.planner.spec.program_request
      "grid": 1000,                                  # segments, 2 … 100000 (3 … 60000 with jerk limits)
      "limits": {"velocity_scale": 1.0, "acceleration_scale": 1.0, "torque_scale": 1.0, "jerk_scale": 1.0},
      "servo_period": 0.004,                         # s, default from the profile
      "friction": true,                              # use the profile's friction model
      "override": 1.0,                               # speed override, 0.01 … 1: f × the time-optimal speed
      "method": {"variant": "exact" | "paper", "atc": "exact" | "scan", "scan_levels": 1000,
                 "sinking": "exact" | "step", "sink_step": 0.005,
                 "discretization": "interpolation" | "collocation", "pmv": "full" | "paper",
                 "jerk": "vs" | "reduced" | "lp",                     # the jerk stage, with jerk limits
                 "spacing": "auto" | "graded" | "uniform"}     # grid points (vsgate.planner.vs.spacing)
    }
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

from vsgate.errors import RequestError
from vsgate.planner.spec.fields import (LIMIT_FIELDS, check_fields, check_position, fail, jsonable, limit_scales, number,
                                   vector)
from vsgate.planner.spec.program_request import PROGRAM_FIELDS, parse_program
from vsgate.planner.geometry.shortest import MIN_CARTESIAN_LENGTH, MIN_WAYPOINT_STEP, short_arc, short_line, waypoint_step
from vsgate.planner.vs.sinking import VsOptions
from vsgate.planner.vs.spacing import SPACINGS

#: grid segments of a request (per move of a program): the schema's and the validator's range
MIN_GRID, MAX_GRID = 2, 100_000
#: with jerk limits (the third-order stage) the grid must have at least this many segments: the stage's
#: continuity rows join interior segments, and 2 segments leave none (``vsgate.planner.third_order.jerk.ThirdOrder``)
MIN_JERK_GRID = 3
#: and at most this many: the largest grid the third-order stage is known to plan within 60 s (issue 20:
#: 60000 in 6.2 s; 100000 took 149 s and gave no profile). Raise it with the stage (its owner's to measure).
MAX_JERK_GRID = 60_000
TOP_FIELDS = {"profile", "path", "grid", "limits", "servo_period", "friction", "method", "label", "return_samples",
              "override"}
PATH_FIELDS = {
    "joint": {"kind", "waypoints"},
    "line": {"kind", "start", "end", "orientation", "seed"},
    "circle": {"kind", "center", "radius", "normal", "start_angle", "sweep", "orientation", "seed"},
    "program": PROGRAM_FIELDS,
}
METHOD_FIELDS = {"variant", "atc", "scan_levels", "sinking", "sink_step", "discretization", "pmv", "jerk", "spacing"}


@dataclass(frozen=True)
class PlanRequest:
    """A validated request. ``path`` keeps the validated path dict (numbers as floats)."""

    profile: str
    path: dict
    grid: int = 1000
    velocity_scale: float = 1.0
    acceleration_scale: float = 1.0
    torque_scale: float = 1.0
    jerk_scale: float = 1.0  # of the profile's jerk limits (no effect on a profile without them)
    servo_period: float | None = None
    friction: bool = True
    override: float = 1.0  # plan-time speed override: the samples at f × the time-optimal speed
    method: VsOptions = field(default_factory=VsOptions)
    label: str = ""
    return_samples: bool = False

    def to_dict(self) -> dict:
        m = self.method
        return {
            "profile": self.profile, "path": self.path, "grid": self.grid,
            "limits": {"velocity_scale": self.velocity_scale, "acceleration_scale": self.acceleration_scale,
                       "torque_scale": self.torque_scale, "jerk_scale": self.jerk_scale},
            "servo_period": self.servo_period, "friction": self.friction, "override": self.override,
            "method": {"atc": m.atc, "scan_levels": m.scan_levels, "sinking": m.sinking, "sink_step": m.sink_step,
                       "discretization": m.discretization, "pmv": m.pmv, "jerk": m.jerk,
                       "spacing": m.spacing},
            "label": self.label,
        }


# the field helpers live in vsgate.planner.spec.fields (shared with the program validator)
_fail, _number, _vector, _check_fields, _jsonable = fail, number, vector, check_fields, jsonable


def decode(payload: str | bytes | dict) -> dict:
    """JSON text/bytes -> dict; NaN/Infinity literals are refused."""
    if isinstance(payload, dict):
        return payload
    if isinstance(payload, (bytes, bytearray, memoryview)):
        try:
            payload = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise RequestError(f"request: not UTF-8 text ({exc.reason} at byte {exc.start})") from None

    def no_constants(name):
        raise RequestError(f"request: {name} is not a number JSON allows")

    try:
        obj = json.loads(payload, parse_constant=no_constants)
    except json.JSONDecodeError as exc:
        raise RequestError(f"request: malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    if not isinstance(obj, dict):
        raise RequestError("request: must be a JSON object")
    return obj


def parse_request(payload: str | bytes | dict, profile=None) -> PlanRequest:
    """Validate a request. With ``profile`` (a loaded Profile) the joint-space checks run too."""
    d = decode(payload)
    _check_fields(d, TOP_FIELDS, "")
    if "profile" not in d:
        _fail("profile", "missing (e.g. \"ur10\")")
    if not isinstance(d["profile"], str) or not d["profile"]:
        _fail("profile", "must be a profile name")
    if "path" not in d:
        _fail("path", "missing")
    scales = limit_scales(d.get("limits", {}), "limits", dict.fromkeys(LIMIT_FIELDS, 1.0))
    path = _parse_path(d["path"], profile, scales)

    grid = d.get("grid", 1000)
    if isinstance(grid, bool) or not isinstance(grid, int):
        _fail("grid", f"must be an integer number of segments, got {grid!r}")
    if not MIN_GRID <= grid <= MAX_GRID:
        _fail("grid", f"must be in [{MIN_GRID}, {MAX_GRID}], got {grid}")
    if profile is not None:
        check_jerk_grid(grid, profile)

    period = d.get("servo_period")
    if period is not None:
        period = _number(period, "servo_period")
        if not 1e-4 <= period <= 0.1:
            _fail("servo_period", f"must be in [0.0001, 0.1] s, got {period}")

    friction = d.get("friction", True)
    if not isinstance(friction, bool):
        _fail("friction", "must be true or false")
    override = _number(d.get("override", 1.0), "override")
    if not 0.01 <= override <= 1.0:
        _fail("override", f"must be in [0.01, 1] (a fraction of the time-optimal speed), got {override}")
    return_samples = d.get("return_samples", False)
    if not isinstance(return_samples, bool):
        _fail("return_samples", "must be true or false")
    label = d.get("label", "")
    if not isinstance(label, str) or len(label) > 200:
        _fail("label", "must be a string of at most 200 characters")

    return PlanRequest(profile=d["profile"], path=path, grid=grid, servo_period=period, friction=friction,
                       override=override, method=_parse_method(d.get("method", {})), label=label, return_samples=return_samples,
                       **scales)


def third_order(profile) -> bool:
    """Whether plans on ``profile`` go through the third-order stage (it has jerk limits)."""
    return getattr(profile, "jerk_limits", None) is not None


def check_jerk_grid(grid: int, profile) -> None:
    """The grid range of the third-order stage (``MIN_JERK_GRID`` … ``MAX_JERK_GRID``), as a request error."""
    if not third_order(profile):
        return
    if grid < MIN_JERK_GRID:
        _fail("grid", f"{grid} segments: plans on profile {profile.name} are jerk-limited (it has jerk limits), "
              f"which needs a grid of at least {MIN_JERK_GRID} segments; use \"grid\": {MIN_JERK_GRID} or more")
    if grid > MAX_JERK_GRID:
        _fail("grid", f"{grid} segments: plans on profile {profile.name} are jerk-limited (it has jerk limits), "
              f"and the third-order stage plans at most {MAX_JERK_GRID} segments (within 60 s); "
              f"use \"grid\": {MAX_JERK_GRID} or less")


def _parse_method(m: Any) -> VsOptions:
    if not isinstance(m, dict):
        _fail("method", "must be an object")
    _check_fields(m, METHOD_FIELDS, "method.")
    variant = m.get("variant", "exact")
    if variant not in ("exact", "paper"):
        _fail("method.variant", f"must be \"exact\" or \"paper\", got {variant!r}")
    opts = VsOptions.paper() if variant == "paper" else VsOptions()
    for key, allowed in (("atc", ("exact", "scan")), ("sinking", ("exact", "step")),
                         ("discretization", ("interpolation", "collocation")), ("pmv", ("full", "paper")),
                         ("jerk", ("vs", "reduced", "lp")), ("spacing", SPACINGS)):
        if key in m:
            if m[key] not in allowed:
                _fail(f"method.{key}", f"must be one of {', '.join(allowed)}, got {m[key]!r}")
            setattr(opts, key, m[key])
    if "scan_levels" in m:
        v = m["scan_levels"]
        if isinstance(v, bool) or not isinstance(v, int) or not 2 <= v <= 100_000:
            _fail("method.scan_levels", f"must be an integer in [2, 100000], got {v!r}")
        opts.scan_levels = v
    if "sink_step" in m:
        v = _number(m["sink_step"], "method.sink_step")
        if not 1e-4 <= v < 0.5:
            _fail("method.sink_step", f"must be in [0.0001, 0.5) (a fraction of ṡ per iteration), got {v}")
        opts.sink_step = v
    return opts


def _parse_path(p: Any, profile, scales: dict[str, float]) -> dict:
    if not isinstance(p, dict):
        _fail("path", "must be an object with a \"kind\"")
    kind = p.get("kind")
    if kind not in PATH_FIELDS:
        _fail("path.kind", f"must be one of {', '.join(PATH_FIELDS)}, got {kind!r}")
    if kind == "program":
        return parse_program(p, profile, scales)
    _check_fields(p, PATH_FIELDS[kind], "path.")
    dof = profile.dof if profile is not None else None
    out: dict = {"kind": kind}
    if kind == "joint":
        wps = p.get("waypoints")
        if not isinstance(wps, list) or len(wps) < 2:
            _fail("path.waypoints", "must be a list of at least 2 joint configurations")
        n = dof if dof is not None else (len(wps[0]) if isinstance(wps[0], list) else None)
        out["waypoints"] = [_vector(w, n, f"path.waypoints[{k}]") for k, w in enumerate(wps)]
        if profile is not None:
            for k, w in enumerate(out["waypoints"]):
                for j, v in enumerate(w):
                    check_position(v, profile, j, f"path.waypoints[{k}][{j}]")
        for k in range(1, len(out["waypoints"])):
            step = waypoint_step(out["waypoints"][k - 1], out["waypoints"][k])
            if not step >= MIN_WAYPOINT_STEP:
                _fail(f"path.waypoints[{k}]", f"duplicates waypoints[{k - 1}] (distance {step:.3g} rad; consecutive "
                      f"waypoints must be at least {MIN_WAYPOINT_STEP:g} rad apart)")
        return out
    vec_fields = {"line": ("start", "end"), "circle": ("center",)}[kind]
    for f in vec_fields:
        if f not in p:
            _fail(f"path.{f}", "missing")
        out[f] = _vector(p[f], 3, f"path.{f}")
    if kind == "line":
        why = short_line(math.dist(out["start"], out["end"]))
        if why:
            _fail("path.end", f"too close to path.start: {why}")
    else:
        if "radius" not in p:
            _fail("path.radius", "missing")
        out["radius"] = _number(p["radius"], "path.radius")
        if not out["radius"] >= MIN_CARTESIAN_LENGTH:
            _fail("path.radius", short_arc(out["radius"], 1.0)[1])
        out["normal"] = _vector(p.get("normal", [0.0, 0.0, 1.0]), 3, "path.normal")
        if math.hypot(*out["normal"]) < 1e-9:
            _fail("path.normal", "must be a non-zero vector")
        out["start_angle"] = _number(p.get("start_angle", 0.0), "path.start_angle")
        out["sweep"] = _number(p.get("sweep", 2 * math.pi), "path.sweep")
        why = short_arc(out["radius"], out["sweep"])
        if why:
            _fail(f"path.{why[0]}", why[1])
    if "orientation" in p:
        out["orientation"] = _vector(p["orientation"], 4, "path.orientation")
        if abs(math.hypot(*out["orientation"]) - 1.0) > 1e-6:
            _fail("path.orientation", "quaternion (x, y, z, w) must have unit norm")
    if "seed" in p:
        out["seed"] = _vector(p["seed"], dof, "path.seed")
    return out
