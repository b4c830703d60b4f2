"""The gateway's control queryables: stop (quick or along the path), enable, resume, override.

:class:`ControlHandlers` is the half of :class:`vsgate.gateway.service.Gateway` that answers them; the
Gateway's constructor sets what it uses (``motion``, ``path``, ``options``, ``_exec_lock``,
``_execution``, ``_stop_generation``, ``_launch``). Bodies (JSON):

- ``stop``: ``{}`` or ``{"mode": "quick"}``: the CiA 402 quick stop of every drive, asked for in the Zenoh
  callback itself, before anything can queue; ``{"mode": "path"}``: decelerate along the path as fast
  as the limits allow and hold at rest there, drives enabled (``vsgate client stop`` sends this unless
  ``--quick``). The reply comes once the arm is at rest. A stop while nothing moves is a no-op that says so.
- ``resume``: ``{}``: after a path stop, the rest of the execution from rest (a new execution id).
- ``override``: ``{"factor": f}``, 0.01 ≤ f ≤ 1 (0: a path stop): the running motion re-timed to f × its
  time-optimal speed, with a transition that stays within every limit.
"""
from __future__ import annotations

import dataclasses
import json
import logging

import zenoh

from vsgate.errors import RequestError, SafetyError, VsgateError
from vsgate.gateway.protocol import query_json

log = logging.getLogger(__name__)

STOP_MODES = ("quick", "path")


def wants_path_stop(query: zenoh.Query) -> bool:
    """True if a stop query asks for ``"mode": "path"``; anything unreadable means a quick stop."""
    try:
        payload = query.payload
        if payload is None:
            return False
        body = json.loads(payload.to_bytes() or b"{}")
        return isinstance(body, dict) and body.get("mode") == "path"
    except Exception:  # noqa: BLE001 - a stop that cannot be read still stops, the quick way
        return False


def stop_mode(body: dict) -> str:
    unknown = set(body) - {"mode"}
    if unknown:
        raise RequestError(f"stop: unknown field(s) {sorted(unknown)}; send {{\"mode\": \"path\"}} or "
                           f"{{\"mode\": \"quick\"}}")
    mode = body.get("mode", "quick")
    if mode not in STOP_MODES:
        raise RequestError(f"stop.mode: must be one of {list(STOP_MODES)}, got {mode!r}")
    return mode


class ControlHandlers:
    """stop / enable / resume / override (see the module docstring)."""

    def _request_stop_now(self) -> None:
        """Zenoh callback thread: ask for the quick stop at once (non-blocking); the stop lane's worker
        then waits for the drives to confirm it and answers."""
        with self._exec_lock:
            self._stop_generation += 1
        request = getattr(self.motion, "request_stop", None)
        if request is not None:
            try:
                request("stop requested over Zenoh")
            except Exception:  # noqa: BLE001 - the worker's motion.stop() reports what is wrong
                log.exception("immediate stop request failed")

    def _drives(self) -> None:
        if self.motion is None:
            raise SafetyError(f"gateway {self.options.robot} has no drives attached")

    def _handle_stop(self, query: zenoh.Query) -> dict:
        self._drives()
        try:
            mode = stop_mode(query_json(query, required=False, limit=self.options.max_payload))
        except RequestError as exc:
            # a stop that cannot be read still stops, the quick way (asked for in the callback unless it looked
            # like a path stop): see it through, then say what was wrong with the request
            self._request_stop_now()
            self.motion.stop(self.options.stop_timeout)
            if self.path is not None:
                self.path.forget()
            raise RequestError(f"{exc} (treated as a quick stop)") from None
        with self._exec_lock:
            self._stop_generation += 1
            running = self._execution
        if mode == "path" and self.path is not None:
            try:
                return self.path.path_stop()
            except BaseException:  # a backstop: a stop that failed still stops the arm
                self._request_stop_now()
                self.motion.stop(self.options.stop_timeout)
                raise
        if mode == "path":  # a drive side without the servo loop: no re-timing
            self._request_stop_now()
        if self.path is not None:
            self.path.forget()  # a quick stop may leave the path: nothing to resume
        ok = self.motion.stop(self.options.stop_timeout)
        if not ok:
            raise VsgateError(f"quick stop requested but not every drive reported it within "
                              f"{self.options.stop_timeout:g} s")
        return {"stopped": True, "mode": "quick", "was_running": running is not None,
                "execution_id": running.execution_id if running else None,
                **({} if running is not None else {"message": "nothing was moving"})}

    def _handle_enable(self, query: zenoh.Query) -> dict:
        self._drives()
        with self._exec_lock:
            if self._execution is not None:
                raise SafetyError(f"cannot enable while execution {self._execution.execution_id} runs")
        self.motion.enable()
        snap = self.motion.snapshot()
        return {"enabled": snap.enabled, "drives": [dataclasses.asdict(d) for d in snap.drives]}

    def _handle_resume(self, query: zenoh.Query) -> dict:
        self._drives()
        body = query_json(query, required=False, limit=self.options.max_payload)
        if body:
            raise RequestError(f"resume: takes no fields, got {sorted(body)}")
        if self.path is None:
            raise RequestError("resume: nothing to resume (this drive side has no path stop)")
        with self._exec_lock:
            stops_seen = self._stop_generation  # a stop while the rest is planned cancels the resume
        self._check_ready(self.motion.snapshot())
        point, samples, legs = self.path.resume_samples()
        if self.path.resumable is not point:
            raise SafetyError("resume: the stop point went away meanwhile (a quick stop, a fault or another "
                              "execution); nothing resumed")
        reply = self._launch(None, samples, legs, factor=point.factor, stops_seen=stops_seen)
        return {**reply, "resumed": point.execution_id, "from_s": point.s, "factor": point.factor}

    def _handle_override(self, query: zenoh.Query) -> dict:
        self._drives()
        body = query_json(query, limit=self.options.max_payload)
        unknown = set(body) - {"factor"}
        if unknown or "factor" not in body:
            raise RequestError("override: send {\"factor\": f} with 0.01 <= f <= 1 (0: stop along the path)"
                               + (f"; unknown field(s) {sorted(unknown)}" if unknown else ""))
        if self.path is None:
            raise SafetyError("override: this drive side cannot re-time a running motion")
        return self.path.override(body["factor"])
