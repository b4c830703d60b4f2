"""Robot-program benchmark (issue 10, planner half): blends against exact stops, and planning cost.

1. **Pick and place** (``examples/ur10-pick-place.json``, 6 moves on ur10: approach, pick, lift,
   transfer over an arc, place with a tool turn, retreat; three corners blended at 5 cm): cycle time of
   the blended program against the same moves with every blend removed (exact stops), as a ratio; the
   peak sampled utilization of each (every servo sample, every limit, per-move scales; target ≤ 1.001);
   and for every blend the farthest servo sample of the tool path from its corner, over the radius
   (target ≤ 1).
2. **20-move program** at N = ``--grid`` (1000) segments per move: linear moves around a rectangle
   with joint moves between stations, every corner an exact stop, planned as one program; against the
   same 20 moves planned one by one (each as a one-move program from where it starts). Compute time =
   wall clock of ``vsgate.plan`` (parsing, IK, rows, VS, servo samples), the minimum over ``--repeats``
   runs; the durations must agree (exact stops make the program the moves end to end). The blended
   variant of the same program (2 cm blends at the corners between linear moves) is timed too: its
   sinking iterations (≈ 1300 at N = 1000, the same for 20, 40 or 80 moves) make its VS stage the
   largest; the cost stays linear in the program's length.

Numbers are printed, never asserted on time (this machine stalls).

    .venv/bin/python tools/bench_program.py [--grid 1000] [--repeats 3] [--quick] [--json out.json]
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path as FsPath

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repo importable
    sys.path.insert(0, str(FsPath(__file__).resolve().parent.parent))

import vsgate  # noqa: E402
from vsgate.planner.ik import ToolKinematics  # noqa: E402

ROOT = FsPath(__file__).resolve().parent.parent
HOME = [0.0, -1.9, 1.9, -1.5708, -1.5708, 0.0]


def without_blends(request: dict) -> dict:
    out = copy.deepcopy(request)
    for m in out["path"]["moves"]:
        m.pop("blend", None)
    return out


def blend_excursions(plan) -> list[float]:
    """Per blend: max distance of the servo samples' tool point from the corner / the radius."""
    kin = ToolKinematics(plan.profile.model, plan.profile.tool_frame)
    smp = plan.sample()
    out = []
    for b in plan.report["program"]["blends"]:
        # the corner: where the move would end without the blend = the end of its own path
        piece = next(p for p in plan.path.pieces if p.kind == "move" and p.move == b["after_move"])
        base = piece.path.base
        corner = base.curve.points([base.length])[0][0]
        inside = (smp.s >= b["s_start"]) & (smp.s <= b["s_end"])
        d = max(np.linalg.norm(kin.pose(q).translation - corner) for q in smp.q[inside])
        out.append(float(d / b["radius"]))
    return out


def pick_and_place(grid: int | None) -> dict:
    request = json.loads((ROOT / "examples" / "ur10-pick-place.json").read_text())
    if grid:
        request["grid"] = grid
    blended, stopped = vsgate.plan(request), vsgate.plan(without_blends(request))
    return {"grid": request["grid"], "blended_cycle": blended.duration, "stopped_cycle": stopped.duration,
            "ratio": blended.duration / stopped.duration,
            "peak_blended": blended.report["peak"], "peak_stopped": stopped.report["peak"],
            "blend_excursion": blend_excursions(blended),
            "moves": [(m["kind"], m["duration"], m["end"]) for m in blended.report["program"]["moves"]],
            "blends": [(b["after_move"], b["t_start"], b["t_end"]) for b in blended.report["program"]["blends"]]}


def twenty_moves(kin, blend: bool) -> dict:
    """Four stations, at each a rectangle of 4 linear moves, a joint move to the next station: 20 moves."""
    moves, q = [], np.array(HOME)
    stations = [HOME, [0.4, -1.9, 1.9, -1.5708, -1.5708, 0.4], [0.8, -1.8, 1.8, -1.5708, -1.5708, 0.8],
                [0.4, -1.7, 1.7, -1.5708, -1.5708, 0.2]]
    for k in range(4):
        p0 = kin.pose(np.array(stations[k])).translation
        for d in ([-0.15, 0.0, 0.0], [-0.15, 0.1, 0.0], [0.0, 0.1, -0.05], [0.0, 0.0, 0.0]):
            moves.append({"kind": "linear", "target": (p0 + d).tolist(), **({"blend": 0.02} if blend else {})})
        nxt = stations[(k + 1) % 4]
        moves.append({"kind": "joint", "target": nxt})
    if blend:  # joint-to-joint corners do not occur here; the last linear move before a joint move stops
        for i, m in enumerate(moves[:-1]):
            if m["kind"] == "linear" and moves[i + 1]["kind"] == "joint":
                m.pop("blend")
    return {"profile": "ur10", "path": {"kind": "program", "start": list(q), "moves": moves}}


def timed_plan(request: dict, repeats: int):
    best, plan = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        plan = vsgate.plan(request)
        best = min(best, time.perf_counter() - t)
    return plan, best


def one_by_one(program: dict, plan, grid: int, repeats: int) -> tuple[float, float]:
    """(sum of compute times, sum of durations) of the program's moves planned alone, each from its start."""
    moves = program["path"]["moves"]
    starts = [program["path"]["start"]]
    spans = plan.report["program"]["moves"]
    for span in spans[:-1]:  # exact stops: each move starts where the program is at rest
        starts.append(plan.path(np.array([span["s_end"]]))[0].tolist())
    total_t, total_d = 0.0, 0.0
    for m, q0 in zip(moves, starts):
        req = {"profile": "ur10", "grid": grid, "path": {"kind": "program", "start": q0, "moves": [m]}}
        p, t = timed_plan(req, repeats)
        total_t += t
        total_d += p.report["grid_duration"]
    return total_t, total_d


def planning_cost(grid: int, repeats: int) -> dict:
    prof = vsgate.load_profile("ur10")
    kin = ToolKinematics(prof.model, prof.tool_frame)
    vsgate.plan({"profile": "ur10", "path": {"kind": "joint", "waypoints": [HOME, HOME[:5] + [0.5]]}})  # warm up
    program = {**twenty_moves(kin, blend=False), "grid": grid}
    plan, t_program = timed_plan(program, repeats)
    t_single, d_single = one_by_one(program, plan, grid, repeats)
    blended = {**twenty_moves(kin, blend=True), "grid": grid}
    bplan, t_blended = timed_plan(blended, repeats)
    return {"grid_per_move": grid, "moves": len(program["path"]["moves"]), "grid_points": len(plan.grid.s),
            "compute_program": t_program, "compute_one_by_one": t_single, "compute_ratio": t_program / t_single,
            "duration_program": plan.report["grid_duration"], "duration_one_by_one": d_single,
            "stage_times": plan.report["compute_time"], "compute_blended": t_blended,
            "duration_blended": bplan.report["grid_duration"], "peak_program": plan.report["peak"],
            "peak_blended": bplan.report["peak"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=1000, help="grid segments per move for the 20-move program")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="small grids, one repeat (a smoke run)")
    ap.add_argument("--json", help="write the numbers to this file")
    args = ap.parse_args(argv)
    grid, repeats = (50, 1) if args.quick else (args.grid, args.repeats)
    pp = pick_and_place(100 if args.quick else None)
    print(f"pick and place (ur10, 6 moves, grid {pp['grid']} per move)")
    for k, (kind, dur, end) in enumerate(pp["moves"]):
        print(f"  move {k} {kind:9s} {dur:7.4f} s  ends: {end}")
    for after, t0, t1 in pp["blends"]:
        print(f"  blend after move {after}: t = {t0:.4f} … {t1:.4f} s")
    print(f"  cycle blended {pp['blended_cycle']:.4f} s, exact stops {pp['stopped_cycle']:.4f} s, "
          f"ratio {pp['ratio']:.4f}")
    print(f"  peak sampled utilization: blended {pp['peak_blended']:.6f}, exact stops {pp['peak_stopped']:.6f} "
          f"(target ≤ 1.001)")
    print("  farthest tool point from the corner / radius, per blend: "
          + ", ".join(f"{e:.4f}" for e in pp["blend_excursion"]) + " (target ≤ 1)")
    pc = planning_cost(grid, repeats)
    print(f"20-move program (ur10, {pc['moves']} moves, N = {pc['grid_per_move']} per move, "
          f"{pc['grid_points']} grid points), best of {repeats}")
    print(f"  compute: one program {pc['compute_program'] * 1e3:.1f} ms, the moves one by one "
          f"{pc['compute_one_by_one'] * 1e3:.1f} ms (sum), ratio {pc['compute_ratio']:.3f}")
    st = pc["stage_times"]
    print("  program stages: " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in st.items() if k != "total"))
    print(f"  duration: program {pc['duration_program']:.4f} s, moves one by one {pc['duration_one_by_one']:.4f} s "
          f"(exact stops: the same up to the grid)")
    print(f"  blended variant: compute {pc['compute_blended'] * 1e3:.1f} ms, duration {pc['duration_blended']:.4f} s; "
          f"peaks {pc['peak_program']:.6f} / {pc['peak_blended']:.6f}")
    if args.json:
        FsPath(args.json).write_text(json.dumps({"pick_and_place": pp, "planning": pc}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
