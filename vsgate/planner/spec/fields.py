"""Field checks shared by the request validators: every failure is a RequestError naming the field."""
from __future__ import annotations

import json
import math
from typing import Any, NoReturn

from vsgate.errors import RequestError

LIMIT_FIELDS = ("velocity_scale", "acceleration_scale", "torque_scale", "jerk_scale")


def fail(where: str, msg: str) -> NoReturn:
    raise RequestError(f"{where}: {msg}")


def jsonable(v) -> bool:
    try:
        json.dumps(v)
        return True
    except (TypeError, ValueError):
        return False


def number(v: Any, where: str) -> float:
    """A finite JSON number (bools are not numbers here)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        fail(where, f"must be a number, got {json.dumps(v) if jsonable(v) else repr(v)}")
    if not math.isfinite(v):
        fail(where, f"must be finite, got {v}")
    return float(v)


def vector(v: Any, n: int | None, where: str) -> list[float]:
    if not isinstance(v, (list, tuple)):
        fail(where, f"must be a list of {n if n else 'some'} numbers")
    if n is not None and len(v) != n:
        fail(where, f"must have {n} numbers, got {len(v)}")
    return [number(x, f"{where}[{i}]") for i, x in enumerate(v)]


def check_fields(d: dict, allowed: set, where: str) -> None:
    """``where`` is the prefix of the field names, e.g. ``"path."`` (empty at the top level)."""
    for k in d:
        if k not in allowed:
            fail(f"{where}{k}", f"unknown field (allowed: {', '.join(sorted(allowed))})")


def limit_scales(limits: Any, where: str, defaults: dict[str, float]) -> dict[str, float]:
    """``{"velocity_scale": …}`` fractions in (0, 1]; missing keys take ``defaults``."""
    if not isinstance(limits, dict):
        fail(where, "must be an object")
    check_fields(limits, set(LIMIT_FIELDS), f"{where}.")
    scales = {}
    for k in LIMIT_FIELDS:
        v = number(limits.get(k, defaults[k]), f"{where}.{k}")
        if not 0 < v <= 1:
            fail(f"{where}.{k}", f"must be in (0, 1] (a fraction of the profile's limit), got {v}")
        scales[k] = v
    return scales


def unit_quaternion(v: Any, where: str) -> list[float]:
    q = vector(v, 4, where)
    if abs(math.hypot(*q) - 1.0) > 1e-6:
        fail(where, "quaternion (x, y, z, w) must have unit norm")
    return q


def distinct(values: list[float]) -> list[str]:
    """``values`` printed with as few significant digits (6 … 17) as tell them apart: a value 1 ulp past a
    limit must not print as the limit."""
    for digits in range(6, 18):
        out = [f"{v:.{digits}g}" for v in values]
        if len(set(out)) == len(set(values)):
            return out
    return [repr(v) for v in values]


def outside_limits(x: float, lo: float, hi: float, joint: int, name: str) -> str:
    """The message for joint position x (rad) outside [lo, hi] of joint index ``joint`` (named ``name``):
    value and limits printed so they differ, and the excess (value − limit)."""
    sx, slo, shi = distinct([x, lo, hi])
    side, excess = ("lower", lo - x) if x < lo else ("upper", x - hi)
    return (f"{sx} rad outside joint {joint + 1} ({name}) limits [{slo}, {shi}]: "
            f"{'below' if side == 'lower' else 'above'} the {side} limit by {excess:.3g} rad")


def check_position(x: float, profile, joint: int, where: str) -> None:
    """Fail at ``where`` unless joint position x (rad) is inside the profile's limits of joint index ``joint``."""
    lo, hi = (float(v) for v in profile.position_limits[joint])
    if not lo <= x <= hi:
        fail(where, outside_limits(x, lo, hi, joint, profile.joint_names[joint]))


def joint_vector(v: Any, profile, dof: int | None, where: str) -> list[float]:
    """A joint configuration (rad); with a profile, inside its position limits."""
    out = vector(v, dof, where)
    if profile is not None:
        for j, x in enumerate(out):
            check_position(x, profile, j, f"{where}[{j}]")
    return out
