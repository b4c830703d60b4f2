"""Benchmark of issue #19's honest-motion targets on a real cross-process cell (printed, not asserted).

    .venv/bin/python tools/bench_honest_motion.py                        # every case, 10 runs each
    .venv/bin/python tools/bench_honest_motion.py --case freeze --runs 3
    .venv/bin/python tools/bench_honest_motion.py --runs 10 --runs-of weak=3 --runs-of late=5

The cell (``tools/fault_rig.py``): a python-can-remote bus server on 127.0.0.1, ``vsgate sim-drives``,
``vsgate serve``, each a process of its own, an independent bus sniffer and Zenoh watcher; every motion is
planned by the watcher (``plan``), then executed by ``vsgate client execute --plan-id ID`` in a fresh process,
as a user would, and its exit code and the end event it waited for are recorded. Cases:

* ``normal``: joint moves at half the limits between the home pose and a far pose (twin). Target: ends
  ``finished`` (exit 0), every joint's position actual (sniffed TPDO1 0x6064, decoded with the profile) within
  1 mrad of the last target (sniffed RPDO1 0x607A) at the ``finished`` event, 10 of 10.
* ``freeze``: a slow move; ``vsgate sim-drives`` is SIGSTOPped 0.5–1 s (uniform) mid-motion, then SIGCONTed.
  Target: a ``fault`` with the execution id naming a node and the error, never ``finished``, exit non-zero.
* ``late``: a full-speed move; the drives are frozen 0.15 s three times (never silent past the 0.2 s feedback
  window): drives that answer late. Target: a fault naming the following error or the lost feedback.
* ``weak``: twin with ``--motor-torque-scale 0.3``, a full-speed move from home to a stretched pose.
  Target: a fault naming the following error, never ``finished``, exit non-zero.

The rig's bus server runs at SCHED_FIFO as ``vsgate sim-drives --serve-bus`` has it; ``--nice -10`` (root) lifts
the whole cell above unrelated work on a shared host (what ran is printed with the load average).

Runs of one case share a rig (an ``enable`` after a fault, as an operator would; a rig that does not come
back is started anew, which is reported). The table: case, runs, outcomes (end event and fault kind), client
exit codes, the sniffed error |0x6064 − 0x607A| per joint at the end event (max over the runs, mrad), whether
a ``result`` event followed a fault, and PASS/MISS against the target.
"""
from __future__ import annotations

import argparse
import json
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import tools.fault_rig as fault_rig  # noqa: E402
from tools.fault_rig import ENV, ROOT, RPDO1_BASE, TPDO1_BASE, Rig, cell_preexec  # noqa: E402
from vsgate.gateway.client import GatewayError  # noqa: E402
from vsgate.profile import load_profile  # noqa: E402

PROFILE = "ur10"
NODES = tuple(range(1, 7))
#: a far pose relative to home (rad): every joint moves, joint 1 over 1.5 s at its full speed
FAR = (2.5, 0.6, -0.8, 2.5, 1.5, 2.5)
#: home → stretched forward (the UR10 shoulder against gravity: tests/test_in_position.py's weak-motor move)
STRETCH = (0.5, 1.4, -1.9, 0.0, 0.0, 0.0)
#: fault kinds that name the following error or the lost feedback (EMCY 0x8611: the drive's own)
FOLLOWING_KINDS = ("following_error", "frozen_feedback", "feedback_lost")
FOLLOWING_EMCY = 0x8611
POSITION_TARGET = 1e-3  # rad: "finished means arrived"


@dataclass
class Case:
    name: str
    sim_args: tuple[str, ...]
    scale: float  # velocity and acceleration scale of the move
    stretch: bool = False  # weak: home -> stretched, never the far pose
    expect: str = "fault"  # "finished" or "fault"
    kinds: tuple[str, ...] = ()  # acceptable fault kinds (empty: any fault naming a node)
    freezes: tuple[tuple[float, float], ...] = ()  # (min, max) s of each SIGSTOP of sim-drives


def cases(model: str) -> dict[str, Case]:
    m = ("--model", model)
    return {
        "normal": Case("normal", ("--model", "twin"), 0.5, expect="finished"),
        "freeze": Case("freeze", m, 0.2, freezes=((0.5, 1.0),)),
        "late": Case("late", m, 1.0, kinds=FOLLOWING_KINDS, freezes=((0.15, 0.15),) * 3),
        "weak": Case("weak", ("--model", "twin", "--motor-torque-scale", "0.3"), 1.0, stretch=True,
                     kinds=FOLLOWING_KINDS),
    }


@dataclass
class Run:
    outcome: str = "none"  # finished / stopped / fault:KIND / error
    exit_code: int | None = None
    execution_id: str | None = None
    fault: dict | None = None
    result_event: bool = False  # a "result" event for the execution after its fault
    final_error: list[float] = field(default_factory=list)  # rad per joint at the end event (sniffed)
    freezes: list[float] = field(default_factory=list)  # s each sim-drives SIGSTOP lasted
    note: str = ""
    retries: int = 0  # executes refused because of a fault while idle, before this run
    passed: bool = False
    client_tail: str = ""


# --------------------------------------------------------------------------- sniffed positions
def decode_s32(data: bytes) -> int:
    return int.from_bytes(data[2:6], "little", signed=True)


def sniffed_error(rig: Rig, t_end: float, t_start: float) -> list[float]:
    """|0x6064 − 0x607A| per joint (rad): each node's last TPDO1 and last RPDO1 in (t_start, t_end]."""
    profile = load_profile(rig.profile)
    actual: dict[int, int] = {}
    target: dict[int, int] = {}
    for f in rig.sniffer.frames:
        if f.t <= t_start or f.t > t_end or len(f.data) < 6:
            continue
        if TPDO1_BASE < f.id <= TPDO1_BASE + 0x7F:
            actual[f.id - TPDO1_BASE] = decode_s32(f.data)
        elif RPDO1_BASE < f.id <= RPDO1_BASE + 0x7F:
            target[f.id - RPDO1_BASE] = decode_s32(f.data)
    out = []
    for d in profile.drives:
        if d.node_id in actual and d.node_id in target:
            out.append(abs(actual[d.node_id] - target[d.node_id]) / abs(d.counts_per_rad))
        else:
            out.append(float("nan"))
    return out


# --------------------------------------------------------------------------- one run
def move_request(rig: Rig, case: Case) -> dict:
    """From where the arm is to home or to the case's far pose, whichever is farther (so runs alternate)."""
    q = rig.current_q()
    home = list(load_profile(rig.profile).home)
    delta = STRETCH if case.stretch else FAR
    far = [h + d for h, d in zip(home, delta)]
    dist = lambda a: max(abs(x - y) for x, y in zip(a, q))  # noqa: E731
    goal = far if case.stretch or dist(far) >= dist(home) else home
    return {"path": {"kind": "joint", "waypoints": [q, goal]}, "grid": 100,
            "limits": {"velocity_scale": case.scale, "acceleration_scale": case.scale}}


def return_home(rig: Rig) -> None:
    """weak: back to home at a tenth of the limits (an enable first); its outcome is not a figure."""
    q = rig.current_q()
    home = list(load_profile(rig.profile).home)
    if max(abs(a - b) for a, b in zip(q, home)) < 0.05:
        return
    req = {"path": {"kind": "joint", "waypoints": [q, home]}, "grid": 200,
           "limits": {"velocity_scale": 0.1, "acceleration_scale": 0.1}}
    accepted = rig.watcher.query("execute", {"request": req}, timeout=30)
    rig.watcher.wait_event(lambda e: e.get("execution_id") == accepted["execution_id"]
                           and e.get("event") in ("finished", "stopped", "fault"), float(accepted["duration"]) + 20)


def freeze_drives(rig: Rig, case: Case, run: Run, t_started: float, rng: random.Random) -> None:
    """SIGSTOP / SIGCONT ``vsgate sim-drives`` as the case says, the first 0.8 s into the motion."""
    if not case.freezes:
        return
    time.sleep(max(0.0, t_started + 0.8 - time.time()))
    for i, (lo, hi) in enumerate(case.freezes):
        if i:
            time.sleep(0.35)
        hold = rng.uniform(lo, hi)
        t0 = time.monotonic()
        rig.sim.signal(signal.SIGSTOP)
        try:
            time.sleep(hold)
        finally:
            rig.sim.signal(signal.SIGCONT)
        run.freezes.append(time.monotonic() - t0)


def client_execute(rig: Rig, plan_id: str) -> subprocess.Popen:
    """``vsgate client execute --plan-id`` in a process of its own, as a user runs it."""
    return subprocess.Popen([sys.executable, "-m", "vsgate.cli", "client", "--name", rig.robot, "--connect",
                             rig.endpoint, "--timeout", "60", "execute", "--plan-id", plan_id], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True, env=ENV, cwd=ROOT,
                            preexec_fn=cell_preexec)


def judge(case: Case, run: Run) -> None:
    if case.expect == "finished":
        worst = max(run.final_error, default=float("nan"))
        run.passed = run.outcome == "finished" and run.exit_code == 0 and worst <= POSITION_TARGET
        if run.outcome == "finished" and not worst <= POSITION_TARGET:
            run.note = f"finished {worst * 1e3:.3f} mrad from the last target"
        return
    f = run.fault or {}
    kind_ok = not case.kinds or f.get("kind") in case.kinds or (f.get("kind") == "emcy"
                                                                  and f.get("code") == FOLLOWING_EMCY)
    named = f.get("node") is not None and bool(f.get("message"))
    run.passed = (run.outcome.startswith("fault") and run.exit_code not in (0, None) and kind_ok and named
                  and f.get("execution_id") == run.execution_id)
    if run.outcome.startswith("fault") and not kind_ok:
        run.note = f"wrong fault: {f.get('kind')} {f.get('message', '')[:160]}"
    elif run.outcome.startswith("fault") and not named:
        run.note = f"fault names no node: {f}"


def ready(rig: Rig, tries: int = 3) -> None:
    """``rig.settle`` (an idle fault cleared by ``enable``), tried again when the enable is refused (a drive
    that faulted again while it was being enabled: the simulated drives lagging on a loaded host)."""
    for i in range(tries):
        try:
            rig.settle()
            return
        except GatewayError as exc:
            rig.idle_faults.append(f"enable refused: {exc}")
            if i == tries - 1:
                raise
            time.sleep(1.0)


def wait_started(rig: Rig, client: subprocess.Popen, mark: int, timeout: float):
    """The ``started`` event (arrival time, event) after ``mark``, or None once the client exited first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = rig.watcher.wait_event(lambda e: e.get("event") == "started", 0.05, mark)
        if got is not None:
            return got
        if client.poll() is not None:
            return rig.watcher.wait_event(lambda e: e.get("event") == "started", 0.5, mark)
    return None


def one_run(rig: Rig, case: Case, rng: random.Random) -> Run:
    run = Run()
    ready(rig)
    if case.stretch:
        return_home(rig)
        ready(rig)
    for attempt in range(3):  # a fault while idle (refused, exit 7) is not the run: enable, once more
        # planned first (the gateway's planner, at niceness +10, is slow on a loaded host), then enabled if a
        # fault came meanwhile, then executed by the client: the idle window before the motion stays short
        plan_id = rig.watcher.query("plan", move_request(rig, case), timeout=120)["plan_id"]
        ready(rig)
        mark, smark = len(rig.watcher.events), rig.sniffer.mark()
        t_begin = time.time()
        client = client_execute(rig, plan_id)
        started = wait_started(rig, client, mark, 60)
        if started is not None:
            break
        out, _ = client.communicate(timeout=60)
        run.exit_code, run.outcome, run.note = client.returncode, "error", f"never started: {out.strip()[-300:]}"
        if client.returncode != 7 or attempt == 2:
            return run
        rig.idle_faults.append(f"execute refused: {out.strip()[-200:]}")
        run.retries += 1
        ready(rig)
    run.execution_id = started[1].get("execution_id")
    run.note = ""
    freeze_drives(rig, case, run, started[0], rng)
    try:
        out, _ = client.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        client.kill()
        out, _ = client.communicate()
    run.exit_code, run.client_tail = client.returncode, out[-600:]
    end = rig.watcher.wait_event(lambda e: e.get("execution_id") == run.execution_id
                                 and e.get("event") in ("finished", "stopped", "fault"), 10, mark)
    if end is None:
        run.outcome, run.note = "error", f"no end event; client said: {out[-300:]}"
        return run
    t_end, ev = end
    run.outcome = ev["event"] if ev["event"] != "fault" else f"fault:{ev.get('kind')}"
    if ev["event"] == "fault":
        run.fault = ev
        got = rig.watcher.wait_event(lambda e: e.get("event") == "result"
                                     and e.get("execution_id") == run.execution_id, 15, mark)
        run.result_event = got is not None
    # the sniffer's frames up to the event's arrival: wait until it has one stamped after it (the bus carries SYNCs
    # every cycle), not a fixed time: on a loaded host this process reads the bus seconds behind, and a fixed
    # 50 ms judged the last frame it had read (mid-motion, or none: nan) as the arm at the end event
    if rig.sniffer.wait_for(lambda f: f.t > t_end, 30, smark) is None:
        run.note = (run.note + "; " if run.note else "") + "the sniffer did not catch up with the end event in 30 s"
    run.final_error = sniffed_error(rig, t_end, max(t_begin, rig.sniffer.frames[smark].t if
                                                    len(rig.sniffer.frames) > smark else t_begin))
    judge(case, run)
    return run


# --------------------------------------------------------------------------- a case
def run_case(case: Case, runs: int, seed: int, log=lambda s: None) -> tuple[list[Run], int]:
    """``runs`` runs of ``case``; returns them and how many rigs were started."""
    rng = random.Random(seed)
    out: list[Run] = []
    rig, rigs = None, 0
    try:
        while len(out) < runs:
            try:
                if rig is None:
                    rig = Rig(PROFILE, sim_args=case.sim_args, bus_realtime=True)
                    rigs += 1
                    rig.start()
                r = one_run(rig, case, rng)
            except Exception as exc:  # noqa: BLE001 - a rig that does not come back: a new one, reported
                r = Run(outcome="error", note=f"{type(exc).__name__}: {str(exc)[:200]}")
                if rig is not None:
                    rig.teardown()
                rig = None
            out.append(r)
            log(f"  {case.name} run {len(out)}/{runs}: {'PASS' if r.passed else 'MISS'} {r.outcome} exit "
                f"{r.exit_code} final error (mrad) {fmt_errors(r.final_error)}"
                + (f" frozen {'/'.join(f'{s:.2f}' for s in r.freezes)} s" if r.freezes else "")
                + (f" result event {r.result_event}" if r.fault else "")
                + (f" fault: {r.fault.get('message', '')[:140]}" if r.fault else "") + (f" ({r.note})" if r.note else ""))
    finally:
        if rig is not None:
            rig.teardown()
    return out, rigs


def fmt_errors(errs: list[float]) -> str:
    return ",".join("nan" if e != e else f"{e * 1e3:.3g}" for e in errs) or "-"


def table(results: dict[str, tuple[list[Run], int]], specs: dict[str, Case]) -> str:
    rows = [("case", "runs", "result", "outcomes", "exit codes", "result evt", "sniffed |0x6064-0x607A| max per joint (mrad)")]
    for name, (runs, rigs) in results.items():
        outcomes = Counter(r.outcome for r in runs)
        codes = Counter(str(r.exit_code) for r in runs)
        faults = [r for r in runs if r.fault]
        per_joint = [max((r.final_error[j] for r in runs if len(r.final_error) > j and r.final_error[j] == r.final_error[j]),
                         default=float("nan")) for j in range(len(NODES))]
        passed = sum(r.passed for r in runs)
        rows.append((name, f"{len(runs)} ({rigs} rig{'s' if rigs != 1 else ''})",
                     f"{'PASS' if passed == len(runs) else 'MISS'} {passed}/{len(runs)}",
                     ", ".join(f"{k} {v}" for k, v in outcomes.items()),
                     ", ".join(f"{k}×{v}" for k, v in codes.items()),
                     f"{sum(r.result_event for r in faults)}/{len(faults)}" if faults else "-",
                     fmt_errors(per_joint)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    notes = [f"  {n} run {i + 1}: {r.note or r.outcome}" for n, (runs, _) in results.items()
             for i, r in enumerate(runs) if not r.passed]
    kinds = [f"  {n}: " + "; ".join(dict.fromkeys(f"{r.fault.get('kind')} node {r.fault.get('node')}: "
                                                  f"{r.fault.get('message', '')[:110]}" for r in runs if r.fault))
             for n, (runs, _) in results.items() if any(r.fault for r in runs)]
    return "\n".join(lines + (["", "faults (distinct):"] + kinds if kinds else [])
                     + (["", "misses:"] + notes if notes else []))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", action="append", choices=("normal", "freeze", "late", "weak"),
                    help="run only this case (repeatable; default all)")
    ap.add_argument("--runs", type=int, default=10, help="runs per case (default 10)")
    ap.add_argument("--runs-of", action="append", default=[], metavar="CASE=N", help="runs of one case")
    ap.add_argument("--model", choices=("twin", "kinematic"), default="twin",
                    help="axis model of sim-drives for freeze and late (default twin; normal and weak: twin)")
    ap.add_argument("--seed", type=int, default=19, help="seed of the freeze durations")
    ap.add_argument("--nice", type=int, default=0, metavar="N",
                    help="niceness added to every process of the cell (root: e.g. -10 on a host shared with "
                         "unrelated work; default 0)")
    ap.add_argument("--json", metavar="FILE", help="write every run as JSON")
    ap.add_argument("-q", "--quiet", action="store_true", help="only the table")
    args = ap.parse_args(argv)
    counts = {c: args.runs for c in (args.case or ("normal", "freeze", "late", "weak"))}
    for item in args.runs_of:
        name, _, n = item.partition("=")
        if name in counts:
            counts[name] = int(n)
    if any(n < 1 for n in counts.values()):
        ap.error("runs must be ≥ 1")
    log = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    fault_rig.CELL_NICENESS = args.nice
    if args.nice:  # this process too: its watcher stamps the end events the sniffed frames are cut at
        cell_preexec()
    specs = cases(args.model)
    results = {}
    for name, n in counts.items():
        log(f"{name} ({' '.join(specs[name].sim_args)}):")
        results[name] = run_case(specs[name], n, args.seed, log)
    print(table(results, specs), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({n: [r.__dict__ for r in runs] for n, (runs, _) in results.items()},
                                              indent=1, default=str))
    return 0 if all(r.passed for runs, _ in results.values() for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
