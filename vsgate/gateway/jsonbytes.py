"""Strict JSON as UTF-8 bytes, without Zenoh: the gateway's replies and the planner workers' reply bodies.

Strict means no NaN or ±Infinity (JSON has none): they become ``null``. Numpy arrays and scalars become
lists and numbers.
"""
from __future__ import annotations

import json
import math
from typing import Any

_SEPARATORS = (",", ":")


def to_json_bytes(obj: Any) -> bytes:
    """Strict JSON (no NaN/Infinity: they become null) as UTF-8 bytes."""
    try:  # the common case in one C pass; only a body holding a non-finite number takes the walk below
        return json.dumps(obj, separators=_SEPARATORS, allow_nan=False, default=_tolist).encode()
    except (ValueError, TypeError):  # a non-finite number, or a key json.dumps does not take (str() below)
        return json.dumps(_finite(obj), separators=_SEPARATORS, allow_nan=False).encode()


def _tolist(obj: Any) -> Any:
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return obj.tolist()
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return _finite(obj.tolist())
    return obj
