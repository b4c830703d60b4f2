"""`vsgate console`: the operator console, a web page over one or more gateways (a Zenoh client of them).

    vsgate console                                   # http://127.0.0.1:8470/, Zenoh client of tcp/127.0.0.1:7447
    vsgate console --zenoh-config examples/zenoh/client-viewer.json5 --read-only
    vsgate console --sim-cell paper-arm              # a simulated cell beside it (what ./dev.sh console runs)
    vsgate console --host 0.0.0.0 --token SECRET     # beyond loopback: a token is required (made up if not given)

Robots are found by their ``vsgate/ROBOT/alive`` tokens; ``--connect`` / ``--zenoh-config`` as for
``vsgate client`` (``--connect`` repeated: several gateways, see :func:`console_settings`). ``--read-only``
offers no control; the gateway's access control stays the authority.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from vsgate.commands.serve import add_zenoh_arguments, zenoh_settings
from vsgate.errors import RequestError, VsgateError

#: the console's niceness: a gateway on the same host gets the CPU first (a gateway thread that holds the GIL
#: and is preempted by the console delays the servo loop, which waits for that GIL, at any priority)
CONSOLE_NICENESS = 10


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; anything "
                                                            "else requires a token)")
    parser.add_argument("--port", type=int, default=8470, help="TCP port (default 8470; 0: a free one)")
    parser.add_argument("--read-only", action="store_true", help="show everything, offer no control")
    parser.add_argument("--token", help="access token the page must present (default: none on loopback, "
                                        "made up at start otherwise)")
    parser.add_argument("--profile", action="append", default=[], metavar="ROBOT=PROFILE",
                        help="the profile of a robot whose name is not its profile's (repeatable)")
    parser.add_argument("--record-dir", metavar="DIR", help="the gateway's recordings directory (default "
                                                            "$VSGATE_RECORDINGS or ./recordings)")
    parser.add_argument("--demo-record-dir", metavar="DIR", help="the demo's recordings directory, listed beside "
                                                                 "the gateway's (default: its demo/ subdirectory)")
    parser.add_argument("--examples", metavar="DIR", help="directory of example requests (default examples/)")
    parser.add_argument("--frame-rate", type=float, default=25.0, help="live view frames per second (default 25)")
    parser.add_argument("--timeout", type=float, default=60.0, help="per-query timeout (s)")
    parser.add_argument("--nice", type=int, default=CONSOLE_NICENESS, metavar="N",
                        help=f"niceness the console runs at (default {CONSOLE_NICENESS}, as the planner workers: on a "
                             "gateway's host it yields the CPU to the gateway; 0 keeps the caller's)")
    parser.add_argument("--sim-cell", metavar="PROFILE", help="start a simulated cell (vsgate serve --sim-drives "
                                                             "on a virtual bus) and connect to it")
    parser.add_argument("--sim-model", choices=("twin", "kinematic"), default="twin",
                        help="the simulated cell's drive model (default twin)")
    add_zenoh_arguments(parser, default_mode=None)


def _profiles(pairs: list[str]) -> dict[str, str]:
    out = {}
    for pair in pairs:
        robot, sep, profile = pair.partition("=")
        if not sep or not robot or not profile:
            raise RequestError(f"--profile {pair!r}: expected ROBOT=PROFILE")
        out[robot] = profile
    return out


def console_settings(args: argparse.Namespace):
    """The console's Zenoh settings: the command line's (``--zenoh-config``, ``--mode``: as given); else client
    mode to ``--connect`` (default tcp/127.0.0.1:7447), as ``vsgate client``; with several ``--connect``
    endpoints, peer mode listening nowhere instead: a Zenoh client holds one session, to the first endpoint
    that answers, so it would see one of the gateways only."""
    from vsgate.gateway.config import DEFAULT_ENDPOINT

    settings = zenoh_settings(args)
    if settings.config_file is not None or settings.mode is not None:
        return settings
    connect = settings.connect or (DEFAULT_ENDPOINT,)
    several = len(connect) > 1
    return type(settings)(mode="peer" if several else "client", connect=connect,
                          listen=settings.listen if settings.listen is not None or not several else (),
                          loopback_only=settings.loopback_only)


#: the packages of the console extra (pyproject.toml ``[project.optional-dependencies] console``)
CONSOLE_EXTRA = ("starlette", "uvicorn", "websockets")


def _require_console_extra() -> None:
    """Refuse, saying what to install, where the console's web stack is missing (a plain ``pip install``)."""
    import importlib.util

    missing = []
    for name in CONSOLE_EXTRA:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):  # e.g. a module set to None in sys.modules
            found = False
        if not found:
            missing.append(name)
    if missing:
        raise VsgateError(f"the console needs {', '.join(missing)} (not installed here): pip install -e '.[console]' "
                          "(./dev.sh installs it)")


def run(args: argparse.Namespace) -> int:
    _require_console_extra()
    from vsgate.console.app import ConsoleOptions
    from vsgate.console.cell import SimCell
    from vsgate.console.server import serve
    from vsgate.gateway.config import build_config

    if not 1.0 <= args.frame_rate <= 100.0:
        raise RequestError(f"--frame-rate: {args.frame_rate} must be in [1, 100] frames per second")
    options = ConsoleOptions(read_only=args.read_only, token=args.token, frame_period=1.0 / args.frame_rate,
                             examples_dir=Path(args.examples) if args.examples else None,
                             record_dir=Path(args.record_dir) if args.record_dir else None,
                             demo_record_dir=Path(args.demo_record_dir) if args.demo_record_dir else None,
                             profiles=_profiles(args.profile))
    cell = None
    if args.sim_cell:
        cell = SimCell(args.sim_cell, sim_model=args.sim_model, record_dir=args.record_dir)
        print(f"vsgate console: starting the simulated cell ({args.sim_cell}, drives on {cell.bus}, gateway on "
              f"{cell.endpoint})", flush=True)
        cell.start()
        if not args.connect and not args.zenoh_config:
            args.connect = [cell.endpoint]
    if args.nice > 0 and hasattr(os, "nice"):
        os.nice(args.nice)  # after the simulated cell started: it keeps the caller's niceness
    try:
        serve(build_config(console_settings(args)), args.host, args.port, options, timeout=args.timeout,
              say=lambda line: print(line, flush=True))
    finally:
        if cell is not None:
            cell.close()
            print("vsgate console: simulated cell stopped", file=sys.stderr)
    return 0
