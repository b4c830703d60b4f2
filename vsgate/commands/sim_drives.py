"""``vsgate sim-drives``: run a profile's simulated CiA 402 drives until SIGINT/SIGTERM.

    vsgate sim-drives --profile ur10 --can remote:ws://127.0.0.1:54701
    vsgate sim-drives --profile ur10 --serve-bus 54701      # also serves that bus on 127.0.0.1
    vsgate sim-drives --profile ur10 --can virtual:arm --initial 0,-1.9,1.9,-1.57,-1.57,0

Prints one line ``vsgate sim-drives: ready ...`` on stdout once every drive
has sent its boot-up message. A ``virtual:`` bus is only visible inside this
process, so to reach the drives from another process use ``remote:`` (and
``--serve-bus`` if no python-can-remote server runs yet).
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from vsgate.errors import DriveError, RequestError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", required=True, help="profile name (e.g. ur10) or path to its YAML")
    parser.add_argument("--can", metavar="INTERFACE:CHANNEL",
                        help="CAN bus: virtual:NAME, remote:ws://127.0.0.1:PORT or socketcan:can0 "
                             "(default: the profile's bus; with --serve-bus: the served bus)")
    parser.add_argument("--initial", metavar="Q1,...,QN",
                        help="initial joint positions in rad, comma separated (default: the profile's home)")
    parser.add_argument("--serve-bus", type=int, metavar="PORT",
                        help="start a python-can-remote server on 127.0.0.1:PORT (child process, virtual backend) "
                             "and put the drives on it")
    parser.add_argument("--serve-channel", default="vsgate", metavar="NAME",
                        help="virtual channel the --serve-bus server serves (default: vsgate)")
    parser.add_argument("--heartbeat-ms", type=int, metavar="MS",
                        help="preset producer heartbeat 0x1017 (ms) before the master writes it (default: EDS, 0)")
    parser.add_argument("--tick", type=float, default=0.002, metavar="S",
                        help="period of the heartbeat/timer thread in s (default 0.002: the resolution of the drives' "
                             "own supervision windows, SYNC, RPDO deadline, heartbeat)")
    parser.add_argument("--model", choices=("twin", "kinematic"), default="twin",
                        help="axis model: twin = the profile's rigid-body arm behind CSP servo cascades "
                             "(default), kinematic = a 25 Hz tracking loop per axis (fast)")
    parser.add_argument("--payload", type=float, default=0.0, metavar="KG",
                        help="twin: point payload at the tool frame origin in kg (default 0)")
    parser.add_argument("--payload-known", action="store_true",
                        help="twin: the drives' torque feed-forward model includes the payload (as when the plans "
                             "had it too); default: an unknown load the loops must reject")
    parser.add_argument("--no-feed-forward", action="store_true",
                        help="twin: drives without velocity and torque feed-forward (a pure cascade)")
    parser.add_argument("--motor-torque-scale", type=float, default=1.0, metavar="F",
                        help="twin: motor torque limits as a fraction of the profile's (default 1)")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="log drive events at INFO level (default: warnings: faults, EMCY causes, lost heartbeats)")


#: how often a lost bus is tried again (s)
RECONNECT_PERIOD = 1.0


def _ride_out_bus_loss(arm, config, server, stop: threading.Event) -> None:
    """The bus failed: the drives run on as powered drives with the cable pulled (their own
    supervision stops them without SYNC/heartbeat) while the bus is re-opened every
    :data:`RECONNECT_PERIOD` s (our own ``--serve-bus`` server restarted if it died); then the
    drives go on the new bus and send their boot-up. One line when lost, one when back."""
    from drivers.bus import format_can_spec, open_bus

    spec = format_can_spec(config)
    error = arm.bus_error
    print(f"vsgate sim-drives: bus lost: {spec}: {type(error).__name__}: {error}; "
          f"reconnecting every {RECONNECT_PERIOD:g} s", flush=True)
    while not stop.wait(RECONNECT_PERIOD):
        try:
            if server is not None and server.process is not None and server.process.poll() is not None:
                server.process = None  # our server died: start it again on the same port
                server.start()
            bus = open_bus(config)
        except DriveError:
            continue
        arm.reconnect(bus)
        print(f"vsgate sim-drives: bus back: {spec}", flush=True)
        return


def _log_realtime(what: str, note: str) -> None:
    """What the OS granted: a warning when it refused SCHED_FIFO (the documented fallback: normal
    scheduling, the drives may then fall behind on a busy host and say so), else INFO."""
    log = logging.getLogger("vsgate.sim_drives")
    (log.warning if "refused" in note else log.info)("%s: %s", what, note)


def _log_lag(report) -> None:
    """The drives' lag over the run (drivers.sim.lag.LagReport): a warning when they fell behind."""
    log = logging.getLogger("vsgate.sim_drives")
    (log.warning if report.late_syncs else log.info)(
        "lag over the run: peak %.1f ms, %d SYNCs processed more than a period late, %d stale SYNCs dropped "
        "(every drive counted, of %d), tick thread late by up to %.1f ms", 1e3 * report.peak_lag, report.late_syncs,
        report.stale_syncs_dropped, report.syncs, 1e3 * report.peak_tick_lag)


def _raise_the_rest() -> None:
    """The process's other threads (python-can's and the bus client's) above normal processes, and a short GIL
    switch interval, as the gateway does (vsgate.gateway.priority): a thread at normal scheduling preempted
    while it held the GIL kept the drives' notifier from a SYNC for a time slice of whatever else ran."""
    from vsgate.gateway.priority import ProcessPriority

    prio = ProcessPriority(exclude=frozenset({threading.get_native_id()}), what="the other threads")
    if prio.granted:
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL))
    _log_realtime("sim-drives", prio.note)


#: s, the GIL switch interval of a real-time sim-drives process (5 % of a 4 ms period, as the servo loop's)
SWITCH_INTERVAL = 0.0002


def run(args: argparse.Namespace) -> int:
    from drivers.bus import RemoteBusServer, format_can_spec, open_bus, parse_can_spec
    from drivers.realtime import BUS_SERVER_PRIORITY, process_realtime
    from drivers.sim.arm import SimArm
    from vsgate.profile import load_profile, parse_joint_positions

    profile = load_profile(args.profile)
    initial = parse_joint_positions(args.initial, profile.dof, "--initial") if args.initial is not None else None
    if args.tick is None or not 0 < args.tick <= 0.05:
        raise RequestError(f"--tick: {args.tick} must be in (0, 0.05] s")
    if args.heartbeat_ms is not None and not 0 <= args.heartbeat_ms <= 0xFFFF:
        raise RequestError(f"--heartbeat-ms: {args.heartbeat_ms} must be in [0, 65535]")

    twin = None
    if args.model == "twin":
        from drivers.sim.twin import Payload, TwinOptions
        twin = TwinOptions(payload=Payload(args.payload) if args.payload else None, payload_known=args.payload_known,
                           motor_torque_scale=args.motor_torque_scale, feed_forward=not args.no_feed_forward)
    elif args.payload or args.motor_torque_scale != 1.0 or args.payload_known or args.no_feed_forward:
        raise RequestError("--payload, --payload-known, --no-feed-forward and --motor-torque-scale need --model twin")
    server = None
    if args.serve_bus is not None:
        if not 1 <= args.serve_bus <= 65535:
            raise RequestError(f"--serve-bus: port {args.serve_bus} must be in [1, 65535]")
        server = RemoteBusServer(channel=args.serve_channel, port=args.serve_bus)
        if args.can is not None and parse_can_spec(args.can) != parse_can_spec(server.spec):
            raise RequestError(f"--can {args.can} contradicts --serve-bus {args.serve_bus} (drives go on {server.spec})")
        config = parse_can_spec(server.spec)
    else:
        config = parse_can_spec(args.can) if args.can is not None else profile.bus

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s vsgate sim-drives: %(levelname)s %(name)s: %(message)s")
    if config.interface == "virtual":
        print(f"vsgate sim-drives: note: virtual:{config.channel} is visible only inside this process; "
              f"use remote: (or --serve-bus) to reach the drives from another process", file=sys.stderr)
    stop = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    arm = None
    try:
        if server is not None:
            server.start()
            _log_realtime("bus server", process_realtime(server.process.pid, BUS_SERVER_PRIORITY))
        arm = SimArm(profile, open_bus(config), initial_positions=initial, producer_heartbeat_ms=args.heartbeat_ms,
                     sync_loss_window=profile.streaming.feedback_timeout,  # this host stalls; see session.py
                     model=args.model, twin=twin)
        arm.start()
        arm.start_realtime(args.tick)
        _log_realtime("drives' tick and notifier threads", arm.realtime_note)
        _raise_the_rest()
        nodes = ",".join(str(d.node_id) for d in arm.drives)
        print(f"vsgate sim-drives: ready: {profile.name} drives {nodes} on {format_can_spec(config)}", flush=True)
        while not stop.wait(0.2):
            if arm.bus_error is not None:
                _ride_out_bus_loss(arm, config, server, stop)
        print("vsgate sim-drives: stopping", flush=True)
    finally:
        if arm is not None:
            _log_lag(arm.lag_report())
            arm.close()
        if server is not None:
            server.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
