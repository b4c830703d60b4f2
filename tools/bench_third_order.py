"""Third-order part of the planner benchmark: jerk-limited VS plans against COPP's TOPP3-LP.

Each case of ``tools/bench_planner.py`` with joint jerk limits J = k × the acceleration limits
(k = 10 and 50, rad/s³), at one N. vsgate: ``solve_problem`` on a :class:`Problem` with ``jerk``, sampled
every 1 ms; compute time = the report's ``constraints + vs + jerk`` (problem → jerk-limited grid
profile); peak utilization over every 1 ms sample and every limit, jerk by finite differences of the
analytic q̈. COPP: ``tools/bench_copp.topp3_lp`` (robot + constraints + its TOPP2-RA linearization +
TOPP3-LP). Printed per case: both durations, T3/T2 (vsgate's own second-order duration), the gap to
COPP, both compute times and their ratio. Targets (issue 11): duration within 1 % of COPP's, every
sample within 1.001 of every limit, compute ≤ 0.1 × COPP's TOPP3-LP. Both compute times are the minimum
over :data:`REPEATS` runs, VS and COPP alternately (as the second-order part takes the minimum over its
repeats); the whole-grid LP, a reference, runs once.
"""
from __future__ import annotations

import numpy as np

from tools import bench_copp
from vsgate.errors import VsgateError
from dataclasses import dataclass

from vsgate.planner.constraint.constraints import JointTorqueConstraint
from vsgate.planner.third_order.jerk import JerkOptions, ThirdOrder
from vsgate.planner.planning import Problem, solve_problem
from vsgate.planner.spec.request import parse_request

JERK_FACTORS = (10.0, 50.0)
SAMPLE_PERIOD = 1e-3  # s: the jerk check's sample period
TARGET_GAP = 0.01  # VS duration ≤ (1 + this) × COPP TOPP3-LP's
TARGET_UTILIZATION = 1.001
TARGET_RATIO = 0.1  # VS compute ≤ this × COPP TOPP3-LP's
STAGES = ("constraints", "vs", "jerk")
REPEATS = 3  # runs of VS (the default method) and of COPP per case; compute time = the minimum
#: vsgate's jerk stage: third-order velocity sinking (default, ``jerk_vs``), the LP on a sub-grid, the LP on the whole grid
METHODS = ("vs", "reduced", "lp")


@dataclass
class MethodProblem(Problem):
    """A Problem whose jerk stage uses ``jerk_method`` (``JerkOptions.method``)."""

    jerk_method: str = "vs"

    def third_order(self, s, rows, mid):
        if self.jerk_method == "vs":
            return super().third_order(s, rows, mid)
        kinematic = [c for c in self.constraints if not isinstance(c, JointTorqueConstraint)]
        return ThirdOrder(self.path, s, rows, mid, self.jerk, JerkOptions(method=self.jerk_method), kinematic=kinematic)


def run_vs(built, req, n: int, jerk, method: str) -> dict:
    plan = solve_problem(MethodProblem(built.profile, built.path, built.constraints, n, jerk, jerk_method=method), req)
    rep = plan.report
    return dict(duration=rep["grid_duration"], second_order=rep["third_order"]["second_order_duration"],
                compute_time=sum(rep["compute_time"][s] for s in STAGES), peak=rep["peak"],
                repair_rounds=rep["repair_rounds"], method=rep["third_order"]["method"],
                peak_by_limit={key: max(v) for key, v in rep["peak_utilization"].items()})


def run_case(built, n: int, k: float, repeats: int = REPEATS, others: tuple = METHODS[1:]) -> dict:
    """One case at one N and jerk factor k: vsgate and COPP (JSON-able dict), compute times the minimum over
    ``repeats`` alternating runs; ``others``: the reference methods run once beside VS."""
    jerk = k * built.profile.acceleration_limits
    req = parse_request(dict(built.case.request, grid=n, friction=False, servo_period=SAMPLE_PERIOD), built.profile)
    out = {"name": built.case.name, "n": n, "k": k}
    try:
        for method in others:
            out[method] = run_vs(built, req, n, jerk, method)
        out.update(run_vs(built, req, n, jerk, METHODS[0]))
    except VsgateError as exc:
        out["error"] = f"vsgate {type(exc).__name__}: {exc}"
        return out
    if not bench_copp.available():
        out["error"] = "copp-py not installed"
        return out
    try:
        c = bench_copp.topp3_lp(built, n, jerk)
        copp_time = c.compute_time
        for _ in range(repeats - 1):  # planning is deterministic: only the times differ
            out["compute_time"] = min(out["compute_time"], run_vs(built, req, n, jerk, METHODS[0])["compute_time"])
            copp_time = min(copp_time, bench_copp.topp3_lp(built, n, jerk).compute_time)
    except VsgateError as exc:
        out["error"] = f"vsgate {type(exc).__name__}: {exc}"
        return out
    except Exception as exc:  # COPP's own errors: report them
        out["error"] = f"COPP {type(exc).__name__}: {exc}"
        return out
    out.update(copp_duration=c.duration, copp_time=copp_time, copp_second_order=c.second_order_duration,
               gap=out["duration"] / c.duration - 1.0, ratio=out["compute_time"] / copp_time)
    for method in others:
        out[method].update(gap=out[method]["duration"] / c.duration - 1.0,
                           ratio=out[method]["compute_time"] / copp_time)
    return out


def format_case(r: dict) -> str:
    head = f"{r['name']}  N={r['n']}  J = {r['k']:g} x acceleration limits"
    if "duration" not in r:
        return f"{head}\n  FAILED: {r['error']}"
    lines = [head] + [_vs_line(label, v) for label, v in (("VS", r), *((m.upper(), r[m]) for m in METHODS[1:] if m in r))
                      if "duration" in v]
    if "copp_duration" not in r:
        return "\n".join(lines + [f"  COPP FAILED: {r['error']}"])
    lines.append(f"  COPP T3 {r['copp_duration']:.6f} s  T3/T2 {r['copp_duration'] / r['copp_second_order']:.4f}"
                 f"  compute {r['copp_time'] * 1e3:.1f} ms")
    for label, v in (("VS", r), *((m.upper(), r[m]) for m in METHODS[1:] if m in r)):
        lines.append(f"  {label} vs COPP duration {v['gap'] * 100:+.3f} %, compute ratio {label}/COPP {v['ratio']:.3f}")
    return "\n".join(lines)


def _vs_line(label: str, v: dict) -> str:
    return (f"  {label:4s} T3 {v['duration']:.6f} s  T3/T2 {v['duration'] / v['second_order']:.4f}  compute "
            f"{v['compute_time'] * 1e3:.1f} ms  peak util {v['peak']:.5f} ("
            + ", ".join(f"{k[:3]} {x:.4f}" for k, x in v["peak_by_limit"].items()) + f")  repairs {v['repair_rounds']}"
            + ("" if v.get("method", "vs") in ("vs", "reduced", "lp") else f"  [ran: {v['method']}]"))


def summarize(results: list[dict]) -> dict:
    """PASS/MISS per third-order target, worst case over the runs (a failed run is a miss)."""
    ok = [r for r in results if "copp_duration" in r]
    failed = len(ok) < len(results)

    def target(key, bound, label):
        worst = max(ok, key=lambda r: r[key], default=None)
        value = worst[key] if worst else float("nan")
        return {"target": label, "bound": bound, "worst": value, "count": len(ok),
                "worst_case": f"{worst['name']} N={worst['n']} k={worst['k']:g}" if worst else "",
                "result": "PASS" if worst and not failed and value <= bound else "MISS"}

    return {"gap": target("gap", TARGET_GAP, f"third order: VS duration <= COPP TOPP3-LP + {TARGET_GAP:.0%}"),
            "utilization": target("peak", TARGET_UTILIZATION, f"third order: every {SAMPLE_PERIOD * 1e3:g} ms sample "
                                                               f"<= {TARGET_UTILIZATION} of every limit (jerk incl.)"),
            "ratio": target("ratio", TARGET_RATIO, f"third order: VS compute <= {TARGET_RATIO} x COPP TOPP3-LP"),
            "t3_over_t2": {f"{r['name']} k={r['k']:g}": r["duration"] / r["second_order"] for r in ok}}


def run(builts: list, n: int, log=print, factors: tuple = JERK_FACTORS, repeats: int = REPEATS,
        others: tuple = METHODS[1:]) -> dict:
    results = []
    for built in builts:
        for k in factors:
            results.append(run_case(built, n, k, repeats, others))
            log(format_case(results[-1]))
    return {"n": n, "results": results, "summary": summarize(results)}


def format_summary(out: dict) -> str:
    lines = [f"Third order (N = {out['n']}, J = {', '.join(f'{k:g}' for k in JERK_FACTORS)} x acceleration limits)"]
    for key in ("gap", "utilization", "ratio"):
        t = out["summary"][key]
        worst = f"{t['worst']:.5f}" if np.isfinite(t["worst"]) else "n/a"
        lines.append(f"  {t['result']:4s}  {t['target']}: worst {worst} ({t['worst_case']}, {t['count']} runs)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Standalone: the planner benchmark's cases at N = 1000, both jerk methods beside COPP (``--case``, ``--k``,
    ``--others``, ``--repeats``: a subset, e.g. ``--case "paper circle" --k 10 --others reduced --repeats 1``)."""
    import argparse
    import os

    from tools.bench_cases import GAP_N, build_case, paper_cases, random_joint_cases

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", help="only the cases whose name contains this")
    ap.add_argument("--k", type=float, action="append", help="jerk factor (repeatable; default 10 and 50)")
    ap.add_argument("--others", default=",".join(METHODS[1:]), help="reference methods beside vs, comma-separated")
    ap.add_argument("--repeats", type=int, default=REPEATS)
    ap.add_argument("--nice", type=int, default=0, help="lower this process's priority first (a shared host)")
    a = ap.parse_args(argv)
    if a.nice:
        os.nice(a.nice)
    cases = [c for c in random_joint_cases(5) + paper_cases() if a.case is None or a.case in c.name]
    others = tuple(m for m in a.others.split(",") if m)
    out = run([build_case(c) for c in cases], GAP_N, factors=tuple(a.k or JERK_FACTORS), repeats=a.repeats,
              others=others)
    print(format_summary(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
