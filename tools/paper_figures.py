"""The velocity-sinking paper's experiment figures (9–13) and Table 2, reproduced with vsgate.

The paper (Section 4) plans the line (1.4507, 0.2558, 0.4899) → (-0.3334, -0.9160, -0.1551) m and a
horizontal circle (centre (0.80, 0.10, 0.36) m, radius 0.08 m) on a six-axis arm with 50 grid points
and compares VS with SQP and GA. Here both paths run on the ``paper-arm`` profile with ``"grid": 50``
(50 segments), with vsgate's exact variant (default method) and its paper variant (ATC scan, step
sinking, collocation), beside TOPP-RA on the same path object with the same limits (see
``tools/bench_planner.py`` for the TOPP-RA setup). Outputs, in ``--out`` (default ``docs/``):

* ``figures/<path>_velocity.png``      (Fig. 9): ṡ(s) with AVC, ATC, MMV, PMV and the final MVC, per variant
* ``figures/<path>_joint_acceleration.png`` (Fig. 10): q̈_j(t) at the 4 ms servo samples against ±limit
* ``figures/<path>_joint_torque.png``  (Fig. 11): τ_j(t) at the servo samples against ±400 N·m
* ``figures/durations.png``            (Fig. 12): time along the path t(s) and total durations
* ``figures/circle_sinking_iterations.png`` (Fig. 13): PMV → MVC, every sinking iteration
* ``paper-comparison.md``: a Table 2 with our CPU times beside the paper's, durations, iterations.

Units: s in m (arc length of the tool point), ṡ in m/s, t in s, q̈ in rad/s², τ in N·m.

    .venv/bin/python tools/paper_figures.py [--grid 50] [--repeats 5] [--out docs]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path as FsPath

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repo importable
    sys.path.insert(0, str(FsPath(__file__).resolve().parents[1]))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from tools.bench_planner import (Built, Case, build_case, machine_description, paper_cases,  # noqa: E402
                                 peak_utilization, sample_trajectory, toppra_constraints, toppra_solve,
                                 toppra_trajectory, vs_compute_time)
from vsgate.errors import VsgateError  # noqa: E402
from vsgate.planner.planning import Plan, Problem, build_path, plan, solve_problem  # noqa: E402
from vsgate.planner.spec.request import parse_request  # noqa: E402
from vsgate.planner.vs.sinking import segment_durations  # noqa: E402

#: the paper's Table 2 (MATLAB, 2.59 GHz industrial PC), CPU time in s
PAPER_TABLE2 = {"line": {"VS": 0.24, "SQP": 0.75, "GA": 1.71}, "circle": {"VS": 0.87, "SQP": 1.32, "GA": 1.85}}
PAPER_POINTS = 50
VARIANTS = ("exact", "paper")
REFERENCE_N = 5000
COLORS = {"exact": "tab:red", "paper": "tab:purple", "toppra": "tab:blue", "reference": "0.4"}
LABELS = {"exact": "VS exact", "paper": "VS paper variant", "toppra": "TOPP-RA"}
#: the paper's figure showing the same quantity for the same path ("" = none)
PAPER_FIGURE = {("line", "velocity"): "paper Fig. 9", ("line", "acc"): "paper Fig. 10",
                ("line", "torque"): "paper Fig. 11", ("circle", "velocity"): "paper Figs. 13–14",
                ("circle", "acc"): "", ("circle", "torque"): "paper Fig. 15"}


@dataclass
class VariantResult:
    """One VS variant on one path: the plan (or the error that refused it), its stages and timings (s)."""

    variant: str
    plan: Plan | None
    error: str = ""
    stages: object = None          # GridProfile of a VelocitySinking run with history (AVC/ATC/MMV/PMV/MVC)
    history_note: str = ""
    profile_time: float = float("nan")   # problem → grid profile, min over repeats
    whole_time: float = float("nan")     # vsgate.plan(request) total, min over repeats


@dataclass
class ToppraResult:
    """TOPP-RA on the same path: grid ṡ, its trajectory, and timings (s)."""

    grid: np.ndarray
    sd: np.ndarray
    traj: object
    duration: float
    profile_time: float
    whole_time: float
    samples: tuple = field(default_factory=tuple)  # (t, q, qd, qdd) at the servo period


@dataclass
class PathResult:
    name: str                     # "line" | "circle"
    case: Case
    built: Built
    variants: dict
    toppra: ToppraResult
    reference_duration: float
    reference_n: int
    reference_profile: tuple = ()   # (s, t(s)) of the reference


# ----------------------------------------------------------------------------------------------
# computing

def request_for(case: Case, grid: int, variant: str) -> dict:
    # friction off to match TOPP-RA (paper-arm models none anyway)
    return dict(case.request, grid=grid, friction=False, method={"variant": variant})


def run_variant(case: Case, built: Built, grid: int, variant: str) -> VariantResult:
    """Plan once (the figures' data) and collect the VS stages; timings are filled in by ``measure_times``."""
    d = request_for(case, grid, variant)
    try:
        p = plan(d)
    except VsgateError as exc:
        return VariantResult(variant, None, error=f"{type(exc).__name__}: {exc}")
    res = VariantResult(variant, p)
    if p.grid.history:
        res.stages, res.history_note = p.grid, "the plan's own sinking history"
    else:
        req = parse_request(d, built.profile)
        stages = Problem(built.profile, built.path, built.constraints, grid).algorithm(req.method).run(
            keep_history=True)
        same = np.allclose(stages.x, p.grid.x, rtol=1e-9, atol=0)
        res.stages = stages
        res.history_note = ("VelocitySinking(...).run(keep_history=True) on the planner's rows; its MVC equals the "
                            "plan's" if same else
                            f"VelocitySinking(...).run(keep_history=True) on the planner's rows, before the plan's "
                            f"{p.report['repair_rounds']} repair round(s): its MVC differs from the plan's by up to "
                            f"{np.max(np.abs(stages.sd - p.grid.sd)):.3g} m/s")
    return res


def run_toppra(built: Built, grid: int) -> ToppraResult:
    """TOPP-RA on the shared path object (the figures' data); timings are filled in by ``measure_times``."""
    instance, gp, sd, _ = toppra_solve(built, grid)
    traj = toppra_trajectory(instance)
    return ToppraResult(gp, sd, traj, float(segment_durations(gp, sd * sd).sum()), float("nan"), float("nan"),
                        sample_trajectory(traj, built.profile.servo_period))


def toppra_whole_once(built: Built, grid: int, cons: list) -> tuple[float, float]:
    """(path + limits → profile, whole) seconds of one TOPP-RA run that also builds the path and samples it."""
    req = parse_request(dict(built.case.request, grid=grid), built.profile)
    t0 = time.perf_counter()
    path = build_path(req, built.profile)
    instance, _, _, elapsed = toppra_solve(Built(built.case, built.profile, path, built.constraints), grid, cons)
    sample_trajectory(toppra_trajectory(instance), built.profile.servo_period)
    return elapsed, time.perf_counter() - t0


def measure_times(case: Case, built: Built, grid: int, variants: dict, tp: ToppraResult, repeats: int) -> None:
    """Minimum times over ``repeats`` rounds; each round runs every method once, so load from other
    processes on the machine hits all of them alike."""
    cons = toppra_constraints(built.profile)
    problems = {v: (Problem(built.profile, built.path, built.constraints, grid),
                    parse_request(request_for(case, grid, v), built.profile)) for v in variants}
    times: dict = {key: [] for key in [*((v, k) for v in variants for k in ("whole", "profile")),
                                       ("toppra", "whole"), ("toppra", "profile")]}
    for _ in range(repeats):
        for v, r in variants.items():
            if r.plan is None:
                continue
            times[(v, "whole")].append(plan(request_for(case, grid, v)).report["compute_time"]["total"])
            times[(v, "profile")].append(vs_compute_time(solve_problem(*problems[v])))
        prof, whole = toppra_whole_once(built, grid, cons)
        times[("toppra", "profile")].append(prof)
        times[("toppra", "whole")].append(whole)
    for v, r in variants.items():
        if r.plan is not None:
            r.whole_time, r.profile_time = min(times[(v, "whole")]), min(times[(v, "profile")])
    tp.whole_time, tp.profile_time = min(times[("toppra", "whole")]), min(times[("toppra", "profile")])


def compute(grid: int, repeats: int, reference_n: int, log=print) -> list[PathResult]:
    out = []
    for case in paper_cases():
        name = case.request["path"]["kind"]
        built = build_case(case)
        variants = {v: run_variant(case, built, grid, v) for v in VARIANTS}
        tp = run_toppra(built, grid)
        measure_times(case, built, grid, variants, tp, repeats)
        _, rg, rsd, _ = toppra_solve(built, reference_n)
        ref_t = _t_of_s(rg, rsd)
        ref = float(ref_t[-1])
        out.append(PathResult(name, case, built, variants, tp, ref, reference_n, (rg, ref_t)))
        for v, r in variants.items():
            log(f"{name:6s} {LABELS[v]:17s} " + (f"duration {r.plan.report['grid_duration']:.4f} s, "
                                                 f"iterations {r.plan.report['iterations']}, "
                                                 f"profile {r.profile_time * 1e3:.2f} ms, whole {r.whole_time * 1e3:.2f} ms"
                                                 if r.plan else f"REFUSED {r.error}"))
        log(f"{name:6s} {'TOPP-RA':17s} duration {tp.duration:.4f} s, profile {tp.profile_time * 1e3:.2f} ms, "
            f"whole {tp.whole_time * 1e3:.2f} ms; reference (TOPP-RA N={reference_n}) {ref:.4f} s")
    return out


# ----------------------------------------------------------------------------------------------
# figures

def _cf(path_name: str, kind: str) -> str:
    fig = PAPER_FIGURE[(path_name, kind)]
    return f"(cf. {fig})" if fig else "(no counterpart in the paper)"


def _finite_top(*curves) -> float:
    vals = np.concatenate([np.asarray(c)[np.isfinite(c)] for c in curves])
    return float(vals.max()) if vals.size else 1.0


def figure_velocity(res: PathResult, path: FsPath) -> None:
    """Fig. 9: ṡ(s) with AVC, ATC, MMV, PMV and MVC, one panel per variant, TOPP-RA overlaid."""
    fig, axes = plt.subplots(1, len(VARIANTS), figsize=(13, 4.8), sharey=True)
    tp = res.toppra
    for ax, v in zip(axes, VARIANTS):
        r = res.variants[v]
        ax.set_title(f"{res.name}: {LABELS[v]}")
        ax.set_xlabel("s (m, tool-point arc length)")
        ax.grid(alpha=0.3)
        if r.stages is None:
            ax.text(0.5, 0.5, f"plan() refused:\n{r.error}", ha="center", va="center", wrap=True,
                    transform=ax.transAxes, fontsize=9, color="tab:red")
            continue
        g = r.stages
        mvc = r.plan.grid
        top = 1.15 * _finite_top(g.mmv, g.pmv, mvc.sd, tp.sd)
        atc_label = "ATC (scan)" if r.plan.request.method.atc == "scan" else "ATC (exact)"
        mmv = np.minimum(g.avc, g.atc)
        off = " (above the plot)"
        ax.plot(g.s, np.minimum(g.avc, 10 * top), color="tab:orange", ls="--", lw=1.2,
                label="AVC (velocity limits)" + (off if np.min(g.avc) > top else ""))
        ax.plot(g.s, np.minimum(g.atc, 10 * top), color="tab:green", ls="--", lw=1.2,
                label=atc_label + (off if np.min(g.atc) > top else ""))
        ax.plot(g.s, mmv, "o", mfc="none", color="k", ms=5, label="MMV = min(AVC, ATC)")
        capped = g.mmv < mmv * (1 - 1e-3)  # visibly lowered
        if capped.any():
            ax.plot(g.s[capped], g.mmv[capped], "x", color="tab:brown", ms=5,
                    label="MMV lowered > 0.1 % by vsgate's caps (decoupled rows)")
        ax.plot(g.s, g.pmv, color="0.5", lw=2.5, alpha=0.6, label="PMV (V1, V2, MMV)")
        ax.plot(mvc.s, mvc.sd, color=COLORS[v], lw=1.8, marker=".", label=f"MVC, {LABELS[v]} "
                f"({r.plan.report['grid_duration']:.4f} s)")
        ax.plot(tp.grid, tp.sd, color=COLORS["toppra"], lw=1.0, ls=":", label=f"TOPP-RA ({tp.duration:.4f} s)")
        ax.set_ylim(0, top)
        ax.legend(fontsize=8, loc="lower center")
    axes[0].set_ylabel("ṡ (m/s)")
    fig.suptitle(f"Path velocity, {res.name}, {len(res.toppra.grid) - 1} grid segments "
                 f"{_cf(res.name, 'velocity')}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _joint_series(res: PathResult, kind: str):
    """Per source: (label, color, t, values (n, dof)) of joint accelerations or torques at servo samples."""
    torque = res.built.constraints[2]
    out = []
    for v in VARIANTS:
        p = res.variants[v].plan
        if p is not None:
            s = p.samples
            out.append((LABELS[v], COLORS[v], s.t, s.qdd if kind == "acc" else s.tau))
    t, q, qd, qdd = res.toppra.samples
    out.append(("TOPP-RA", COLORS["toppra"], t, qdd if kind == "acc" else torque.values(q, qd, qdd)))
    return out


def figure_joints(res: PathResult, kind: str, path: FsPath) -> None:
    """Fig. 10 (kind "acc": q̈_j against ±α_j) and Fig. 11 (kind "torque": τ_j against ±τmax_j)."""
    prof = res.built.profile
    limits = prof.acceleration_limits if kind == "acc" else prof.torque_limits
    unit = "rad/s²" if kind == "acc" else "N·m"
    quantity = "q̈" if kind == "acc" else "τ"
    series = _joint_series(res, kind)
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    for j, ax in enumerate(axes.flat):
        for label, color, t, val in series:
            ax.plot(t, val[:, j], color=color, lw=1.2, label=label)
        for sign in (1, -1):
            ax.axhline(sign * limits[j], color="k", ls="--", lw=0.9, label="limit" if sign == 1 else None)
        peak = max(np.abs(val[:, j]).max() for _, _, _, val in series)
        span = max(1.1 * limits[j], 1.1 * peak) if kind == "acc" else 1.1 * max(peak, 0.25 * limits[j])
        if kind == "torque" and limits[j] > span:
            ax.text(0.02, 0.95, f"limit ±{limits[j]:.0f} {unit} off scale", transform=ax.transAxes, fontsize=8,
                    va="top")
        ax.set_ylim(-span, span)
        ax.set_title(f"joint {j + 1}: |{quantity}| ≤ {limits[j]:.4g} {unit}", fontsize=10)
        ax.grid(alpha=0.3)
        if j >= 3:
            ax.set_xlabel("t (s)")
        if j % 3 == 0:
            ax.set_ylabel(f"{quantity} ({unit})")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=9)
    what = "Joint accelerations" if kind == "acc" else "Joint torques"
    fig.suptitle(f"{what}, {res.name}, at the {prof.servo_period * 1e3:.0f} ms servo samples "
                 f"{_cf(res.name, kind)}")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _t_of_s(s: np.ndarray, sd: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(segment_durations(s, sd * sd))])


def figure_durations(results: list[PathResult], path: FsPath) -> None:
    """Fig. 12: time along the path t(s) per method (one panel per path) and the total durations."""
    fig = plt.figure(figsize=(15, 7))
    gs = fig.add_gridspec(2, len(results) + 1)
    for k, res in enumerate(results):
        ax, dax = fig.add_subplot(gs[0, k]), fig.add_subplot(gs[1, k])
        ref_s, ref_t = res.reference_profile
        curves = [(LABELS[v], COLORS[v], "-", res.variants[v].plan.grid.s, res.variants[v].plan.grid.sd)
                  for v in VARIANTS if res.variants[v].plan is not None]
        curves.append(("TOPP-RA", COLORS["toppra"], ":", res.toppra.grid, res.toppra.sd))
        for label, color, ls, s, sd in curves:
            t = _t_of_s(s, sd)
            ax.plot(s, t, color=color, ls=ls, label=label)
            dax.plot(s, 1e3 * (t - np.interp(s, ref_s, ref_t)), color=color, ls=ls, label=label)
        ax.set_title(f"{res.name}: time to reach s")
        ax.set_ylabel("t (s)")
        dax.set_title(f"{res.name}: t(s) minus reference t(s)", fontsize=10)
        dax.set_ylabel("Δt (ms)")
        dax.set_xlabel("s (m)")
        for a in (ax, dax):
            a.grid(alpha=0.3)
            a.legend(fontsize=8)
    ax = fig.add_subplot(gs[:, -1])
    methods = [*VARIANTS, "toppra"]
    width = 0.8 / (len(methods) + 1)
    x = np.arange(len(results))
    for k, m in enumerate([*methods, "reference"]):
        vals = []
        for res in results:
            if m == "reference":
                vals.append(res.reference_duration)
            elif m == "toppra":
                vals.append(res.toppra.duration)
            else:
                p = res.variants[m].plan
                vals.append(p.report["grid_duration"] if p is not None else np.nan)
        label = f"TOPP-RA N={results[0].reference_n} (reference)" if m == "reference" else LABELS[m]
        bars = ax.bar(x + (k - len(methods) / 2) * width, vals, width, color=COLORS[m], label=label)
        ax.bar_label(bars, fmt="%.3f", fontsize=7, rotation=90, padding=2)
    ax.set_xticks(x, [r.name for r in results])
    ax.set_ylabel("duration (s)")
    ax.set_ylim(0, 1.3 * max(r.reference_duration for r in results))
    ax.set_title("total duration")
    ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"Duration comparison, {len(results[0].toppra.grid) - 1} grid segments (cf. paper Fig. 12)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_sinking(res: PathResult, path: FsPath) -> None:
    """Fig. 13: the sinking iteration sequence PMV → MVC, one panel per variant."""
    fig, axes = plt.subplots(1, len(VARIANTS), figsize=(13, 4.5), sharey=True)
    for ax, v in zip(axes, VARIANTS):
        r = res.variants[v]
        ax.grid(alpha=0.3)
        ax.set_xlabel("s (m)")
        if r.stages is None:
            ax.set_title(f"{res.name}: {LABELS[v]}")
            ax.text(0.5, 0.5, f"plan() refused:\n{r.error}", ha="center", va="center", transform=ax.transAxes,
                    fontsize=9, color="tab:red")
            continue
        g = r.stages
        hist = [np.sqrt(np.maximum(h, 0.0)) for h in g.history]
        for k, h in enumerate(hist[1:-1]):
            ax.plot(g.s, h, color="tab:green", lw=0.7, alpha=0.6, label="sinking iterations" if k == 0 else None)
        ax.plot(g.s, g.pmv, "o", mfc="none", color="k", ms=5, label="PMV (start)")
        ax.plot(g.s, g.sd, color="tab:red", lw=1.8, label="MVC (result)")
        title = f"{res.name}: {LABELS[v]}: {g.iterations} sinking iteration(s)"
        if g is not r.plan.grid and not np.allclose(g.x, r.plan.grid.x, rtol=1e-9, atol=0):
            title += (f"\n(run before the plan's {r.plan.report['repair_rounds']} repair round(s); "
                      f"the plan's final run: {r.plan.report['iterations']})")
        ax.set_title(title, fontsize=11)
        ax.legend(fontsize=8, loc="lower center")
        ax.set_ylim(0, 1.15 * _finite_top(g.pmv, g.sd))
    axes[0].set_ylabel("ṡ (m/s)")
    fig.suptitle(f"Velocity sinking iterations, {res.name} (cf. paper Fig. 13: PMV → MVC after 7 iterations)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_figures(results: list[PathResult], fig_dir: FsPath) -> list[str]:
    fig_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for res in results:
        for stem, fn in ((f"{res.name}_velocity", lambda p, r=res: figure_velocity(r, p)),
                         (f"{res.name}_joint_acceleration", lambda p, r=res: figure_joints(r, "acc", p)),
                         (f"{res.name}_joint_torque", lambda p, r=res: figure_joints(r, "torque", p))):
            fn(fig_dir / f"{stem}.png")
            names.append(f"{stem}.png")
    figure_durations(results, fig_dir / "durations.png")
    names.append("durations.png")
    circle = next(r for r in results if r.name == "circle")
    figure_sinking(circle, fig_dir / "circle_sinking_iterations.png")
    names.append("circle_sinking_iterations.png")
    return names


# ----------------------------------------------------------------------------------------------
# markdown

def _s(v: float, digits: int = 4) -> str:
    return f"{v:.{digits}f}" if np.isfinite(v) else "n/a"


def _ms(v: float) -> str:
    return f"{v * 1e3:.1f} ms" if np.isfinite(v) else "n/a"


def _md_intro(grid: int, repeats: int) -> list[str]:
    """The heading and what the page was generated from."""
    L: list[str] = []
    L.append("# vsgate against the velocity-sinking paper (Table 2, Figures 9–13)")
    L.append("")
    L.append(f"Generated by `tools/paper_figures.py --grid {grid} --repeats {repeats}`; do not edit by hand. "
             "Paths: the paper's line (1.4507, 0.2558, 0.4899) → (-0.3334, -0.9160, -0.1551) m and circle "
             "(centre (0.80, 0.10, 0.36) m, radius 0.08 m, horizontal) on the `paper-arm` profile "
             "(ABB IRB 4600 kinematics, the paper's joint 1–3 acceleration limits and 400 N·m torque limit, "
             "*estimated* inertias: see `profiles/paper-arm.yaml`). Friction off (TOPP-RA has no viscous term; "
             "the profile models none).")
    L.append("")
    return L


def _md_table2(by: dict, grid: int, repeats: int, m: dict, load: float) -> list[str]:
    """Table 2: CPU times beside the paper's."""
    L: list[str] = []
    L.append("## Table 2: CPU time")
    L.append("")
    L.append("**The comparison is across machines and languages.** The paper's numbers are MATLAB on a 2.59 GHz "
             f"industrial PC with its own dynamic model; ours are Python 3 + NumPy + a C kernel + Pinocchio on "
             f"{m['cpu']} ({m['cores']} cores, shared with other work while measured: 1-min load average up to "
             f"{load:.1f}), wall-clock minimum of "
             f"{repeats} runs. Our three columns are comparable with each other (same machine, same run, same path "
             "objects and limits) and the paper's three with each other; across the two groups only orders of "
             "magnitude mean anything.")
    L.append("")
    head = ("| Item | vsgate VS exact | vsgate VS paper variant | TOPP-RA (toppra "
            f"{m['toppra']}) | paper VS | paper SQP | paper GA |")
    L.append(head)
    L.append("|---|---|---|---|---|---|---|")

    def vs_cell(res, v, attr):
        r = res.variants[v]
        return _ms(getattr(r, attr)) if r.plan is not None else "refused"

    for name in ("line", "circle"):
        res, p = by[name], PAPER_TABLE2[name]
        L.append(f"| CPU time for {name} path, whole plan | {vs_cell(res, 'exact', 'whole_time')} | "
                 f"{vs_cell(res, 'paper', 'whole_time')} | {_ms(res.toppra.whole_time)} | {p['VS']:.2f} s | "
                 f"{p['SQP']:.2f} s | {p['GA']:.2f} s |")
        L.append(f"| CPU time for {name} path, path + limits → velocity profile | "
                 f"{vs_cell(res, 'exact', 'profile_time')} | {vs_cell(res, 'paper', 'profile_time')} | "
                 f"{_ms(res.toppra.profile_time)} | | | |")
    L.append(f"| Num. points | {grid} segments ({grid + 1} points) | {grid} segments | {grid} segments | "
             f"{PAPER_POINTS} | {PAPER_POINTS} | {PAPER_POINTS} |")
    L.append("")
    L.append("*Whole plan*: vsgate: `vsgate.plan(request)` from the request to the checked 4 ms servo samples, "
             "including the Cartesian path's IK (`report[\"compute_time\"][\"total\"]`, profile cached); TOPP-RA: "
             "building the same path + constructing `TOPPRA` + `compute_parameterization` + `compute_trajectory` "
             "+ sampling it at 4 ms. *Path + limits → velocity profile*: vsgate: the report's `constraints + vs` (+ `grid_check` where "
             "the planner has that stage) compute times: constraint rows at grid points and segment midpoints, "
             "all VS stages (repair rounds forced by the servo samples are not included); TOPP-RA: constructing the instance "
             "through `compute_parameterization` (seidel solver, interpolation discretization).")
    L.append("")
    return L


def _md_durations(results: list[PathResult], by: dict) -> list[str]:
    """Durations, gaps to the reference, iterations and peak utilizations."""
    L: list[str] = []
    L.append("## Durations and iterations")
    L.append("")
    L.append("| Path | Method | Duration on the grid (s) | Gap to reference | Servo duration (s) | Sinking iterations "
             "| Repair rounds | Peak sampled utilization |")
    L.append("|---|---|---|---|---|---|---|---|")
    for name in ("line", "circle"):
        res = by[name]
        ref = res.reference_duration
        for v in VARIANTS:
            r = res.variants[v]
            if r.plan is None:
                L.append(f"| {name} | {LABELS[v]} | refused: {r.error} | | | | | |")
                continue
            rep = r.plan.report
            s = r.plan.samples
            peak = max(peak_utilization(res.built.constraints, s.q, s.qd, s.qdd).values())
            L.append(f"| {name} | {LABELS[v]} | {_s(rep['grid_duration'])} | {(rep['grid_duration'] - ref) / ref:+.3%} "
                     f"| {_s(r.plan.duration, 3)} | {rep['iterations']} | {rep['repair_rounds']} | {peak:.4f} |")
        t, q, qd, qdd = res.toppra.samples
        peak = max(peak_utilization(res.built.constraints, q, qd, qdd).values())
        L.append(f"| {name} | TOPP-RA | {_s(res.toppra.duration)} | {(res.toppra.duration - ref) / ref:+.3%} | "
                 f"(not rounded: {_s(res.toppra.duration, 3)}) | – | – | {peak:.4f} |")
        L.append(f"| {name} | reference: TOPP-RA, N = {res.reference_n} | {_s(ref)} | 0 | | | | |")
    L.append("")
    L.append("Duration on the grid: constant s̈ per segment, Δt = 2Δs / (ṡ_i + ṡ_{i+1}). Servo duration: vsgate "
             "rounds up to whole 4 ms periods by uniform time scaling. Peak sampled utilization: max |value| / "
             "limit over joints and velocity/acceleration/torque at the 4 ms samples (vsgate: the plan's samples; "
             "TOPP-RA: its `compute_trajectory()` output, whose grid-point constraints say nothing about the "
             "samples in between, hence values above 1).")
    L.append("")
    it = {(r.name, v): (r.variants[v].plan.report["iterations"] if r.variants[v].plan is not None else None)
          for r in results for v in VARIANTS}
    L.append(f"Sinking iterations: the paper reports the circle's PMV turning into the MVC after 7 iterations. "
             f"vsgate's exact variant needs {it[('line', 'exact')]} (line) and {it[('circle', 'exact')]} (circle): "
             "its V1/V2 passes run over the whole path with the exact bounds of the same segment inequalities the "
             "sinking enforces, so the PMV is already admissible wherever that holds. The paper variant "
             "(V1/V2 only until they meet the MMV, ATC by scan, sinking by ṡ × (1 − sink_step) per iteration, "
             f"collocation) needs {it[('line', 'paper')]} (line) and {it[('circle', 'paper')]} (circle); the count "
             "depends on sink_step (0.005 by default), which the paper does not give.")
    L.append("")
    return L


def _md_figures(results: list[PathResult], figures: list[str], fig_rel: str) -> list[str]:
    """The figures with their captions, and notes on the stage curves."""
    L: list[str] = []
    L.append("## Figures")
    L.append("")
    captions = {
        "line_velocity.png": "Fig. 9 (line): path velocity ṡ(s) with AVC, ATC, MMV, PMV and the final MVC",
        "line_joint_acceleration.png": "Fig. 10 (line): joint accelerations against their limits",
        "line_joint_torque.png": "Fig. 11 (line): joint torques against 400 N·m",
        "durations.png": "Fig. 12: time along the path and total durations",
        "circle_velocity.png": "Figs. 13–14 (circle): path velocity with AVC, ATC, MMV, PMV and MVC",
        "circle_sinking_iterations.png": "Fig. 13 (circle): sinking iteration sequence PMV → MVC",
        "circle_joint_acceleration.png": "Circle: joint accelerations against their limits",
        "circle_joint_torque.png": "Fig. 15 (circle): joint torques against 400 N·m",
    }
    order = ["line_velocity.png", "line_joint_acceleration.png", "line_joint_torque.png", "durations.png",
             "circle_velocity.png", "circle_sinking_iterations.png", "circle_joint_acceleration.png",
             "circle_joint_torque.png"]
    for f in [f for f in order if f in figures] + [f for f in figures if f not in order]:
        L.append(f"### {captions.get(f, f)}")
        L.append("")
        L.append(f"![{captions.get(f, f)}]({fig_rel}/{f})")
        L.append("")
    notes = [f"- {res.name}, {LABELS[v]}: sinking history from {r.history_note}."
             for res in results for v, r in res.variants.items() if r.plan is not None]
    if notes:
        L.append("Notes on the stage curves:")
        L.append("")
        L.extend(notes)
        L.append("")
    return L


def write_markdown(results: list[PathResult], grid: int, repeats: int, figures: list[str], out: FsPath,
                   fig_rel: str = "figures", load: float = float("nan")) -> None:
    """docs/paper-comparison.md (or ``out``): Table 2, durations, figures."""
    m = machine_description()
    load = max(load, m["load_average_1min"]) if np.isfinite(load) else m["load_average_1min"]
    by = {r.name: r for r in results}
    L = _md_intro(grid, repeats) + _md_table2(by, grid, repeats, m, load) + _md_durations(results, by)
    L += _md_figures(results, figures, fig_rel)
    out.write_text("\n".join(L))

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", type=int, default=PAPER_POINTS, help="grid segments (the paper: 50)")
    ap.add_argument("--repeats", type=int, default=10, help="timing rounds (the minimum is reported)")
    ap.add_argument("--reference-n", type=int, default=REFERENCE_N, help="TOPP-RA grid of the reference duration")
    ap.add_argument("--out", type=FsPath, default=FsPath(__file__).resolve().parents[1] / "docs",
                    help="directory for paper-comparison.md and figures/")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.grid < 2:
        ap.error("--repeats must be >= 1 and --grid >= 2")
    load = os.getloadavg()[0]
    results = compute(args.grid, args.repeats, args.reference_n)
    figures = write_figures(results, args.out / "figures")
    write_markdown(results, args.grid, args.repeats, figures, args.out / "paper-comparison.md", load=load)
    print(f"wrote {args.out / 'paper-comparison.md'} and {len(figures)} figures in {args.out / 'figures'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
