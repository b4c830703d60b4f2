"""A plan request and its result as they cross the pipe between the gateway and a planner process.

No Zenoh here: the planner processes import this module. Gateway -> worker, one message per request:

- ``b"P"`` + a pickled header ``(encoding, profile, limit)`` + the plan query's payload bytes, as Zenoh
  delivered them: the worker decodes and checks the body itself (:func:`parse_plan_payload`: the same
  functions, so the same errors with the same messages, as the gateway's own checks), so a plan query's
  JSON is parsed once, in the planner process, not in the servo process first;
- ``b"D"`` + a pickled ``(request, samples_json)``: a request the gateway built itself (an approach move,
  an execute's inline request);
- ``b"Q"``: exit.

Worker -> gateway, per request either ``b"E"`` + a pickled exception, or two messages: first ``b"R"`` + a
header length + a pickled header (numbers, names, part sizes) + the parts the reply needs (the reply body
JSON, the samples JSON when asked for), then ``b"S"`` + a header length + a pickled header + the sample
arrays raw. The reply goes out on the first message: the arrays (about 216 bytes per servo sample, so MB
for a long motion; packed after the first message is written) are read from the pipe later, by whoever needs
them first (:class:`PlanResult`) or before that worker's next request is sent or its next result read: a
worker writing more than the pipe holds waits for that read before it reads anything; ``b"W"`` once, when
the worker has warmed up.
"""
from __future__ import annotations

import functools
import json
import os
import pickle
import struct
import threading
from typing import Any, Callable, Iterator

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
    and drops it). A result read from a worker's messages (:func:`unpack_head`) decodes its trajectories on
    first use: the plan reply needs only the body, so the arrays are read from the worker's pipe and decoded
    only when asked for (:attr:`samples`, :attr:`servo_samples`: they raise a :class:`VsgateError` if the
    worker died before writing them).
    """

    def __init__(self, duration: float, samples: SampledTrajectory | None, profile: str,
                 servo_samples: SampledTrajectory | None = None, servo_error: dict[str, Any] | None = None,
                 body: bytes = b"{}", samples_json: bytes | None = None, *,
                 packed: Callable[[], tuple] | None = None):
        self.duration = duration
        self.profile = profile
        self.servo_error = servo_error
        self.body = body
        self.samples_json = samples_json
        # (samples, servo_samples), or None while ``packed`` (which gives the two raw parts and how servo
        # relates, read from the worker's pipe on the first call) waits
        self._trajectories = None if packed is not None else (samples, servo_samples)
        self._packed = packed

    @property
    def samples(self) -> SampledTrajectory:
        return self._unpacked()[0]

    @property
    def servo_samples(self) -> SampledTrajectory | None:
        return self._unpacked()[1]

    def _unpacked(self) -> tuple:
        if self._trajectories is None:
            packed = self._packed  # read from the pipe outside the lock: it may wait for the worker
            parts = packed() if packed is not None else None  # None: another thread has just decoded them
            with _UNPACK_LOCK:  # one decoding, so servo_samples is samples when they are the same trajectory
                if self._trajectories is None:
                    samples_part, servo_part, servo_kind = parts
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


class PlanTimeout(VsgateError):
    code = "timeout"


#: how long (s) the arrays of a result may take to follow it: they are written right after it
SAMPLES_TIMEOUT = 10.0


class PendingSamples:
    """A result's arrays, still in its worker's pipe: called (by :class:`PlanResult`), it reads them (and those
    of earlier results before them) if nobody has yet, and returns ``(samples part, servo part, servo kind)``."""

    def __init__(self, worker: Any):
        self._worker = worker  # the planner pool's worker: its ``conn``, ``reads`` (a lock) and ``unread`` (a deque)
        self.parts: tuple | None = None
        self.error: BaseException | None = None

    def __call__(self) -> tuple:
        if self.parts is None and self.error is None:
            with self._worker.reads:
                try:
                    while self.parts is None and self.error is None:
                        self._worker.unread[0].read_locked()
                except (EOFError, OSError, PlanTimeout):  # self.error is set: raised below
                    pass
        if self.error is not None:
            raise self.error
        return self.parts

    def read_locked(self) -> None:
        """Read this result's message, the next in the pipe (the worker's ``reads`` held); on a broken pipe every
        unread result gets the error, which is raised."""
        worker = self._worker
        try:
            if not worker.conn.poll(SAMPLES_TIMEOUT):
                raise PlanTimeout(f"the planner process did not send a plan's samples within {SAMPLES_TIMEOUT:g} s")
            message = worker.conn.recv_bytes()
        except (EOFError, OSError, PlanTimeout) as exc:
            failure = exc if isinstance(exc, PlanTimeout) else VsgateError(
                "the planner process died before sending a plan's samples (that plan cannot be executed)")
            for pending in worker.unread:
                pending.error = failure
            worker.unread.clear()
            if isinstance(exc, PlanTimeout):  # its pipe is out of step now: it must not answer anyone again
                worker.process.kill()
            raise
        worker.unread.popleft()
        try:
            self.parts = unpack_samples(message)
        except Exception as exc:  # noqa: BLE001 - the planner's error packing them; raised to whoever asks
            self.error = exc if isinstance(exc, VsgateError) else VsgateError(
                f"planner process: the plan's samples could not be read: {type(exc).__name__}: {exc}")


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
_RESULT, _SAMPLES, _ERROR, WARM = b"R", b"S", b"E", b"W"
_LENGTH = struct.Struct("<I")


def pack_payload_request(payload: bytes, encoding: str | None, profile: str, limit: int) -> bytes:
    """The message asking a worker to parse and plan a plan query's ``payload``."""
    return _payload_prefix(encoding, profile, limit) + payload


@functools.lru_cache(maxsize=64)
def _payload_prefix(encoding: str | None, profile: str, limit: int) -> bytes:
    # the same few (encoding, profile, limit) on every request: pickled once, not in every Zenoh callback
    header = pickle.dumps((encoding, profile, limit), protocol=pickle.HIGHEST_PROTOCOL)
    return _PAYLOAD + _LENGTH.pack(len(header)) + header


def pack_dict_request(request: dict, samples_json: bool) -> bytes:
    """The message asking a worker to plan an already built ``request``."""
    return _DICT + pickle.dumps((request, samples_json), protocol=pickle.HIGHEST_PROTOCOL)


def answer(message: bytes) -> Iterator[bytes]:
    """Worker side: plan what ``message`` asks for; yields the :func:`pack_error` message, or the
    :func:`pack_head` message and then (packed only once the first is written) the :func:`pack_samples` one."""
    try:
        if message[:1] == _PAYLOAD:
            view = memoryview(message)
            (size,) = _LENGTH.unpack_from(view, 1)
            encoding, profile, limit = pickle.loads(view[1 + _LENGTH.size:1 + _LENGTH.size + size])
            request, samples_json = parse_plan_payload(view[1 + _LENGTH.size + size:], encoding, profile, limit)
        else:
            request, samples_json = pickle.loads(message[1:])
        result = plan_request(request, samples_json)
        head = pack_head(result)
    except Exception as exc:  # noqa: BLE001 - every error goes back to the caller, who raises it
        yield pack_error(exc)
        return
    yield head
    try:
        yield pack_samples(result)
    except Exception as exc:  # noqa: BLE001 - never expected; the reader raises it when the samples are asked for
        yield pack_error(VsgateError(f"planner process: the plan's samples could not be packed: {exc}"))


def _pack(kind: bytes, header: dict, parts: list[bytes]) -> bytes:
    head = pickle.dumps({**header, "sizes": [len(p) for p in parts]}, protocol=pickle.HIGHEST_PROTOCOL)
    return b"".join([kind, _LENGTH.pack(len(head)), head, *parts])


def _unpack(message: bytes) -> tuple[dict, list[memoryview]]:
    view = memoryview(message)
    (size,) = _LENGTH.unpack_from(view, 1)
    offset = 1 + _LENGTH.size + size
    header = pickle.loads(view[1 + _LENGTH.size:offset])
    parts = []
    for size in header["sizes"]:
        parts.append(view[offset:offset + size])
        offset += size
    return header, parts


def pack_head(result: PlanResult) -> bytes:
    """The first message for ``result``: what the plan reply needs (the body and samples JSON as they are)."""
    return _pack(_RESULT, {"duration": result.duration, "profile": result.profile, "servo_error": result.servo_error,
                           "samples_json": result.samples_json is not None},
                 [result.body, result.samples_json or b""])


def pack_samples(result: PlanResult) -> bytes:
    """The second message for ``result``: its trajectories as raw arrays (:meth:`SampledTrajectory.to_bytes`)."""
    servo = result.servo_samples
    servo_kind = "none" if servo is None else "same" if servo is result.samples else "own"
    return _pack(_SAMPLES, {"servo": servo_kind},
                 [result.samples.to_bytes(), servo.to_bytes() if servo_kind == "own" else b""])


def is_error(message: bytes) -> bool:
    """True for a :func:`pack_error` message."""
    return message[:1] == _ERROR


def is_head(message: bytes) -> bool:
    """True for a :func:`pack_head` message (a :func:`pack_samples` one follows it on the pipe)."""
    return message[:1] == _RESULT


def unpack_head(message: bytes, samples: Callable[[], tuple]) -> PlanResult:
    """Gateway side: the :class:`PlanResult` of a :func:`pack_head` message, whose trajectories ``samples``
    gives when first asked for (:func:`unpack_samples` of the message that follows); raises a packed error."""
    if message[:1] == _ERROR:
        raise pickle.loads(message[1:])
    header, parts = _unpack(message)
    return PlanResult(duration=header["duration"], samples=None, profile=header["profile"],
                      servo_error=header["servo_error"], body=bytes(parts[0]),
                      samples_json=bytes(parts[1]) if header["samples_json"] else None, packed=samples)


def unpack_samples(message: bytes) -> tuple:
    """Gateway side: ``(samples part, servo part, servo kind)`` of a :func:`pack_samples` message; raises a
    packed error."""
    if message[:1] == _ERROR:
        raise pickle.loads(message[1:])
    if message[:1] != _SAMPLES:
        raise VsgateError("planner process: expected the plan's samples, got another message")
    header, parts = _unpack(message)
    return parts[0], parts[1], header["servo"]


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
