"""`vsgate serve`: run one arm's gateway (plan/execute/stop/state over Zenoh).

    vsgate serve --profile ur10 --can virtual:vsgate --sim-drives
    vsgate serve --profile ur10 --can socketcan:can0 --zenoh-config examples/zenoh/gateway-acl.json5

Without ``--zenoh-config``: peer mode, listen on tcp/127.0.0.1:7447, multicast scouting off.
SIGINT/SIGTERM bring the drives to a safe stop and close the Zenoh session.

Safe start: the drives are booted and configured but not enabled (switch on disabled) until a client sends
``enable`` (``vsgate client enable``); the ready line says so. ``--enable-at-start`` enables them at start.
One master per bus: before anything is configured the bus is listened to (nothing sent) for another
master's SYNC, gateway heartbeat, NMT or SDO/RPDO traffic to the drives (:mod:`drivers.bus_guard`); if one
is active, serve refuses to start (exit code 10) and the other's drives are not touched.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from vsgate.errors import RequestError
from vsgate.gateway.config import ZenohSettings, build_config, exposure_warnings, loopback_only_from_env


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", required=True, help="robot profile name (profiles/NAME.yaml) or YAML path")
    parser.add_argument("--can", required=True, metavar="INTERFACE:CHANNEL",
                        help="CAN bus: virtual:NAME, remote:ws://127.0.0.1:PORT or socketcan:can0")
    parser.add_argument("--sim-drives", action="store_true",
                        help="run the profile's simulated CiA 402 drives in-process on this bus")
    parser.add_argument("--sim-model", choices=("twin", "kinematic"), default="twin",
                        help="simulated drives: the physical twin (arm dynamics behind CSP cascades; default) or "
                             "the fast kinematic model")
    parser.add_argument("--enable-at-start", action="store_true",
                        help="enable the drives once booted (default: configured, not enabled, until a client "
                             "sends enable)")
    add_zenoh_arguments(parser, default_mode=None)
    parser.add_argument("--name", help="ROBOT in the key expressions vsgate/ROBOT/* (default: the profile name)")
    parser.add_argument("--plan-processes", type=int, default=1, help="planner worker processes (default 1)")
    parser.add_argument("--plan-store", type=int, default=64,
                        help="plans kept for execute by plan_id, least recently used evicted (default 64)")
    parser.add_argument("--record-dir", metavar="DIR",
                        help="where every execution is recorded (CAN log + sidecar; default $VSGATE_RECORDINGS "
                             "or ./recordings)")
    parser.add_argument("--keep", type=int, metavar="N", help="recordings to keep (default $VSGATE_RECORDINGS_KEEP or 20)")
    parser.add_argument("--no-record", action="store_true", help="do not record executions")
    parser.add_argument("--no-cpu-split", action="store_true",
                        help="do not pin this process to one CPU and the express planner to the others "
                             "(default with 2 or more CPUs; see vsgate.gateway.cpus)")
    parser.add_argument("-v", "--verbose", action="store_true")


def add_zenoh_arguments(parser: argparse.ArgumentParser, default_mode: str | None) -> None:
    parser.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config file (router mode, TLS, auth, ACL)")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="Zenoh listen endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; overrides the file)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. a router tcp/127.0.0.1:7446 (repeatable)")
    parser.add_argument("--mode", choices=("peer", "client", "router"), default=default_mode,
                        help="Zenoh mode (default: the file's, else " + (default_mode or "peer") + ")")


def zenoh_settings(args: argparse.Namespace) -> ZenohSettings:
    return ZenohSettings(config_file=args.zenoh_config, mode=args.mode,
                         listen=tuple(args.listen) if args.listen else None,
                         connect=tuple(args.connect) if args.connect else None,
                         loopback_only=loopback_only_from_env())


def run(args: argparse.Namespace) -> int:
    from vsgate.gateway.motion_control.loop_motion import NOT_ENABLED, open_drive_side
    from vsgate.gateway.protocol import Keys
    from vsgate.gateway.service import Gateway, GatewayOptions
    from vsgate.profile import load_profile

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not 0 <= args.plan_processes <= 16:
        raise RequestError(f"--plan-processes: {args.plan_processes} must be in [0, 16]")
    if not 1 <= args.plan_store <= 10_000:
        raise RequestError(f"--plan-store: {args.plan_store} must be in [1, 10000]")
    profile = load_profile(args.profile)
    config = build_config(zenoh_settings(args))
    for warning in exposure_warnings(config):
        print(f"vsgate serve: warning: {warning}", file=sys.stderr)
    robot = args.name or profile.name
    stop = threading.Event()

    def on_signal(signum, _frame):
        print(f"vsgate serve: {signal.Signals(signum).name}: stopping the arm and closing", file=sys.stderr)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        Keys(robot)  # a bad --name fails here, before any drive is touched
        recordings = None
        if not args.no_record:
            from vsgate.recording.writer import RecordingStore

            recordings = RecordingStore(args.record_dir, args.keep)
        motion = open_drive_side(profile, args.can, sim_drives=args.sim_drives, sim_model=args.sim_model,
                                 recordings=recordings, enable=args.enable_at_start)
        try:
            gateway = Gateway(config, profile, motion,
                              GatewayOptions(robot=robot, plan_processes=args.plan_processes,
                                             plan_store=args.plan_store, cpu_split=not args.no_cpu_split))
        except BaseException:
            motion.close()
            raise
        try:
            gateway.start()
            drives = "drives enabled (--enable-at-start)" if args.enable_at_start else \
                f"{NOT_ENABLED} (vsgate client --name {robot} enable)"
            print(f"vsgate serve: {robot} ready on vsgate/{robot}/* (CAN {args.can}"
                  f"{', simulated drives' if args.sim_drives else ''}); {drives}", flush=True)
            while not stop.wait(0.5):
                pass
        finally:
            gateway.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("vsgate serve: stopped", flush=True)
    return 0
