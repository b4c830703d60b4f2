"""The gateway's wire protocol: key expressions, JSON payload decoding, error replies.

Every request and reply body is a UTF-8 JSON object. Errors travel as a Zenoh
``reply_err`` whose payload is ``{"code": ..., "message": ...}`` (the
``VsgateError.to_dict()`` shape); ``code`` is a stable tag such as
``bad_request``, ``busy``, ``unknown_plan``, ``refused``, ``too_large``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import zenoh

from vsgate.errors import RequestError, VsgateError
from vsgate.gateway.jsonbytes import to_json_bytes

#: largest request payload accepted (bytes); bigger ones are answered ``too_large`` without being parsed
MAX_PAYLOAD_BYTES = 1 << 20

#: encodings accepted for a JSON request (zenoh/bytes is what a client sends when it sets none)
JSON_ENCODINGS = {"application/json", "text/json", "zenoh/bytes", "zenoh/string", "text/plain", "text/json5"}


@dataclass(frozen=True)
class Keys:
    """Key expressions of one robot's gateway, ``vsgate/ROBOT/...``."""

    robot: str

    def __post_init__(self):
        if not self.robot or any(c in self.robot for c in "/*$?#") or self.robot.strip() != self.robot:
            raise RequestError(f"robot name {self.robot!r} must be a non-empty key-expression chunk "
                               "(no '/', '*', '$', '?', '#', surrounding spaces)")

    @property
    def prefix(self) -> str:
        return f"vsgate/{self.robot}"

    @property
    def plan(self) -> str:
        return f"{self.prefix}/plan"

    @property
    def execute(self) -> str:
        return f"{self.prefix}/execute"

    @property
    def stop(self) -> str:
        return f"{self.prefix}/stop"

    @property
    def enable(self) -> str:
        return f"{self.prefix}/enable"

    @property
    def resume(self) -> str:
        return f"{self.prefix}/resume"

    @property
    def override(self) -> str:
        return f"{self.prefix}/override"

    @property
    def state(self) -> str:
        return f"{self.prefix}/state"

    @property
    def events(self) -> str:
        return f"{self.prefix}/events"

    @property
    def alive(self) -> str:
        return f"{self.prefix}/alive"


class PayloadTooLarge(RequestError):
    code = "too_large"


class Busy(VsgateError):
    """The gateway's bounded request queue is full; retry later."""

    code = "busy"


class UnknownPlan(RequestError):
    code = "unknown_plan"


class GatewayClosing(VsgateError):
    code = "shutting_down"


class InternalError(VsgateError):
    """An unexpected exception inside the gateway (a bug); the message names it."""

    code = "internal"


def _reject_constant(name: str):
    raise RequestError(f"payload contains {name}, which is not a number; send finite numbers only")


def check_payload_size(query: zenoh.Query, limit: int = MAX_PAYLOAD_BYTES) -> None:
    payload = query.payload
    size = 0 if payload is None else len(payload)
    if size > limit:
        raise PayloadTooLarge(f"payload of {size} bytes exceeds the limit of {limit} bytes")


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


def query_json(query: zenoh.Query, *, required: bool = True, limit: int = MAX_PAYLOAD_BYTES) -> dict[str, Any]:
    """The JSON object carried by ``query`` (see :func:`decode_json_object`)."""
    payload = query.payload
    enc = query.encoding
    return decode_json_object(None if payload is None else payload.to_bytes(),
                              None if enc is None else str(enc), required=required, limit=limit)


def error_body(exc: BaseException) -> dict[str, str]:
    """``{"code", "message"}`` for any exception; unexpected ones become ``internal``."""
    if isinstance(exc, VsgateError):
        return exc.to_dict()
    return InternalError(f"{type(exc).__name__}: {exc}").to_dict()


def reply_ok(query: zenoh.Query, key: str, body: dict | bytes) -> None:
    """Answer ``query`` with ``body``: a dict to encode, or a JSON object already encoded (bytes)."""
    payload = body if isinstance(body, (bytes, bytearray)) else to_json_bytes(body)
    query.reply(key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)


def reply_error(query: zenoh.Query, exc: BaseException) -> None:
    query.reply_err(to_json_bytes(error_body(exc)), encoding=zenoh.Encoding.APPLICATION_JSON)


def pop_bool(obj: dict, key: str, default: bool = False) -> bool:
    """Remove a gateway-only boolean field from a request; raise :class:`RequestError` if not a bool."""
    if key not in obj:
        return default
    value = obj.pop(key)
    if not isinstance(value, bool):
        raise RequestError(f"{key} must be true or false, got {value!r}")
    return value
