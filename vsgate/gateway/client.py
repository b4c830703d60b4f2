"""Python client of a vsgate gateway over Zenoh.

    with Client("ur10", connect=["tcp/127.0.0.1:7447"]) as c:
        plan = c.plan({"path": {"kind": "joint", "waypoints": [...]}})
        result = c.execute_and_wait(plan_id=plan["plan_id"], on_progress=print)

Errors from the gateway arrive as :class:`GatewayError` with the gateway's
``code`` (``bad_request``, ``refused``, ``busy``, ...) and message; the full
error body (e.g. ``approach_available``) is in ``.body``.
"""
from __future__ import annotations

import json
import queue
import threading
import time
from typing import Any, Callable

import zenoh

from vsgate.errors import VsgateError
from vsgate.gateway.config import DEFAULT_ENDPOINT, ZenohSettings, build_config, loopback_only_from_env
from vsgate.gateway.protocol import Keys, to_json_bytes


#: exit code of ``vsgate client`` per gateway error ``code``: the codes of :mod:`vsgate.errors` where the
#: gateway's error is one of them, distinct ones for the gateway's own; any other code exits 1
GATEWAY_EXIT_CODES: dict[str, int] = {
    "bad_request": 2, "too_large": 2, "bad_profile": 3, "bad_path": 4, "infeasible": 5, "drive_fault": 6,
    "refused": 7, "bad_config": 8, "unavailable": 9, "other_master": 10, "unknown_plan": 11, "busy": 12,
    "shutting_down": 13, "timeout": 14, "internal": 15, "solver_failed": 17,
}


class GatewayError(VsgateError):
    """An error reply from the gateway; ``code`` is the gateway's tag, ``exit_code`` the command line's
    (:data:`GATEWAY_EXIT_CODES`)."""

    def __init__(self, body: dict[str, Any]):
        super().__init__(str(body.get("message", body)))
        self.body = body
        self.code = str(body.get("code", "error"))
        self.exit_code = GATEWAY_EXIT_CODES.get(self.code, 1)

    def to_dict(self) -> dict:
        return dict(self.body)


class GatewayUnavailable(VsgateError):
    """No gateway answered (not running, wrong name, not reachable, or access denied)."""

    code = "unavailable"
    exit_code = 9


class Client:
    """A Zenoh session talking to the gateway of robot ``robot``.

    config: a ready ``zenoh.Config``; otherwise a client-mode config connecting to ``connect``
    (default :data:`DEFAULT_ENDPOINT`) with multicast scouting off. timeout: per query (s).
    """

    def __init__(self, robot: str, *, config: zenoh.Config | None = None, connect: list[str] | None = None,
                 timeout: float = 30.0):
        self.keys = Keys(robot)
        self.timeout = timeout
        if config is None:
            config = build_config(ZenohSettings(mode="client", connect=tuple(connect or [DEFAULT_ENDPOINT]),
                                                loopback_only=loopback_only_from_env()))
        try:
            self.session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise GatewayUnavailable(f"cannot open a Zenoh session to reach gateway {robot!r}: {exc} "
                                     "(is the gateway or router running there, and are your credentials "
                                     "right?)") from None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.session.close()

    # ------------------------------------------------------------------ queries
    def query(self, key: str, body: dict | None = None, *, payload: bytes | None = None,
              encoding: str | zenoh.Encoding | None = zenoh.Encoding.APPLICATION_JSON,
              timeout: float | None = None) -> dict:
        """Send one query; return the reply's JSON object or raise GatewayError / GatewayUnavailable."""
        data = payload if payload is not None else (to_json_bytes(body) if body is not None else None)
        kwargs: dict[str, Any] = {"timeout": self.timeout if timeout is None else timeout}
        if data is not None:
            kwargs["payload"] = data
            if encoding is not None:
                kwargs["encoding"] = encoding
        replies = self.session.get(key, **kwargs)
        for reply in replies:
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            err = reply.err.payload.to_bytes()
            try:
                body_err = json.loads(err)
            except ValueError:
                body_err = {"code": "error", "message": err.decode(errors="replace")}
            if not isinstance(body_err, dict):
                body_err = {"code": "error", "message": str(body_err)}
            raise GatewayError(body_err)
        raise GatewayUnavailable(f"no gateway answered on {key} (is `vsgate serve` running with this name, "
                                 "reachable, and are you allowed to use it?)")

    def plan(self, request: dict, *, return_samples: bool = False) -> dict:
        body = dict(request)
        if return_samples:
            body["return_samples"] = True
        return self.query(self.keys.plan, body)

    def execute(self, *, plan_id: str | None = None, request: dict | None = None, approach: bool = False) -> dict:
        body: dict[str, Any] = {"plan_id": plan_id} if plan_id is not None else {"request": request}
        if approach:
            body["approach"] = True
        return self.query(self.keys.execute, body)

    def stop(self, mode: str = "path") -> dict:
        """Stop the running motion: ``"path"`` (default) decelerates along the path and holds there, drives
        enabled (resumable); ``"quick"`` is the CiA 402 quick stop of every drive. Answers once at rest."""
        return self.query(self.keys.stop, {"mode": mode})

    def resume(self) -> dict:
        """After a path stop: the rest of the motion from rest (a new execution)."""
        return self.query(self.keys.resume, {})

    def override(self, factor: float) -> dict:
        """Re-time the running motion to ``factor`` (0.01–1; 0: path stop) × its time-optimal speed."""
        return self.query(self.keys.override, {"factor": factor})

    def enable(self) -> dict:
        """Fault reset + enable the drives: after the gateway started (its drives start configured, not
        enabled), after a stop or a fault. Reply ``{"enabled": bool, "drives": [...]}``."""
        return self.query(self.keys.enable, {})

    def alive(self, timeout: float = 2.0) -> bool:
        """True when the gateway's liveliness token is visible."""
        for reply in self.session.liveliness().get(self.keys.alive, timeout=timeout):
            if reply.ok is not None:
                return True
        return False

    def wait_alive(self, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.alive(timeout=1.0):
                return
            time.sleep(0.05)
        raise GatewayUnavailable(f"gateway {self.keys.robot} not alive within {timeout:g} s")

    # ------------------------------------------------------------------ subscriptions
    def subscribe(self, which: str) -> "Subscription":
        """Subscribe to ``state`` or ``events``; messages are decoded JSON dicts."""
        key = {"state": self.keys.state, "events": self.keys.events}[which]
        return Subscription(self.session, key)

    def next_state(self, timeout: float = 5.0) -> dict:
        with self.subscribe("state") as sub:
            return sub.get(timeout)

    def execute_and_wait(self, *, plan_id: str | None = None, request: dict | None = None, approach: bool = False,
                         on_progress: Callable[[dict], None] | None = None, timeout: float | None = None) -> dict:
        """Execute and block until the execution's ``finished``/``stopped``/``fault`` event; return that event.

        on_progress receives each state message while the execution runs. timeout (s) defaults to
        the accepted duration + 30 s.
        """
        with self.subscribe("events") as events, self.subscribe("state") as states:
            accepted = self.execute(plan_id=plan_id, request=request, approach=approach)
            exec_id = accepted["execution_id"]
            deadline = time.monotonic() + (timeout if timeout is not None else float(accepted["duration"]) + 30.0)
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise GatewayUnavailable(f"no end event for execution {exec_id} before the deadline")
                event = events.poll(min(0.1, remaining))
                if event is not None and event.get("execution_id") in (exec_id, None) \
                        and event.get("event") in ("finished", "stopped", "fault"):
                    return {**event, "accepted": accepted}
                if on_progress is not None:
                    for state in states.drain():
                        on_progress(state)


class Subscription:
    """A Zenoh subscriber delivering decoded JSON dicts into a queue."""

    def __init__(self, session: zenoh.Session, key: str, maxsize: int = 1000):
        self._queue: queue.Queue[dict] = queue.Queue(maxsize=maxsize)
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        try:
            self._queue.put_nowait(msg)
        except queue.Full:  # keep the newest: drop the oldest
            try:
                self._queue.get_nowait()
                self._queue.put_nowait(msg)
            except (queue.Empty, queue.Full):
                pass

    def poll(self, timeout: float) -> dict | None:
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def get(self, timeout: float, what: str = "") -> dict:
        """The next message, waiting at most ``timeout`` s; GatewayUnavailable (naming ``what``) if none came."""
        msg = self.poll(timeout)
        if msg is None:
            raise GatewayUnavailable(f"no {what or 'message'} within {timeout:g} s (is the gateway running, "
                                     "with this name, and may you watch it?)")
        return msg

    def drain(self) -> list[dict]:
        out = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> "Subscription":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
