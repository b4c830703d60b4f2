"""Checking a pasted or uploaded plan request with the gateway's own validator, its messages tied to fields.

The validator (:func:`vsgate.planner.spec.request.parse_request`, with the profile, as the gateway's planner
runs it after :func:`vsgate.gateway.planning.plan_wire.checked_request`) names the field first in every message,
``"path.moves[1].target: must have 3 numbers, got 2"``; :func:`field_of` takes that name apart so the page
can show the message next to the field. A message without a field name (malformed JSON, a planner error
about the geometry) belongs to the whole request (field ``""``). The gateway's answer to a plan query
carries the same messages, so they are split the same way.
"""
from __future__ import annotations

import re
from typing import Any

from vsgate.errors import VsgateError
from vsgate.gateway.planning.plan_wire import checked_request
from vsgate.planner.spec.request import decode, parse_request

#: a field path at the start of a message: name(.name | [index])* then ": "
_FIELD = re.compile(r"^([A-Za-z_]\w*(?:\.[A-Za-z_]\w*|\[\d+\])*): ")


def field_of(message: str) -> str:
    """The field a validator message names (``"path.moves[1].target"``), or ``""`` for the whole request."""
    m = _FIELD.match(message or "")
    if m is None or m.group(1) == "request":
        return ""
    return m.group(1)


def error_entry(code: str, message: str) -> dict[str, str]:
    return {"field": field_of(message), "code": code, "message": message}


def validate(text: str | bytes | dict, profile) -> dict[str, Any]:
    """``{"ok": true, "request": {...}}`` or ``{"ok": false, "errors": [{"field", "code", "message"}]}`` for a
    request (JSON text or a decoded object) checked for ``profile`` (a loaded Profile; the request's profile
    defaults to it, as the gateway's does)."""
    try:
        request = checked_request(decode(text), profile.name)
        request.pop("return_samples", None)
        parse_request(request, profile)
    except VsgateError as exc:
        return {"ok": False, "errors": [error_entry(exc.code, str(exc))]}
    return {"ok": True, "request": request, "errors": []}
