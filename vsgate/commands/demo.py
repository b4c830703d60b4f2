"""`vsgate demo`: a gateway with simulated drives on a virtual CAN bus and a client, all on loopback.

The simulated drives run in a process of their own (``vsgate sim-drives`` on a loopback python-can-remote bus
server, :mod:`vsgate.commands.demo_sim`; ``--sim-in-process`` keeps them in this one); a motion executed while
they fell behind real time is marked so. The client plans and executes one robot program over Zenoh: on ``paper-arm`` (default) the
velocity-sinking paper's line followed by its circle (a linear move back to the circle's start, blended
into the circle), on ``ur10`` a blended pick-and-place (the program of ``examples/ur10-pick-place.json``),
on any other profile joint moves between three configurations with blended corners. For each program it
prints the plan's summary, every move's duration and how it ends, where each blend starts and ends (s and
t), a progress bar while the simulated arm moves, and the result (duration, peak following error, cycles,
overruns); it writes two PNGs into ``--figures`` (the tool path in 3-D with the blends marked, and ṡ(s)
with the move boundaries) and prints their paths. The gateway starts with its drives configured but not
enabled (as ``vsgate serve`` does); the client sends ``enable`` before the first execute, as a client would.
Execution starts with a time-optimal approach move from where the simulated arm stands to the program's start.
"""
from __future__ import annotations

import argparse
import secrets
import sys

import numpy as np

from vsgate.commands.output.plan_text import program_lines  # noqa: F401 - the demo's move table (tests use it here)

#: the paper's Cartesian paths on paper-arm (base frame, m; see profiles/paper-arm.yaml)
PAPER_PATHS = {
    "line": {"kind": "line", "start": [1.4507, 0.2558, 0.4899], "end": [-0.3334, -0.9160, -0.1551]},
    "circle": {"kind": "circle", "center": [0.80, 0.10, 0.36], "radius": 0.08, "normal": [0.0, 0.0, 1.0]},
}
#: subdirectory of the default recordings directory the demo records into
DEMO_RECORDINGS = "demo"
#: blend radius (m) of the paper-arm program's corner between the return move and the circle
PAPER_BLEND = 0.05
#: ur10 pick and place (tool point, m, base frame; start rad): approach, pick, lift, transfer over an
#: arc, place with a tool turn, retreat; the three transfer corners blended at 5 cm
PICK_AND_PLACE = {
    "kind": "program",
    "start": [0.0, -1.9, 1.9, -1.5708, -1.5708, 0.0],
    "moves": [
        {"kind": "linear", "target": [-0.4901, -0.1639, 0.4142], "limits": {"velocity_scale": 0.5}},
        {"kind": "linear", "target": [-0.4901, -0.1639, 0.6142], "blend": 0.05},
        {"kind": "linear", "target": [-0.7901, -0.1639, 0.6142], "blend": 0.05},
        {"kind": "circular", "via": [-0.9401, -0.0139, 0.6142], "end": [-0.7901, 0.1361, 0.6142], "blend": 0.05},
        {"kind": "linear", "target": [-0.7901, 0.1361, 0.4142], "orientation": [1.0, 0.0, 0.0, 0.0],
         "limits": {"velocity_scale": 0.5}},
        {"kind": "linear", "target": [-0.7901, 0.1361, 0.6142]},
    ],
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default="paper-arm",
                        help="paper-arm (the paper's line then circle) or ur10 (pick and place)")
    parser.add_argument("--grid", type=int, default=1000, help="planner grid segments per move")
    parser.add_argument("--port", type=int, default=0, help="Zenoh port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--record-dir", metavar="DIR",
                        help="record the executions here (default $VSGATE_RECORDINGS/demo or ./recordings/demo: "
                             "kept apart from the gateway's, with their own retention)")
    parser.add_argument("--no-record", action="store_true", help="do not record the executions")
    parser.add_argument("--sim-model", choices=("twin", "kinematic"), default="twin",
                        help="simulated drives: the physical twin (default) or the fast kinematic model")
    parser.add_argument("--figures", metavar="DIR", default="demo-figures",
                        help="write each program's tool-path and ṡ(s) PNGs here (default ./demo-figures)")
    parser.add_argument("--no-figures", action="store_true", help="do not write figures")
    parser.add_argument("--sim-in-process", action="store_true",
                        help="run the simulated drives in this process on a virtual bus (default: vsgate sim-drives in "
                             "a process of its own on a loopback bus server, as a real cell has its drives apart)")
    parser.add_argument("--no-cpu-split", action="store_true",
                        help="do not pin this process to one CPU and the express planner to the others "
                             "(as vsgate serve; see vsgate.gateway.cpus)")


def paper_program(profile) -> dict:
    """The paper's line, then a linear move back to the start of the paper's circle (blended into it), then
    the full circle; starting at rest at the line's start (IK from ``home`` with the profile's tool
    orientation)."""
    import pinocchio as pin

    from vsgate.planner.geometry.ik import ToolKinematics

    line, circle = PAPER_PATHS["line"], PAPER_PATHS["circle"]
    x, y, z, w = (float(v) for v in profile.tool_orientation)
    target = pin.SE3(pin.Quaternion(w, x, y, z).toRotationMatrix(), np.asarray(line["start"], float))
    start = ToolKinematics(profile.model, profile.tool_frame).solve(target, np.asarray(profile.home, float))
    if not start.converged:
        raise RuntimeError(f"IK of the paper's line start failed on {profile.name} "
                           f"(position error {start.position_error:.3g} m)")
    circle_start = (np.asarray(circle["center"]) + [circle["radius"], 0.0, 0.0]).tolist()  # start angle 0
    return {"kind": "program", "start": start.q.tolist(), "moves": [
        {"kind": "linear", "target": line["end"]},
        {"kind": "linear", "target": circle_start, "blend": PAPER_BLEND},
        {"kind": "circular", "center": circle["center"], "normal": circle["normal"], "sweep": 2 * np.pi}]}


def joint_program(profile) -> dict:
    """Joint moves home → A → B → home (A, B offsets from home inside the joint limits), corners blended."""
    home = np.asarray(profile.home, dtype=float)
    lo, hi = profile.position_limits[:, 0] + 0.1, profile.position_limits[:, 1] - 0.1
    a = np.clip(home + np.array([0.8, -0.3, 0.4, -0.5, 0.6, 0.9])[: profile.dof], lo, hi)
    b = np.clip(home + np.array([-0.6, 0.2, -0.3, 0.4, -0.5, -0.8])[: profile.dof], lo, hi)
    return {"kind": "program", "start": home.tolist(), "moves": [
        {"kind": "joint", "target": a.tolist(), "blend": 0.2}, {"kind": "joint", "target": b.tolist(), "blend": 0.2},
        {"kind": "joint", "target": home.tolist()}]}


def demo_requests(profile, grid: int) -> list[tuple[str, dict]]:
    """(label, plan request) pairs for ``profile``: one program each."""
    if profile.name == "paper-arm":
        label, path = "paper-arm line then circle", paper_program(profile)
    elif profile.name == "ur10":
        label, path = "ur10 pick and place", PICK_AND_PLACE
    else:
        label, path = f"{profile.name} joint moves", joint_program(profile)
    return [(label, {"profile": profile.name, "grid": grid, "label": label, "path": path})]


def show_plan(plan: dict) -> None:
    """The plan's summary as text: duration, compute, peaks, the moves and blends as a table."""
    from vsgate.commands.output.plan_text import reply_lines

    print("\n".join(reply_lines(plan)))


def write_program_figures(plan: dict, request: dict, profile, label: str, directory: str) -> None:
    from vsgate.commands.output.program_figures import figure_data, stem_of, write_figures

    data = figure_data(plan, request, profile, label=label)
    for path in write_figures(data, directory, stem_of(label)):
        print(f"figure: {path.resolve()}")


def execute(client, plan: dict) -> bool:
    """Execute ``plan`` (approach move first), with a progress bar; print the result; True if it finished."""
    from vsgate.commands.output.progress import ProgressDisplay, format_result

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
    return event.get("event") == "finished"


def enable(client) -> None:
    """Send ``enable`` through the gateway (its drives start configured, not enabled) and say how it went."""
    state = client.next_state(5.0)
    print(f"drives: {state.get('status_message') or state.get('status')}", flush=True)
    reply = client.enable()
    states = sorted({d["state"] for d in reply.get("drives", [])})
    print(f"enable: {'drives enabled' if reply.get('enabled') else 'NOT enabled'} ({', '.join(states)})", flush=True)


def demo_recordings(args: argparse.Namespace):
    """The demo's RecordingStore (None with ``--no-record``): ``--record-dir``, else ``recordings/demo/`` (a store
    of its own: a gateway's retention in ``recordings/`` does not delete the demo's recordings)."""
    if args.no_record:
        return None
    from vsgate.recording.writer import RecordingStore

    return RecordingStore(args.record_dir, source=DEMO_RECORDINGS)


def lag_note(sim, mark: int) -> str | None:
    """A line saying the simulated drives fell behind real time since ``mark`` (None if they did not)."""
    lagged = [] if sim is None else sim.lag_since(mark)
    if not lagged:
        return None
    return (f"NOTE: the simulated drives fell behind real time during this motion ({len(lagged)} warnings; "
            f"last: {lagged[-1].split('not real time: ', 1)[-1]})")


def run(args: argparse.Namespace) -> int:
    from contextlib import ExitStack

    from vsgate.commands.demo_sim import SimDrivesProcess
    from vsgate.commands.output.log_format import configure
    from vsgate.gateway.client import Client
    from vsgate.gateway.config import ZenohSettings, build_config, free_port, loopback_endpoint
    from vsgate.gateway.motion_control.loop_motion import open_drive_side
    from vsgate.gateway.service import Gateway, GatewayOptions
    from vsgate.profile import load_profile

    configure("vsgate demo")
    profile = load_profile(args.profile)
    endpoint = loopback_endpoint(args.port or free_port())
    recordings = demo_recordings(args)
    requests = demo_requests(profile, args.grid)
    config = build_config(ZenohSettings(listen=(endpoint,), loopback_only=True))
    ok = True
    options = GatewayOptions(robot=profile.name, cpu_split=not args.no_cpu_split)
    with ExitStack() as stack:  # the drives' process (if any) outlives the gateway, as a cell's drives do
        sim = None
        if args.sim_in_process:
            bus = f"virtual:vsgate-demo-{secrets.token_hex(4)}"
        else:
            sim = stack.enter_context(SimDrivesProcess(args.profile, args.sim_model,
                                                       f"vsgate-demo-{secrets.token_hex(4)}"))
            bus = sim.spec
        where = "in this process" if sim is None else f"in a process of their own (pid {sim.process.pid})"
        print(f"vsgate demo: {profile.name}, simulated drives {where} on {bus}, gateway on {endpoint}", flush=True)
        motion = open_drive_side(profile, bus, sim_drives=sim is None, sim_model=args.sim_model, recordings=recordings)
        with Gateway(config, profile, motion, options) as gateway, \
                Client(profile.name, connect=[endpoint], timeout=120) as client:
            client.wait_alive()
            enable(client)
            for label, request in requests:
                print(f"\n== {label}")
                plan = client.plan(request, return_samples=True)
                show_plan(plan)
                if not args.no_figures:
                    write_program_figures(plan, request, profile, label, args.figures)
                mark = 0 if sim is None else sim.mark()
                ok = execute(client, plan) and ok
                note = lag_note(sim, mark)
                if note:
                    print(note, flush=True)
            state = gateway.state_message()
            print("\nfinal joint positions (rad):", [round(x, 4) for x in (state["q"] or [])])
    return 0 if ok else 1
