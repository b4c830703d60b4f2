"""The gateway's wire protocol: key expressions, JSON payload decoding, error replies.

Every request and reply body is a UTF-8 JSON object. Errors travel as a Zenoh
``reply_err`` whose payload is ``{"code": ..., "message": ...}`` (the
``VsgateError.to_dict()`` shape); ``code`` is a stable tag such as
``bad_request``, ``busy``, ``unknown_plan``, ``refused``, ``too_large``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import zenoh

from vsgate.errors import RequestError, VsgateError
# the decoding lives beside the encoding, without Zenoh, so planner processes can decode a request too
from vsgate.gateway.jsonbytes import (JSON_ENCODINGS, MAX_PAYLOAD_BYTES, PayloadTooLarge,  # noqa: F401 - re-exported
                                     decode_json_object, pop_bool, to_json_bytes)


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


def check_payload_size(query: zenoh.Query, limit: int = MAX_PAYLOAD_BYTES) -> None:
    payload = query.payload
    size = 0 if payload is None else len(payload)
    if size > limit:
        raise PayloadTooLarge(f"payload of {size} bytes exceeds the limit of {limit} bytes")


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


def reply_ok(query: zenoh.Query, key: str | zenoh.KeyExpr, body: dict | bytes) -> None:
    """Answer ``query`` with ``body``: a dict to encode, or a JSON object already encoded (bytes)."""
    payload = body if isinstance(body, (bytes, bytearray)) else to_json_bytes(body)
    query.reply(key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)


def reply_error(query: zenoh.Query, exc: BaseException) -> None:
    query.reply_err(to_json_bytes(error_body(exc)), encoding=zenoh.Encoding.APPLICATION_JSON)
