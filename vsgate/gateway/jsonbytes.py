"""Strict JSON as UTF-8 bytes, without Zenoh: the gateway's replies and the planner workers' reply bodies,
and the decoding of request bodies (in the gateway, and in the planner processes that parse a plan request
themselves).

Strict means no NaN or ±Infinity (JSON has none): encoded they become ``null``; decoded they are refused.
Numpy arrays and scalars become lists and numbers.
"""
from __future__ import annotations

import json
import math
from typing import Any

from vsgate.errors import RequestError

_SEPARATORS = (",", ":")

#: largest request payload accepted (bytes); bigger ones are answered ``too_large`` without being parsed
MAX_PAYLOAD_BYTES = 1 << 20

#: encodings accepted for a JSON request (zenoh/bytes is what a client sends when it sets none)
JSON_ENCODINGS = {"application/json", "text/json", "zenoh/bytes", "zenoh/string", "text/plain", "text/json5"}


class PayloadTooLarge(RequestError):
    code = "too_large"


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


def _reject_constant(name: str):
    raise RequestError(f"payload contains {name}, which is not a number; send finite numbers only")


def decode_json_object(payload: bytes | None, encoding: str | None, *, required: bool = True,
                       limit: int = MAX_PAYLOAD_BYTES) -> dict[str, Any]:
    """Parse a request body into a JSON object; raise :class:`RequestError` naming the problem.

    NaN and ±Infinity (which Python's json accepts) are refused, as are non-object
    top levels, non-UTF-8 bytes and encodings other than JSON/text.
    """
    if payload is None or len(payload) == 0:
        if required:
            raise RequestError("empty payload: send a JSON object")
        return {}
    if len(payload) > limit:
        raise PayloadTooLarge(f"payload of {len(payload)} bytes exceeds the limit of {limit} bytes")
    if encoding:
        base = encoding.split(";", 1)[0].strip().lower()
        if base not in JSON_ENCODINGS:
            raise RequestError(f"payload encoding {encoding!r} not supported; send application/json")
    try:
        text = bytes(payload).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RequestError(f"payload is not UTF-8 text (byte {exc.start}); send a JSON object") from None
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except RecursionError:
        raise RequestError("payload JSON is nested too deeply") from None
    except json.JSONDecodeError as exc:
        raise RequestError(f"payload is not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    if not isinstance(obj, dict):
        raise RequestError(f"payload must be a JSON object, got {type(obj).__name__}")
    return obj


def pop_bool(obj: dict, key: str, default: bool = False) -> bool:
    """Remove a gateway-only boolean field from a request; raise :class:`RequestError` if not a bool."""
    if key not in obj:
        return default
    value = obj.pop(key)
    if not isinstance(value, bool):
        raise RequestError(f"{key} must be true or false, got {value!r}")
    return value
