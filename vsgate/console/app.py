"""The console's web application (Starlette): one page, a JSON API over the :class:`Bridge`, one WebSocket.

Routes (all JSON unless said otherwise; ROBOT as in ``vsgate/ROBOT/*``):

- ``GET /``: the page; ``/static/...`` its scripts, styles and the vendored uPlot.
- ``GET /api/info``: ``read_only``, ``token_required``, the frame period (s).
- ``GET /api/robots``: robots seen by their ``alive`` tokens.
- ``GET /api/robots/ROBOT/examples`` and ``.../examples/NAME``: requests of ``examples/`` for the robot's
  profile, and the demo's program for it (``demo``).
- ``POST /api/robots/ROBOT/validate`` ``{"text": "..."}`` or ``{"request": {...}}``: the gateway's validator,
  ``{"ok", "errors": [{"field", "code", "message"}]}``.
- ``POST /api/robots/ROBOT/plan`` ``{"request" | "text", "override": 0.01..1}``: validate, then plan through
  the gateway; ``{"ok", "plan": {moves, blends, sdot, path, ...}}`` or ``{"ok": false, "errors"}``.
  ``GET /api/plans/PLAN_ID/path.png``: the demo's 3-D figure of a program planned here.
- ``POST /api/robots/ROBOT/{execute,enable,stop,resume,override}``: the gateway's answer, refusals included
  (``{"ok", "reply" | "error"}``); 403 ``read_only`` in read-only mode.
- ``GET /api/recordings`` (the gateway's and the demo's, each entry with its ``source``),
  ``GET /api/recordings/FILE`` (download), ``POST /api/recordings/NAME/dry-run``.
- ``WS /ws?robot=ROBOT``: frames every ``frame_period`` s: ``{"type": "frame", "states": [...], "events": [...]}``
  with every state message and event since the last frame (the first frame carries the event history).

With a token (required when bound beyond loopback) every route wants it: header ``X-Console-Token``, query
``token=`` (the page passes it on), or the cookie the page sets.
"""
from __future__ import annotations

import asyncio
import json
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from vsgate.console.auth import TokenGate
from vsgate.console.bridge import Bridge
from vsgate.console.plan_view import path_png, plan_view
from vsgate.console.profiles import ProfileBook
from vsgate.console.recordings import Recordings
from vsgate.console.validation import error_entry, validate
from vsgate.errors import VsgateError

STATIC = Path(__file__).resolve().parent / "static"
CONTROL_ACTIONS = ("execute", "enable", "stop", "resume", "override")
#: plans whose figures the console keeps (for the PNG route)
PLAN_CACHE = 16


@dataclass
class ConsoleOptions:
    """How one console serves. frame_period: s between WebSocket frames (0.04: 25 Hz)."""

    read_only: bool = False
    token: str | None = None
    frame_period: float = 0.04
    examples_dir: Path | None = None
    record_dir: Path | None = None
    #: the demo's recordings directory (default: record_dir's ``demo/``, where ``vsgate demo`` records)
    demo_record_dir: Path | None = None
    #: robot -> profile name, where the robot's name is not its profile's
    profiles: dict[str, str] = field(default_factory=dict)


def _error(status: int, code: str, message: str) -> JSONResponse:
    return JSONResponse({"ok": False, "error": {"code": code, "message": message}}, status_code=status)


class Console:
    """The application's state: the bridge, the profiles, the plans planned here, the recordings."""

    def __init__(self, bridge: Bridge, profiles: ProfileBook, options: ConsoleOptions):
        self.bridge, self.profiles, self.options = bridge, profiles, options
        self.recordings = Recordings(options.record_dir, options.demo_record_dir)
        self._plans: OrderedDict[str, Any] = OrderedDict()
        self._plans_lock = threading.Lock()

    # ------------------------------------------------------------------ read
    async def index(self, request: Request) -> Response:
        return FileResponse(STATIC / "index.html")

    async def info(self, request: Request) -> Response:
        return JSONResponse({"read_only": self.options.read_only, "token_required": self.options.token is not None,
                             "frame_period": self.options.frame_period})

    async def robots(self, request: Request) -> Response:
        return JSONResponse({"robots": self.bridge.robots()})

    async def examples(self, request: Request) -> Response:
        robot = request.path_params["robot"]
        return JSONResponse({"examples": await run_in_threadpool(self.profiles.examples, robot,
                                                                 self.options.examples_dir)})

    async def example(self, request: Request) -> Response:
        robot, name = request.path_params["robot"], request.path_params["name"]
        try:
            body = await run_in_threadpool(self.profiles.example, robot, name, self.options.examples_dir)
        except VsgateError as exc:
            return _error(404, exc.code, str(exc))
        return JSONResponse({"name": name, "request": body})

    # ------------------------------------------------------------------ programs
    async def _request_of(self, request: Request) -> tuple[dict, Any]:
        try:
            body = await request.json()
        except ValueError:
            body = None
        if not isinstance(body, dict):
            raise VsgateError("the console expects a JSON object {\"text\": ...} or {\"request\": ...}")
        return body, body.get("request", body.get("text", ""))

    async def validate(self, request: Request) -> Response:
        robot = request.path_params["robot"]
        try:
            _body, source = await self._request_of(request)
            profile = self.profiles.profile(robot)
        except VsgateError as exc:
            return _error(400, exc.code, str(exc))
        return JSONResponse(await run_in_threadpool(validate, source, profile))

    async def plan(self, request: Request) -> Response:
        robot = request.path_params["robot"]
        try:
            body, source = await self._request_of(request)
            profile = self.profiles.profile(robot)
        except VsgateError as exc:
            return _error(400, exc.code, str(exc))
        checked = await run_in_threadpool(validate, source, profile)
        if not checked["ok"]:
            return JSONResponse(checked)
        req = checked["request"]
        if body.get("override") is not None:
            req["override"] = body["override"]
        answer = await run_in_threadpool(self.bridge.answer, robot, "plan", {**req, "return_samples": True})
        if not answer["ok"]:
            err = answer["error"]
            return JSONResponse({"ok": False, "errors": [error_entry(err.get("code", "error"),
                                                                     err.get("message", ""))]})
        view, data = await run_in_threadpool(plan_view, answer["reply"], req, profile, req.get("label", ""))
        with self._plans_lock:
            self._plans[view["plan_id"]] = data
            while len(self._plans) > PLAN_CACHE:
                self._plans.popitem(last=False)
        view["png"] = f"/api/plans/{view['plan_id']}/path.png" if data is not None else None
        return JSONResponse({"ok": True, "plan": view})

    async def plan_png(self, request: Request) -> Response:
        with self._plans_lock:
            data = self._plans.get(request.path_params["plan_id"])
        if data is None:
            return _error(404, "unknown_plan", "no program figure for this plan here (not planned by this console)")
        return Response(await run_in_threadpool(path_png, data), media_type="image/png")

    # ------------------------------------------------------------------ control
    async def control(self, request: Request) -> Response:
        robot, action = request.path_params["robot"], request.path_params["action"]
        if action not in CONTROL_ACTIONS:
            return _error(404, "unknown_action", f"no control {action!r} (one of {', '.join(CONTROL_ACTIONS)})")
        if self.options.read_only:
            return _error(403, "read_only", "this console is read-only (--read-only): it offers no control")
        try:
            body = await request.json()
        except ValueError:
            body = {}
        answer = await run_in_threadpool(self.bridge.answer, robot, action, body if isinstance(body, dict) else {})
        return JSONResponse(answer)

    # ------------------------------------------------------------------ recordings
    async def recordings_list(self, request: Request) -> Response:
        items = await run_in_threadpool(self.recordings.list)
        return JSONResponse({"directory": str(self.recordings.directory), "directories": self.recordings.directories,
                             "recordings": items})

    async def recording_file(self, request: Request) -> Response:
        name = request.path_params["name"]
        try:
            path = self.recordings.file(name)
        except VsgateError as exc:
            return _error(404, "not_found", str(exc))
        return FileResponse(path, filename=name, media_type="text/plain" if name.endswith(".log") else "application/json")

    async def dry_run(self, request: Request) -> Response:
        try:
            report = await run_in_threadpool(self.recordings.dry_run, request.path_params["name"])
        except VsgateError as exc:
            return _error(404, "not_found", str(exc))
        return JSONResponse(report)

    # ------------------------------------------------------------------ live view
    async def live(self, ws: WebSocket) -> None:
        robot = ws.query_params.get("robot", "")
        await ws.accept()
        state_seq = event_seq = 0
        loop = asyncio.get_running_loop()
        period = self.options.frame_period
        due = loop.time()
        try:
            while True:
                states, events, state_seq, event_seq = self.bridge.since(robot, state_seq, event_seq)
                await ws.send_text(json.dumps({"type": "frame", "robot": robot, "states": states, "events": events},
                                              allow_nan=False, default=str))
                # frames on a fixed schedule (a sleep of one period after each send ran at 19.2 of 20 Hz);
                # behind it by more than a period (a stalled host), start again from now: no burst
                due += period
                now = loop.time()
                if due < now - period:
                    due = now
                await asyncio.sleep(max(0.0, due - now))
        except (WebSocketDisconnect, RuntimeError, ConnectionError):
            return


def build_app(bridge: Bridge, profiles: ProfileBook, options: ConsoleOptions) -> Starlette:
    """The Starlette application over ``bridge`` (see the module docstring)."""
    c = Console(bridge, profiles, options)
    routes = [
        Route("/", c.index),
        Route("/api/info", c.info),
        Route("/api/robots", c.robots),
        Route("/api/robots/{robot}/examples", c.examples),
        Route("/api/robots/{robot}/examples/{name}", c.example),
        Route("/api/robots/{robot}/validate", c.validate, methods=["POST"]),
        Route("/api/robots/{robot}/plan", c.plan, methods=["POST"]),
        Route("/api/robots/{robot}/{action}", c.control, methods=["POST"]),
        Route("/api/plans/{plan_id}/path.png", c.plan_png),
        Route("/api/recordings", c.recordings_list),
        Route("/api/recordings/{name}", c.recording_file),
        Route("/api/recordings/{name}/dry-run", c.dry_run, methods=["POST"]),
        WebSocketRoute("/ws", c.live),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(routes=routes)
    app.state.console = c
    return TokenGate(app, options.token) if options.token else app
