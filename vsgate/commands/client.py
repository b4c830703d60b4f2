"""`vsgate client`: talk to a running gateway over Zenoh.

    vsgate client [--name ur10] plan request.json [--return-samples] [--json]
    vsgate client execute --plan-id plan-... [--approach]
    vsgate client execute --request request.json [--approach] [--no-wait]
    vsgate client stop [--quick]
    vsgate client resume
    vsgate client override F
    vsgate client enable
    vsgate client state [--follow]

``plan`` prints the plan's summary as text (moves, durations, blends; ``--json``: the gateway's reply).
``state`` prints the gateway's state (JSON) on stdout and, without ``--follow``, one line on stderr with
the drives' ``status`` word and what to do, e.g. ``drives: not_enabled: drives configured, not enabled:
send enable`` right after ``vsgate serve`` started. It waits ``--timeout`` s (default 5) for a state message.

Without ``--zenoh-config`` the client connects (client mode) to tcp/127.0.0.1:7447. The exit code says what
went wrong (:data:`vsgate.gateway.client.GATEWAY_EXIT_CODES`, the table in :data:`EPILOG`). Only Zenoh and
the client are imported: no numpy, planner or CAN stack (``vsgate client state`` starts in a fraction of
a second).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vsgate.commands.serve import add_zenoh_arguments, zenoh_settings
from vsgate.errors import RequestError

#: s: per query, and what ``state`` waits for a state message, unless ``--timeout`` says otherwise
QUERY_TIMEOUT = 30.0
STATE_TIMEOUT = 5.0
#: exit code of ``execute`` when the execution ended ``stopped`` / ``fault``
EXIT_STOPPED = 1
EXIT_FAULT = 6

EPILOG = """exit codes:
  0   done (execute: the motion finished, in position)
  1   execute: the motion was stopped (stop, override 0); another or an unknown error
  2   bad request (bad_request, too_large)        3  bad profile (bad_profile)
  4   bad path (bad_path)                         5  infeasible (infeasible)
  6   drive fault (drive_fault; execute: the motion ended in a fault)
  7   refused (refused: drives not enabled, far from the start, another motion running, ...)
  8   bad Zenoh configuration (bad_config)        9  no gateway answered (unavailable)
  10  another master is active on the bus (other_master)
  11  unknown plan id (unknown_plan)              12 busy: the gateway's queue is full, retry (busy)
  13  the gateway is shutting down (shutting_down)
  14  the planner timed out (timeout)             15 internal error of the gateway (internal)
  17  a solver of the planner gave no answer (solver_failed; not infeasibility)
  130 interrupted (Ctrl-C)                        141 output pipe closed (e.g. | head)"""

#: what vsgate.cli passes to the subparser
PARSER_OPTIONS = {"epilog": EPILOG, "formatter_class": argparse.RawDescriptionHelpFormatter}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--name", default="ur10", help="ROBOT of the gateway (vsgate/ROBOT/*), default ur10")
    add_zenoh_arguments(parser, default_mode=None)
    parser.add_argument("--timeout", type=float, default=None,
                        help=f"s: per query (default {QUERY_TIMEOUT:g}); for state, the wait for a state message "
                             f"(default {STATE_TIMEOUT:g})")
    sub = parser.add_subparsers(dest="action", required=True)
    p = sub.add_parser("plan", help="plan a request (JSON file, or - for stdin); prints its summary")
    p.add_argument("request", help="JSON request file or -")
    p.add_argument("--return-samples", action="store_true", help="include the servo-rate samples in the reply")
    p.add_argument("--json", action="store_true", help="print the gateway's reply as JSON instead of a summary")
    e = sub.add_parser("execute", help="execute a stored plan or a request; waits for the end and prints statistics")
    src = e.add_mutually_exclusive_group(required=True)
    src.add_argument("--plan-id")
    src.add_argument("--request", help="JSON request file or -")
    e.add_argument("--approach", action="store_true", help="move to the path start first if the arm is elsewhere")
    e.add_argument("--no-wait", action="store_true", help="return once accepted")
    st = sub.add_parser("stop", help="stop along the path and hold there, drives enabled (resume continues)")
    st.add_argument("--quick", action="store_true", help="the CiA 402 quick stop instead (every axis on its own ramp)")
    sub.add_parser("resume", help="after a stop along the path: run the rest of the motion")
    o = sub.add_parser("override", help="speed override of the running motion: F × the time-optimal speed")
    o.add_argument("factor", type=float, help="0.01..1 (0: stop along the path)")
    sub.add_parser("enable", help="fault reset + enable the drives (after start: they start not enabled; after "
                                  "a stop or a fault)")
    s = sub.add_parser("state", help="print the gateway's state")
    s.add_argument("--follow", action="store_true", help="keep printing state messages")


def read_json(source: str) -> dict:
    try:
        text = sys.stdin.read() if source == "-" else Path(source).read_text()
    except OSError as exc:
        raise RequestError(f"cannot read request {source}: {exc.strerror}") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RequestError(f"{source}: not valid JSON: {exc.msg} at line {exc.lineno}") from None
    if not isinstance(obj, dict):
        raise RequestError(f"{source}: must hold a JSON object")
    return obj


def client_settings(args: argparse.Namespace):
    """The Zenoh settings: the command line's, else client mode to the default endpoint."""
    from vsgate.gateway.config import DEFAULT_ENDPOINT

    settings = zenoh_settings(args)
    if settings.config_file is None and settings.mode is None:
        settings = type(settings)(mode="client", listen=settings.listen,
                                  connect=settings.connect or (DEFAULT_ENDPOINT,), loopback_only=settings.loopback_only)
    return settings


def run(args: argparse.Namespace) -> int:
    from vsgate.commands.output.log_format import configure
    from vsgate.gateway.client import Client
    from vsgate.gateway.config import build_config

    configure("vsgate client")
    if args.timeout is not None and not args.timeout > 0:
        raise RequestError(f"--timeout: {args.timeout:g} s must be positive")
    timeout = QUERY_TIMEOUT if args.timeout is None else args.timeout
    with Client(args.name, config=build_config(client_settings(args)), timeout=timeout) as client:
        if args.action == "plan":
            reply = client.plan(read_json(args.request), return_samples=args.return_samples)
            if args.json:
                print(json.dumps(reply, indent=2))
            else:
                from vsgate.commands.output.plan_text import reply_lines

                print("\n".join(reply_lines(reply)))
        elif args.action == "execute":
            return execute(client, args)
        elif args.action == "stop":
            print(json.dumps(client.stop("quick" if args.quick else "path")))
        elif args.action == "resume":
            print(json.dumps(client.resume()))
        elif args.action == "override":
            print(json.dumps(client.override(args.factor)))
        elif args.action == "enable":
            print(json.dumps(client.enable()))
        elif args.action == "state":
            state_wait = STATE_TIMEOUT if args.timeout is None else args.timeout
            with client.subscribe("state") as sub:
                while True:
                    state = sub.get(state_wait, what=f"state message on {client.keys.state}")
                    print(json.dumps(state), flush=True)
                    if not args.follow:
                        print(f"drives: {state.get('status', 'unknown')}: {state.get('status_message') or ''}",
                              file=sys.stderr)
                        break
    return 0


def execute(client, args: argparse.Namespace) -> int:
    """``execute``: with a progress bar until the end event; the result and its warnings; the exit code."""
    from vsgate.commands.output.progress import ProgressDisplay, format_result

    request = read_json(args.request) if args.request else None
    if args.no_wait:
        print(json.dumps(client.execute(plan_id=args.plan_id, request=request, approach=args.approach)))
        return 0
    bar = ProgressDisplay()
    try:
        event = client.execute_and_wait(plan_id=args.plan_id, request=request, approach=args.approach,
                                        on_progress=bar.on_state)
    except BaseException:
        bar.finish()
        raise
    bar.finish(completed=event.get("event") == "finished", duration=event.get("duration"))
    print(format_result(event))
    return {"finished": 0, "fault": EXIT_FAULT}.get(event.get("event"), EXIT_STOPPED)
