"""`vsgate demo`: a gateway with simulated drives on a virtual CAN bus and a client, all on loopback.

The client plans and executes the velocity-sinking paper's line and circle on ``paper-arm`` (default), or
two joint paths on ``ur10``, printing each plan's summary, a progress bar while it runs, and the result
(duration, peak following error, cycles, overruns). The first motion starts with a time-optimal
approach move from where the simulated arm stands to the path's start.
"""
from __future__ import annotations

import argparse
import json
import secrets
import sys

import numpy as np

#: the paper's Cartesian paths on paper-arm (base frame, m; see profiles/paper-arm.yaml)
PAPER_PATHS = {
    "line": {"kind": "line", "start": [1.4507, 0.2558, 0.4899], "end": [-0.3334, -0.9160, -0.1551]},
    "circle": {"kind": "circle", "center": [0.80, 0.10, 0.36], "radius": 0.08, "normal": [0.0, 0.0, 1.0]},
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default="paper-arm", help="paper-arm (line + circle) or ur10 (joint paths)")
    parser.add_argument("--grid", type=int, default=1000, help="planner grid points")
    parser.add_argument("--port", type=int, default=0, help="Zenoh port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--record-dir", metavar="DIR",
                        help="record the executions here (default $VSGATE_RECORDINGS or ./recordings)")
    parser.add_argument("--no-record", action="store_true", help="do not record the executions")
    parser.add_argument("--sim-model", choices=("twin", "kinematic"), default="twin",
                        help="simulated drives: the physical twin (default) or the fast kinematic model")


def demo_requests(profile, grid: int) -> list[tuple[str, dict]]:
    """(label, plan request) pairs for ``profile``."""
    if profile.name == "paper-arm":
        return [(name, {"profile": profile.name, "path": path, "grid": grid}) for name, path in PAPER_PATHS.items()]
    home = np.asarray(profile.home, dtype=float)
    lo, hi = profile.position_limits[:, 0] + 0.1, profile.position_limits[:, 1] - 0.1
    a = np.clip(home + np.array([0.8, -0.3, 0.4, -0.5, 0.6, 0.9])[: profile.dof], lo, hi)
    b = np.clip(home + np.array([-0.6, 0.2, -0.3, 0.4, -0.5, -0.8])[: profile.dof], lo, hi)
    return [("joint path home -> A -> B", {"profile": profile.name, "grid": grid,
                                          "path": {"kind": "joint", "waypoints": [home.tolist(), a.tolist(),
                                                                                   b.tolist()]}}),
            ("joint path B -> home", {"profile": profile.name, "grid": grid,
                                      "path": {"kind": "joint", "waypoints": [b.tolist(), home.tolist()]}})]


def run(args: argparse.Namespace) -> int:
    from vsgate.gateway.client import Client
    from vsgate.gateway.config import ZenohSettings, build_config, free_port, loopback_endpoint
    from vsgate.gateway.loop_motion import open_drive_side
    from vsgate.commands.progress import ProgressDisplay, format_result
    from vsgate.gateway.service import Gateway, GatewayOptions
    from vsgate.profile import load_profile

    profile = load_profile(args.profile)
    endpoint = loopback_endpoint(args.port or free_port())
    bus = f"virtual:vsgate-demo-{secrets.token_hex(4)}"
    print(f"vsgate demo: {profile.name}, simulated drives on {bus}, gateway on {endpoint}", flush=True)
    recordings = None
    if not args.no_record:
        from vsgate.recording.writer import RecordingStore

        recordings = RecordingStore(args.record_dir)
    motion = open_drive_side(profile, bus, sim_drives=True, sim_model=args.sim_model, recordings=recordings)
    config = build_config(ZenohSettings(listen=(endpoint,), loopback_only=True))
    ok = True
    with Gateway(config, profile, motion, GatewayOptions(robot=profile.name)) as gateway, \
            Client(profile.name, connect=[endpoint], timeout=120) as client:
        client.wait_alive()
        for label, request in demo_requests(profile, args.grid):
            print(f"\n== {label}")
            plan = client.plan(request)
            print("plan", plan["plan_id"], json.dumps(plan["summary"], indent=2))
            bar = ProgressDisplay(sys.stdout)
            try:
                event = client.execute_and_wait(plan_id=plan["plan_id"], approach=True, on_progress=bar.on_state)
            except BaseException:
                bar.finish()
                raise
            bar.finish(completed=event.get("event") == "finished", duration=event.get("duration"))
            approach = event["accepted"].get("approach")
            if approach:
                print(f"approach move first: {approach['duration']:.3f} s over {approach['distance']:.3f} rad")
            print(format_result(event))
            ok = ok and event.get("event") == "finished"
        state = gateway.state_message()
        print("\nfinal joint positions (rad):", [round(x, 4) for x in (state["q"] or [])])
    return 0 if ok else 1
