"""A plan request and its result as they cross the pipe between the gateway and a planner process.

No Zenoh here: the planner processes import this module. Gateway -> worker, one message per request:

- ``b"P"`` + a pickled header ``(encoding, profile, limit)`` + the plan query's payload bytes, as Zenoh
  delivered them: the worker decodes and checks the body itself (:func:`parse_plan_payload`: the same
  functions, so the same errors with the same messages, as the gateway's own checks), so a plan query's
  JSON is parsed once, in the planner process, not in the servo process first;
- ``b"D"`` + a pickled ``(request, samples_json)``: a request the gateway built itself (an approach move,
  an execute's inline request);
- ``b"Q"``: exit.

Worker -> gateway: ``b"R"`` + a header length + a pickled header (numbers, names, part sizes) + the parts
(the reply body JSON, the samples JSON when asked for, the sample arrays raw); ``b"E"`` + a pickled
exception; ``b"W"`` once, when the worker has warmed up.
"""
from __future__ import annotations

import json
import os
import pickle
import struct
import threading
from typing import Any

from vsgate.errors import RequestError, VsgateError
from vsgate.gateway.jsonbytes import MAX_PAYLOAD_BYTES, decode_json_object, pop_bool, to_json_bytes
from vsgate.planner.samples import SampledTrajectory

_UNPACK_LOCK = threading.Lock()


class PlanResult:
    """What the gateway keeps of a plan: the servo-rate samples and the reply body, JSON encoded once.

    duration: trajectory duration (s). samples: the planner's :class:`SampledTrajectory` (q rad, qd rad/s,
    qdd rad/s², tau N·m), sampled at the request's servo period (the profile's by default). body: the JSON
    object ``{"duration", "summary", "report"}`` (UTF-8 bytes); :attr:`summary` and :attr:`report` decode it.
    samples_json: ``samples.to_dict()`` as JSON, only when the caller asked for it (the gateway sends it once
    and drops it). A result read from a worker's message (:func:`unpack_result`) decodes its trajectories on
    first use: the plan reply needs only the body, and decoding the arrays in the servo process took about
    80 us right after the result's wake-up, on the reply's path.
    """

    def __init__(self, duration: float, samples: SampledTrajectory | None, profile: str,
                 servo_samples: SampledTrajectory | None = None, servo_error: dict[str, Any] | None = None,
                 body: bytes = b"{}", samples_json: bytes | None = None, *, packed: tuple | None = None):
        self.duration = duration
        self.profile = profile
        self.servo_error = servo_error
        self.body = body
        self.samples_json = samples_json
        # (samples, servo_samples), or None while ``packed`` (the two raw parts and how servo relates) waits
        self._trajectories = None if packed is not None else (samples, servo_samples)
        self._packed = packed

    @property
    def samples(self) -> SampledTrajectory:
        return self._unpacked()[0]

    @property
    def servo_samples(self) -> SampledTrajectory | None:
        return self._unpacked()[1]

    def _unpacked(self) -> tuple:
        with _UNPACK_LOCK:  # one decoding, so servo_samples is samples when they are the same trajectory
            if self._trajectories is None:
                samples_part, servo_part, servo_kind = self._packed
                samples = SampledTrajectory.from_bytes(samples_part)
                servo = None if servo_kind == "none" else samples if servo_kind == "same" else \
                    SampledTrajectory.from_bytes(servo_part)
                self._trajectories, self._packed = (samples, servo), None
            return self._trajectories

    @property
    def summary(self) -> dict[str, Any]:
        return self._decoded()["summary"]

    @property
    def report(self) -> dict[str, Any]:
        return self._decoded()["report"]

    def _decoded(self) -> dict[str, Any]:
        decoded = self.__dict__.get("_body_dict")
        if decoded is None:  # decoded on demand: the gateway itself only forwards the bytes
            decoded = self.__dict__["_body_dict"] = json.loads(self.body)
        return decoded

    def reply_bytes(self, plan_id: str) -> bytes:
        """The plan reply ``{"plan_id", "duration", "summary", "report"[, "samples"]}`` as JSON bytes, built
        around the body without decoding it."""
        parts = [b'"plan_id":' + json.dumps(plan_id).encode()]
        inner = self.body.strip()[1:-1]
        if inner.strip():
            parts.append(inner)
        if self.samples_json is not None:
            parts.append(b'"samples":' + self.samples_json)
        return b"{" + b",".join(parts) + b"}"


def plan_request(request: dict, samples_json: bool = False) -> PlanResult:
    """Plan ``request`` (the ``vsgate plan`` schema) here and now. Raises the planner's ``VsgateError``s.

    ``samples`` are at the request's servo period; ``servo_samples`` at the profile's servo period, the
    cycle the drives are configured for (the same object when the periods agree). When resampling at the
    profile's period breaks a limit, ``servo_samples`` is None and ``servo_error`` says why (the plan can
    still be returned, but not executed). ``samples_json``: also encode the samples for the reply.
    """
    import vsgate

    plan = vsgate.plan(request)
    samples = plan.sample()
    servo_samples, servo_error = samples, None
    if abs(plan.profile.servo_period - samples.period) > 1e-12:
        try:
            servo_samples = plan.sample(plan.profile.servo_period)
        except VsgateError as exc:
            servo_samples, servo_error = None, exc.to_dict()
    body = to_json_bytes({"duration": float(plan.duration), "summary": plan.summary(), "report": plan.report})
    return PlanResult(duration=float(plan.duration), samples=samples, profile=plan.profile.name,
                      servo_samples=servo_samples, servo_error=servo_error, body=body,
                      samples_json=to_json_bytes(samples.to_dict()) if samples_json else None)


def checked_request(request: Any, profile: str) -> dict:
    """``request`` as the gateway of ``profile`` plans it: a JSON object whose ``profile`` defaults to the
    gateway's; naming another is refused. Raises :class:`RequestError`."""
    if not isinstance(request, dict):
        raise RequestError(f"request must be a JSON object, got {type(request).__name__}")
    request = dict(request)
    named = request.setdefault("profile", profile)
    if named != profile:
        raise RequestError(f"profile: this gateway drives {profile!r}, the request names {named!r}")
    return request


def parse_plan_payload(payload: bytes | None, encoding: str | None, profile: str,
                       limit: int = MAX_PAYLOAD_BYTES) -> tuple[dict, bool]:
    """A plan query's body (bytes) as ``(request, return_samples)``: decoded, the gateway-only field
    ``return_samples`` taken out, the profile checked (:func:`checked_request`). Raises :class:`RequestError`
    naming the problem; the planner then names any field of the request it refuses."""
    body = decode_json_object(payload, encoding, limit=limit)
    return_samples = pop_bool(body, "return_samples")
    return checked_request(body, profile), return_samples


_PAYLOAD, _DICT, QUIT = b"P", b"D", b"Q"
_RESULT, _ERROR, WARM = b"R", b"E", b"W"
_LENGTH = struct.Struct("<I")


def pack_payload_request(payload: bytes, encoding: str | None, profile: str, limit: int) -> bytes:
    """The message asking a worker to parse and plan a plan query's ``payload``."""
    header = pickle.dumps((encoding, profile, limit), protocol=pickle.HIGHEST_PROTOCOL)
    return b"".join([_PAYLOAD, _LENGTH.pack(len(header)), header, payload])


def pack_dict_request(request: dict, samples_json: bool) -> bytes:
    """The message asking a worker to plan an already built ``request``."""
    return _DICT + pickle.dumps((request, samples_json), protocol=pickle.HIGHEST_PROTOCOL)


def answer(message: bytes) -> bytes:
    """Worker side: plan what ``message`` asks for; the :func:`pack_result` or :func:`pack_error` reply."""
    try:
        if message[:1] == _PAYLOAD:
            view = memoryview(message)
            (size,) = _LENGTH.unpack_from(view, 1)
            encoding, profile, limit = pickle.loads(view[1 + _LENGTH.size:1 + _LENGTH.size + size])
            request, samples_json = parse_plan_payload(bytes(view[1 + _LENGTH.size + size:]), encoding, profile,
                                                       limit)
        else:
            request, samples_json = pickle.loads(message[1:])
        return pack_result(plan_request(request, samples_json))
    except Exception as exc:  # noqa: BLE001 - every error goes back to the caller, who raises it
        return pack_error(exc)


def pack_result(result: PlanResult) -> bytes:
    """One message for ``result``: the body and samples JSON as they are, the trajectories as raw arrays."""
    servo = result.servo_samples
    servo_kind = "none" if servo is None else "same" if servo is result.samples else "own"
    parts = [result.body, result.samples_json or b"", result.samples.to_bytes(),
             servo.to_bytes() if servo_kind == "own" else b""]
    header = pickle.dumps({"duration": result.duration, "profile": result.profile,
                           "servo_error": result.servo_error, "servo": servo_kind,
                           "samples_json": result.samples_json is not None, "sizes": [len(p) for p in parts]},
                          protocol=pickle.HIGHEST_PROTOCOL)
    return b"".join([_RESULT, _LENGTH.pack(len(header)), header, *parts])


def unpack_result(message: bytes) -> PlanResult:
    """Gateway side: the :class:`PlanResult` of a :func:`pack_result` message; raises a packed error."""
    if message[:1] == _ERROR:
        raise pickle.loads(message[1:])
    view = memoryview(message)
    (size,) = _LENGTH.unpack_from(view, 1)
    offset = 1 + _LENGTH.size + size
    header = pickle.loads(view[1 + _LENGTH.size:offset])
    parts = []
    for size in header["sizes"]:
        parts.append(view[offset:offset + size])
        offset += size
    return PlanResult(duration=header["duration"], samples=None, profile=header["profile"],
                      servo_error=header["servo_error"], body=bytes(parts[0]),
                      samples_json=bytes(parts[1]) if header["samples_json"] else None,
                      packed=(parts[2], parts[3], header["servo"]))


def pack_error(exc: BaseException) -> bytes:
    """The planner's exception, pickled; one that does not survive the round trip goes as its message."""
    try:
        message = _ERROR + pickle.dumps(exc, protocol=pickle.HIGHEST_PROTOCOL)
        pickle.loads(message[1:])  # an exception class with its own __init__ may pickle but not unpickle
        return message
    except Exception:  # noqa: BLE001 - whatever the reason, the caller still gets the message
        return _ERROR + pickle.dumps(RuntimeError(f"{type(exc).__name__}: {exc}"))


#: multiprocessing.Connection's frame header (the message length, big-endian), for messages under 2 GiB
_FRAME = struct.Struct("!i")


def send_whole(conn, data: bytes) -> None:
    """``conn.send_bytes(data)`` in as few writes as the socket takes (one, for a plan result).

    ``Connection.send_bytes`` writes a message over 16 kB as two, its length and then the data; the first
    wakes the reader, which reads the length and sleeps again until the second: two wake-ups (each a
    cross-CPU interrupt on a virtual machine) where one does."""
    if len(data) > 0x7FFFFFFF:  # pragma: no cover - another frame format; never a plan result
        conn.send_bytes(data)
        return
    fd = conn.fileno()
    pending = memoryview(_FRAME.pack(len(data)) + data)
    while pending:
        pending = pending[os.write(fd, pending):]
