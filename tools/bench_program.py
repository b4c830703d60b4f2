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
   rounds, the program and its moves interleaved in each round; printed per stage too, with the CPU time
   of the process, and the ratio program / moves (issue 20 target ≤ 1.1); the durations must agree (exact stops make the program the moves end to end). The blended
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
from vsgate.planner.geometry.ik import ToolKinematics  # noqa: E402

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


def move_requests(program: dict, plan, grid: int) -> list[dict]:
    """The program's moves as one-move programs, each from where the program is at rest before it."""
    starts = [program["path"]["start"]]
    for span in plan.report["program"]["moves"][:-1]:  # exact stops: each move starts where the program rests
        starts.append(plan.path(np.array([span["s_end"]]))[0].tolist())
    return [{"profile": "ur10", "grid": grid, "path": {"kind": "program", "start": q0, "moves": [m]}}
            for m, q0 in zip(program["path"]["moves"], starts)]


def _stages(plan, wall: float) -> dict:
    return {**plan.report["compute_time"], "wall": wall}


def whole_run(program: dict):
    """The program's VS as one run over all its rows (``ProgramProblem.segmented = False``, as before issue 20)."""
    from vsgate.planner.planning import cached_profile, solve_problem
    from vsgate.planner.programs.program_problem import program_problem
    from vsgate.planner.spec.request import parse_request

    t0 = time.perf_counter()
    profile = cached_profile(program["profile"])
    req = parse_request(program, profile)
    problem = program_problem(req, profile)
    problem.segmented = False
    return solve_problem(problem, req, t0=t0)


def program_against_moves(program: dict, grid: int, repeats: int) -> dict:
    """The program (stretch by stretch between its stops, and as one run), and its moves one by one,
    interleaved round by round (a stall of this shared machine hits all alike); per stage (and wall clock,
    CPU time) the minimum over the rounds, the moves' summed."""
    plan = vsgate.plan(program)
    singles = move_requests(program, plan, grid)
    jobs = [lambda: vsgate.plan(program), lambda: whole_run(program)] + [lambda r=r: vsgate.plan(r) for r in singles]
    best: list[dict] = [{} for _ in jobs]
    durations = [0.0] * len(jobs)
    for _ in range(repeats):
        for k, job in enumerate(jobs):
            t, c = time.perf_counter(), time.process_time()
            p = job()
            st = {**_stages(p, time.perf_counter() - t), "cpu": time.process_time() - c}
            for name, v in st.items():
                best[k][name] = min(best[k].get(name, float("inf")), v)
            durations[k] = p.report["grid_duration"]
            plan = p if k == 0 else plan
    summed = {name: sum(b[name] for b in best[2:]) for name in best[0]}
    return {"plan": plan, "program": best[0], "whole": best[1], "moves": summed, "duration_moves": sum(durations[2:]),
            "duration_whole": durations[1]}


def planning_cost(grid: int, repeats: int) -> dict:
    prof = vsgate.load_profile("ur10")
    kin = ToolKinematics(prof.model, prof.tool_frame)
    vsgate.plan({"profile": "ur10", "path": {"kind": "joint", "waypoints": [HOME, HOME[:5] + [0.5]]}})  # warm up
    program = {**twenty_moves(kin, blend=False), "grid": grid}
    cmp = program_against_moves(program, grid, repeats)
    plan = cmp["plan"]
    blended = {**twenty_moves(kin, blend=True), "grid": grid}
    bplan, t_blended = timed_plan(blended, repeats)
    t_program, t_single = cmp["program"]["wall"], cmp["moves"]["wall"]
    return {"grid_per_move": grid, "moves": len(program["path"]["moves"]), "grid_points": len(plan.grid.s),
            "compute_program": t_program, "compute_one_by_one": t_single, "compute_ratio": t_program / t_single,
            "cpu_program": cmp["program"]["cpu"], "cpu_one_by_one": cmp["moves"]["cpu"],
            "cpu_ratio": cmp["program"]["cpu"] / cmp["moves"]["cpu"],
            "cpu_whole": cmp["whole"]["cpu"], "compute_whole": cmp["whole"]["wall"],
            "duration_whole": cmp["duration_whole"], "stage_whole": cmp["whole"],
            "stage_ratio": {k: cmp["program"][k] / cmp["moves"][k] for k in cmp["program"] if cmp["moves"][k] > 0},
            "duration_program": plan.report["grid_duration"], "duration_one_by_one": cmp["duration_moves"],
            "stage_times": plan.report["compute_time"], "stage_program": cmp["program"], "stage_moves": cmp["moves"],
            "compute_blended": t_blended, "duration_blended": bplan.report["grid_duration"],
            "peak_program": plan.report["peak"], "peak_blended": bplan.report["peak"]}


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
    print("  per stage (best of the rounds), program / moves one by one (sum): "
          + ", ".join(f"{k} {pc['stage_program'][k] * 1e3:.1f}/{pc['stage_moves'][k] * 1e3:.1f} ms "
                      f"({pc['stage_ratio'][k]:.2f})" for k in pc["stage_program"] if k in pc["stage_ratio"]))
    print(f"  CPU time (this process, less exposed to the other load on the machine): program "
          f"{pc['cpu_program'] * 1e3:.1f} ms, moves {pc['cpu_one_by_one'] * 1e3:.1f} ms, ratio {pc['cpu_ratio']:.3f}")
    print(f"  as one VS run over the whole program (before): wall {pc['compute_whole'] * 1e3:.1f} ms "
          f"(ratio {pc['compute_whole'] / pc['compute_one_by_one']:.3f}), CPU {pc['cpu_whole'] * 1e3:.1f} ms "
          f"(ratio {pc['cpu_whole'] / pc['cpu_one_by_one']:.3f}), vs stage {pc['stage_whole']['vs'] * 1e3:.1f} ms; "
          f"duration {pc['duration_whole']:.10f} s (stretch by stretch {pc['duration_program']:.10f} s)")
    print(f"  target: compute ratio ≤ 1.1: wall {'met' if pc['compute_ratio'] <= 1.1 else 'NOT met'}, "
          f"CPU {'met' if pc['cpu_ratio'] <= 1.1 else 'NOT met'}")
    print(f"  duration: program {pc['duration_program']:.4f} s, moves one by one {pc['duration_one_by_one']:.4f} s "
          f"(exact stops: the same up to the grid)")
    print(f"  blended variant: compute {pc['compute_blended'] * 1e3:.1f} ms, duration {pc['duration_blended']:.4f} s; "
          f"peaks {pc['peak_program']:.6f} / {pc['peak_blended']:.6f}")
    if args.json:
        FsPath(args.json).write_text(json.dumps({"pick_and_place": pp, "planning": pc}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
