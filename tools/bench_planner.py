"""Planner benchmark: velocity sinking (vsgate) against TOPP-RA and COPP on the same path objects and limits.

Cases: several random UR10 joint-space splines (seeded, 3–5 waypoints inside the position limits) and
the paper's line and circle on ``paper-arm``. Every case is solved at each grid size N (segments) by

* **VS**: ``vsgate.planner.planning.solve_problem`` on a prebuilt :class:`~vsgate.planner.planning.Problem` (path object
  + limits). Compute time = the report's ``constraints + vs + grid_check`` stages (problem → grid profile;
  ``grid_check`` only where the planner reports it as a stage). Repair rounds triggered by the servo
  samples run in the ``sampling`` stage and are not in this time.
* **TOPP-RA**: ``toppra.algorithm.TOPPRA`` with ``JointVelocityConstraint``, ``JointAccelerationConstraint``
  and ``JointTorqueConstraint`` (inverse dynamics = Pinocchio ``pin.rnea``), all with
  ``DiscretizationType.Interpolation``, solver ``seidel``, ``parametrizer="ParametrizeConstAccel"``, the
  same velocity/acceleration/torque limits as the profile (no friction: toppra has no viscous term, and
  the shipped profiles model none). Compute time = constructing the TOPPRA instance through
  ``compute_parameterization(0, 0)``.
* **COPP**: copp-py's Rust TOPP2-RA (``tools/bench_copp.py``) with the same limits, torque through
  Pinocchio RNEA; compute time = its robot + constraint buffer (dynamics included) + solve.
* **Third order** (``tools/bench_third_order.py``, skipped with ``--no-jerk``): jerk limits of 10× and 50× the
  acceleration limits at N = 1000, vsgate against COPP's TOPP3-LP.

VS plans on its default grid (``method.spacing`` "auto": graded towards the rest ends, ``vsgate.planner.vs.spacing``),
TOPP-RA and COPP on the uniform grid they are given here, all with N segments: the targets compare plans
at equal N. Where VS's grid is not uniform, a TOPP-RA solve on VS's own grid is printed beside them
(duration, peak sampled utilization; not a target), so what the grid alone is worth can be read off.

Compute times are the minimum over ``--repeats`` runs (wall clock, ``time.perf_counter``; VS and TOPP-RA
alternate, so load from other processes hits both); they are
reported beside each other and as the ratio VS / TOPP-RA measured in the same run, because absolute
times depend on the machine. Durations are the continuous-time durations of the grid profiles
(constant s̈ per segment, Δt = 2Δs / (ṡ_i + ṡ_{i+1})); the gap is to a reference optimum, TOPP-RA at
N = 5000 on the same path. The VS servo duration (rounded up to whole 4 ms periods) is printed too.
Peak sampled utilization is max |value| / limit over joints and limit kinds (vsgate's constraint objects'
``utilization``) at the servo period: for VS the plan's servo samples (what the drives would get), for
TOPP-RA its ``compute_trajectory()`` output sampled every period plus at its end.

    .venv/bin/python tools/bench_planner.py [--repeats 5] [--quick] [--json out.json] [--variant exact]

The targets of issue 11 (printed as PASS/MISS, never tuned): VS compute ≤ 1.0 × COPP's and ≤ 0.3 × TOPP-RA's
(medians over the cases) at every N; VS duration ≤ TOPP-RA's + 0.02 % at N = 100 and within 0.01 % of it at
N = 1000; VS sampled utilization ≤ 1.001 everywhere; the third-order targets in ``tools/bench_third_order.py``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path as FsPath

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repo importable
    sys.path.insert(0, str(FsPath(__file__).resolve().parents[1]))

from vsgate.errors import VsgateError  # noqa: E402
from vsgate.planner.planning import Plan, Problem, solve_problem  # noqa: E402
from vsgate.profile import Profile  # noqa: E402
from vsgate.planner.vs.sinking import segment_durations  # noqa: E402
from vsgate.planner.vs.spacing import grid_points, resolve  # noqa: E402
from tools import bench_copp, bench_third_order  # noqa: E402
from tools.bench_cases import (GAP_N, PAPER_CIRCLE, PAPER_LINE, Built, Case, build_case,  # noqa: E402,F401
                               paper_cases, plan_request, random_joint_cases)

#: targets of the summary (issue 11)
TARGET_COPP_RATIO = 1.0      # VS compute time ≤ 1.0 × COPP TOPP2-RA's, median over the cases, at every N
TARGET_TIME_RATIO = 0.3      # VS compute time ≤ 0.3 × TOPP-RA's, median over the cases, at every N
TARGET_UTILIZATION = 1.001   # VS sampled utilization
#: N -> (bound on (VS − TOPP-RA) / TOPP-RA duration at the same N, absolute?)
TARGET_GAPS = {100: (2e-4, False), 1000: (1e-4, True)}


@dataclass
class Result:
    """One solver on one case at one N. Times in s; durations in s; utilization as a fraction of the limit."""

    solver: str
    n: int
    ok: bool
    error: str = ""
    duration: float = float("nan")          # continuous-time duration of the grid profile (s)
    servo_duration: float = float("nan")    # VS only: the servo-sampled duration (s)
    compute_time: float = float("nan")      # min over repeats (s)
    compute_times: list = field(default_factory=list)
    peak_utilization: float = float("nan")
    peak_by_limit: dict = field(default_factory=dict)
    iterations: int = -1                    # VS only: sinking iterations of the final run
    repair_rounds: int = -1                 # VS only
    samples: int = 0
    stage_times: dict = field(default_factory=dict)  # VS only: per report stage, the time of every repeat (s)


# ----------------------------------------------------------------------------------------------
# utilization

def peak_utilization(constraints: list, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> dict[str, float]:
    """max |value| / limit per limit kind over all samples and joints."""
    return {c.limit: float(c.utilization(q, qd, qdd).max()) for c in constraints}


# ----------------------------------------------------------------------------------------------
# VS

#: the report's compute-time stages from the problem to the grid profile (``grid_check`` only where the
#: planner has a separate between-grid-point check stage)
VS_PROFILE_STAGES = ("constraints", "vs", "grid_check")


def vs_compute_time(plan: Plan) -> float:
    """Problem → grid profile: constraint rows + VS (+ between-grid-point checks/repair if a separate stage), s."""
    ct = plan.report["compute_time"]
    return sum(ct[k] for k in VS_PROFILE_STAGES if k in ct)


def run_vs(built: Built, n: int, repeats: int, variant: str = "exact") -> tuple[Result, Plan | None]:
    req = plan_request(built.case, n, variant)
    problem = Problem(built.profile, built.path, built.constraints, n)
    times, stages, plan = [], {}, None
    try:
        for _ in range(repeats):
            plan = solve_problem(problem, req)
            times.append(vs_compute_time(plan))
            for k in VS_PROFILE_STAGES:
                if k in plan.report["compute_time"]:
                    stages.setdefault(k, []).append(plan.report["compute_time"][k])
    except VsgateError as exc:
        return Result("VS", n, False, error=f"{type(exc).__name__}: {exc}"), None
    s = plan.samples
    peaks = peak_utilization(built.constraints, s.q, s.qd, s.qdd)
    return Result("VS", n, True, duration=plan.report["grid_duration"], servo_duration=plan.duration,
                  compute_time=min(times), compute_times=times, peak_utilization=max(peaks.values()),
                  peak_by_limit=peaks, iterations=plan.report["iterations"],
                  repair_rounds=plan.report["repair_rounds"], samples=len(s), stage_times=stages), plan


# ----------------------------------------------------------------------------------------------
# TOPP-RA

class PinocchioInverseDynamics:
    """τ = RNEA(q, q̇, q̈) (N·m) for one configuration, the inverse dynamics toppra's torque constraint calls."""

    def __init__(self, model):
        import pinocchio as pin

        self._pin, self.model, self.data = pin, model, model.createData()

    def __call__(self, q, qd, qdd) -> np.ndarray:
        return np.array(self._pin.rnea(self.model, self.data, q, qd, qdd))


def toppra_constraints(profile: Profile) -> list:
    """toppra constraint objects with the profile's limits (velocity rad/s, acceleration rad/s², torque N·m)."""
    import toppra.constraint as tc

    interp = tc.DiscretizationType.Interpolation
    tau = profile.torque_limits
    return [tc.JointVelocityConstraint(profile.velocity_limits),
            tc.JointAccelerationConstraint(profile.acceleration_limits, discretization_scheme=interp),
            tc.JointTorqueConstraint(PinocchioInverseDynamics(profile.model), np.column_stack([-tau, tau]),
                                     np.zeros(profile.dof), discretization_scheme=interp)]


def toppra_solve(built: Built, n: int, constraints: list | None = None, grid: np.ndarray | None = None):
    """One TOPP-RA solve on N segments (uniform unless ``grid`` gives the N + 1 points).
    Returns (instance, gridpoints, ṡ at the gridpoints, seconds)."""
    import toppra.algorithm as ta

    constraints = constraints if constraints is not None else toppra_constraints(built.profile)
    grid = np.linspace(*built.path.path_interval, n + 1) if grid is None else grid
    t0 = time.perf_counter()
    instance = ta.TOPPRA(constraints, built.path, gridpoints=grid, solver_wrapper="seidel",
                         parametrizer="ParametrizeConstAccel")
    sd = instance.compute_parameterization(0.0, 0.0)[1]  # (sdd, sd, v)
    elapsed = time.perf_counter() - t0
    if sd is None or instance.problem_data.return_code.name != "Ok":
        raise RuntimeError(f"TOPP-RA failed: {instance.problem_data.return_code}")
    return instance, grid, np.maximum(np.asarray(sd, dtype=float), 0.0), elapsed


def toppra_trajectory(instance):
    """The ParametrizeConstAccel trajectory of a solved instance (``compute_trajectory`` output)."""
    return instance.compute_trajectory(0.0, 0.0)


def sample_trajectory(traj, period: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t, q, q̇, q̈) of a toppra trajectory every ``period`` s from 0, plus its end time."""
    T = float(traj.duration)
    t = np.arange(0.0, T, period)
    t = np.append(t, T) if T - t[-1] > 1e-12 else t
    return t, traj(t, 0), traj(t, 1), traj(t, 2)


def run_toppra(built: Built, n: int, repeats: int, period: float,
               grid: np.ndarray | None = None) -> tuple[Result, tuple | None]:
    cons = toppra_constraints(built.profile)
    times = []
    try:
        for _ in range(repeats):
            instance, grid_s, sd, elapsed = toppra_solve(built, n, cons, grid)
            times.append(elapsed)
    except Exception as exc:  # toppra raises its own and numpy errors: report, don't hide
        return Result("TOPP-RA", n, False, error=f"{type(exc).__name__}: {exc}"), None
    traj = toppra_trajectory(instance)
    _, q, qd, qdd = sample_trajectory(traj, period)
    peaks = peak_utilization(built.constraints, q, qd, qdd)
    duration = float(segment_durations(grid_s, sd * sd).sum())
    return Result("TOPP-RA", n, True, duration=duration, compute_time=min(times), compute_times=times,
                  peak_utilization=max(peaks.values()), peak_by_limit=peaks, samples=len(q)), (grid_s, sd, traj)


def toppra_on_vs_grid(built: Built, n: int, variant: str, period: float, vs: Result) -> dict | None:
    """TOPP-RA on the grid VS planned on, where that is not TOPP-RA's uniform one (VS's graded spacing):
    what the grid alone is worth, beside the targets' comparison at equal N (duration, peak utilization)."""
    spacing = resolve(plan_request(built.case, n, variant).method.spacing, third_order=False)
    if spacing == "uniform" or not vs.ok:
        return None
    tp, _ = run_toppra(built, n, 1, period, grid_points(*built.path.path_interval, n, spacing))
    if not tp.ok:
        return {"spacing": spacing, "error": tp.error}
    return {"spacing": spacing, "duration": tp.duration, "peak_utilization": tp.peak_utilization,
            "gap_vs": (vs.duration - tp.duration) / tp.duration}


def run_copp(built: Built, n: int) -> Result:
    """COPP TOPP2-RA once (``tools/bench_copp.py``); a missing copp-py is a failed run, named."""
    if not bench_copp.available():
        return Result("COPP", n, False, error="copp-py not installed (pip install copp-py)")
    try:
        r = bench_copp.topp2(built, n)
    except Exception as exc:  # COPP raises its own errors: report, don't hide
        return Result("COPP", n, False, error=f"{type(exc).__name__}: {exc}")
    return Result("COPP", n, True, duration=r.duration, compute_time=r.compute_time, compute_times=[r.compute_time])


def run_all(built: Built, n: int, repeats: int, variant: str, period: float) -> tuple[Result, Result, Result]:
    """VS, TOPP-RA and COPP in turn, ``repeats`` times each, so a load burst on the shared machine hits all;
    the compute time of each is the minimum over its repeats."""
    times, stage_acc = {"VS": [], "TOPP-RA": [], "COPP": []}, {}
    for _ in range(repeats):
        vs, _ = run_vs(built, n, 1, variant)
        tp, _ = run_toppra(built, n, 1, period)
        cp = run_copp(built, n)
        for r in (vs, tp, cp):
            times[r.solver] += r.compute_times
        for k, v in vs.stage_times.items():
            stage_acc.setdefault(k, []).extend(v)
        if not (vs.ok and tp.ok and cp.ok):
            break
    for r in (vs, tp, cp):
        if r.ok:
            r.compute_times, r.compute_time = times[r.solver], min(times[r.solver])
    vs.stage_times = stage_acc
    return vs, tp, cp


def reference_duration(built: Built, n: int) -> float:
    _, grid, sd, _ = toppra_solve(built, n)
    return float(segment_durations(grid, sd * sd).sum())


# ----------------------------------------------------------------------------------------------
# the run

def run_benchmark(cases: list[Case], sizes: list[int], repeats: int, reference_n: int,
                  variant: str = "exact", log=print, rnea_threads: int | None = None) -> dict:
    """Every case at every N with both solvers; returns a JSON-able dict (``cases``, ``summary``)."""
    out = {"sizes": sizes, "repeats": repeats, "reference_n": reference_n, "variant": variant,
           "rnea_threads": rnea_threads, "machine": machine_description(), "cases": []}
    load_start = out["machine"]["load_average_1min"]
    for case in cases:
        built = build_case(case, rnea_threads)
        period = built.profile.servo_period
        try:
            ref = reference_duration(built, reference_n)
        except Exception as exc:
            ref, ref_err = float("nan"), f"{type(exc).__name__}: {exc}"
        else:
            ref_err = ""
        entry = {"name": case.name, "profile": built.profile.name, "path_kind": case.request["path"]["kind"],
                 "path_length": float(np.diff(built.path.path_interval)[0]), "reference_duration": ref,
                 "reference_error": ref_err, "servo_period": period, "runs": []}
        for n in sizes:
            vs, tp, cp = run_all(built, n, repeats, variant, period)
            run = {"n": n, "vs": asdict(vs), "toppra": asdict(tp), "copp": asdict(cp)}
            for key, r in (("vs", vs), ("toppra", tp), ("copp", cp)):
                run[key]["gap"] = (r.duration - ref) / ref if r.ok and np.isfinite(ref) else float("nan")
            run["time_ratio"] = vs.compute_time / tp.compute_time if vs.ok and tp.ok else float("nan")
            run["copp_ratio"] = vs.compute_time / cp.compute_time if vs.ok and cp.ok else float("nan")
            run["gap_to_toppra"] = (vs.duration - tp.duration) / tp.duration if vs.ok and tp.ok else float("nan")
            run["toppra_vs_grid"] = toppra_on_vs_grid(built, n, variant, period, vs)
            entry["runs"].append(run)
            log(format_run(case.name, run))
        out["cases"].append(entry)
    out["summary"] = summarize(out)
    out["machine"]["load_average_1min"] = max(load_start, os.getloadavg()[0])
    return out


def summarize(out: dict) -> dict:
    """PASS/MISS per target (issue 11) over all cases (a failed solve counts as a miss)."""
    per_n = {n: {"copp": [], "toppra": [], "gap": [], "util": []} for n in out["sizes"]}
    failures = []
    for case in out["cases"]:
        for run in case["runs"]:
            vs, acc = run["vs"], per_n[run["n"]]
            bad = [f"{case['name']} N={run['n']} {k}: {run[k]['error']}" for k in ("vs", "toppra", "copp")
                   if not run[k]["ok"]]
            failures += bad
            if bad:
                continue
            where = f"{case['name']} N={run['n']}"
            acc["copp"].append((run["copp_ratio"], where))
            acc["toppra"].append((run["time_ratio"], where))
            acc["gap"].append((run["gap_to_toppra"], where))
            acc["util"].append((vs["peak_utilization"], where))

    def target(values, bound, label, how="worst", absolute=False):
        vals = [v for v, _ in values if np.isfinite(v)]
        if how == "median":
            got, where = (float(np.median(vals)) if vals else float("nan")), "median of the cases"
        else:
            key = (lambda t: abs(t[0])) if absolute else (lambda t: t[0])
            got, where = max(values, key=key, default=(float("nan"), ""))
            got = abs(got) if absolute else got
        passed = bool(vals) and len(vals) == len(values) and not failures and got <= bound
        return {"target": label, "bound": bound, "worst": got, "worst_case": where, "count": len(values),
                "result": "PASS" if passed else "MISS"}

    out_t = {}
    for n, acc in per_n.items():
        out_t[f"copp_ratio_{n}"] = target(acc["copp"], TARGET_COPP_RATIO, f"N={n}: VS compute <= "
                                          f"{TARGET_COPP_RATIO} x COPP TOPP2-RA (median)", "median")
        out_t[f"time_ratio_{n}"] = target(acc["toppra"], TARGET_TIME_RATIO, f"N={n}: VS compute <= "
                                          f"{TARGET_TIME_RATIO} x TOPP-RA (median)", "median")
        out_t[f"utilization_{n}"] = target(acc["util"], TARGET_UTILIZATION, f"N={n}: VS sampled utilization "
                                           f"<= {TARGET_UTILIZATION}")
        if n in TARGET_GAPS:
            bound, absolute = TARGET_GAPS[n]
            out_t[f"gap_{n}"] = target(acc["gap"], bound, f"N={n}: VS duration {'within' if absolute else '<='} "
                                       f"{'±' if absolute else '+'}{bound:.2%} of TOPP-RA's", absolute=absolute)
    out_t["failures"] = failures
    return out_t


def machine_description() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in open("/proc/cpuinfo", encoding="utf-8"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    from importlib.metadata import version

    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "toppra": version("toppra"), "copp": bench_copp.version(), "numpy": np.__version__,
            "load_average_1min": os.getloadavg()[0]}  # other processes' load while measuring


# ----------------------------------------------------------------------------------------------
# printing

def _ms(v: float) -> str:
    return f"{v * 1e3:8.2f}" if np.isfinite(v) else "     n/a"


def _pct(v: float) -> str:
    return f"{v * 100:+8.3f}%" if np.isfinite(v) else "      n/a"


def format_run(name: str, run: dict) -> str:
    vs, tp = run["vs"], run["toppra"]
    lines = [f"{name}  N={run['n']}"]
    for label, r in (("VS", vs), ("TOPP-RA", tp), ("COPP", run["copp"])):
        if not r["ok"]:
            lines.append(f"  {label:8s} FAILED: {r['error']}")
            continue
        extra = (f"  servo {r['servo_duration']:.4f} s  iterations {r['iterations']}  repair rounds {r['repair_rounds']}"
                 f"  (min per stage: " + ", ".join(f"{k} {min(v) * 1e3:.2f} ms" for k, v in r["stage_times"].items())
                 + f"; median of the sum {np.median(r['compute_times']) * 1e3:.2f} ms)"
                 if label == "VS" else f"  (median {np.median(r['compute_times']) * 1e3:.2f} ms)")
        if label == "COPP":
            lines.append(f"  {label:8s} duration {r['duration']:.6f} s  gap {_pct(r['gap'])}  compute "
                         f"{_ms(r['compute_time'])} ms  (median {np.median(r['compute_times']) * 1e3:.2f} ms)")
            continue
        lines.append(f"  {label:8s} duration {r['duration']:.6f} s  gap {_pct(r['gap'])}  compute {_ms(r['compute_time'])} ms"
                     f"  peak util {r['peak_utilization']:.5f} "
                     f"({', '.join(f'{k[:3]} {v:.4f}' for k, v in r['peak_by_limit'].items())}){extra}")
    same = run.get("toppra_vs_grid")
    if same and "error" in same:
        lines.append(f"  TOPP-RA on VS's {same['spacing']} grid FAILED: {same['error']}")
    elif same:
        lines.append(f"  TOPP-RA on VS's {same['spacing']} grid: duration {same['duration']:.6f} s  peak util "
                     f"{same['peak_utilization']:.5f}  (VS vs it {_pct(same['gap_vs'])}; not a target)")
    lines.append(f"  compute time ratio VS/TOPP-RA {run['time_ratio']:.3f}  VS/COPP {run['copp_ratio']:.3f}  "
                 f"duration VS vs TOPP-RA {_pct(run['gap_to_toppra'])}")
    return "\n".join(lines)


def format_summary(out: dict) -> str:
    s = out["summary"]
    lines = ["", f"Summary ({len(out['cases'])} cases, N = {out['sizes']}, reference TOPP-RA N = {out['reference_n']}, "
                 f"compute times min of {out['repeats']}, VS variant {out['variant']}"
                 + (f", VS RNEA threads {out['rnea_threads']}" if out.get("rnea_threads") else "") + ")"]
    for key in [k for k in s if k != "failures"]:
        t = s[key]
        fmt = (lambda v: f"{v * 100:+.4f} %") if key.startswith("gap") else (lambda v: f"{v:.5f}")
        worst = fmt(t["worst"]) if np.isfinite(t["worst"]) else "n/a"
        lines.append(f"  {t['result']:4s}  {t['target']}: worst {worst} ({t['worst_case']}, {t['count']} runs)")
    for f in s["failures"]:
        lines.append(f"  FAILED  {f}")
    m = out["machine"]
    lines.append(f"  machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, toppra {m['toppra']}; "
                 f"1-min load average up to {m['load_average_1min']:.2f} during the run (compute times are "
                 f"wall clock: a load above {m['cores']} inflates them unevenly)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5, help="compute-time repeats per solve (min is reported)")
    ap.add_argument("--quick", action="store_true", help="tiny sizes for a smoke run (N=20, reference N=200, "
                                                          "2 random paths)")
    ap.add_argument("--random", type=int, default=None, help="number of random UR10 joint paths (default 5)")
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--variant", choices=("exact", "paper"), default="exact", help="VS method variant")
    ap.add_argument("--rnea-threads", type=int, default=None,
                    help="diagnostic: threads of VS's batched RNEA (default: the planner's own choice)")
    ap.add_argument("--json", type=FsPath, default=None, help="also write the results as JSON here")
    ap.add_argument("--no-jerk", action="store_true", help="skip the third-order (jerk-limited) part")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    sizes, ref_n = ([20], 200) if args.quick else ([100, 1000], 5000)
    n_random = args.random if args.random is not None else (2 if args.quick else 5)
    cases = random_joint_cases(n_random, args.seed) + paper_cases()
    out = run_benchmark(cases, sizes, args.repeats, ref_n, args.variant, rnea_threads=args.rnea_threads)
    if not args.no_jerk:
        print()
        out["third_order"] = bench_third_order.run([build_case(c) for c in cases], max(sizes) if args.quick else GAP_N)
    print(format_summary(out))
    if "third_order" in out:
        print(bench_third_order.format_summary(out["third_order"]))
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
