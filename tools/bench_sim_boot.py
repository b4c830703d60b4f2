"""Benchmark: does ``vsgate serve`` boot (and enable) against ``vsgate sim-drives`` every time?

    .venv/bin/python tools/bench_sim_boot.py                  # 20 boots against the twin, then 5 kinematic
    .venv/bin/python tools/bench_sim_boot.py --runs 5 --model twin

Each run starts fresh processes on loopback (a python-can-remote bus server, ``vsgate sim-drives --model M``,
``vsgate serve``), waits for serve's ready line (boot: every drive configured by SDO), sends ``enable`` as a
client does, and records how long each took, whether it worked, why not (serve's last error line), and
what the simulated drives said about their lag (their WARNING lines: ``not real time`` and the stale SYNCs
dropped). Prints one line per run and the totals against the issue's target (20 of 20 boots with the twin).
Nothing is asserted on time.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools.fault_rig import Rig  # noqa: E402

TARGET = 20


def last_error(text: str) -> str:
    """The last line of a process's stderr that names an error (or its last line)."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    for line in reversed(lines):
        if any(w in line for w in ("Error", "error", "refused", "timed out", "no answer", "not ")):
            return line.strip()[-240:]
    return lines[-1].strip()[-240:] if lines else ""


def start_gateway(rig: Rig, fifo: bool) -> None:
    """``rig.start_gateway``, with ``fifo``: serve's threads at SCHED_FIFO from its start (set on its main
    thread at once, inherited by every thread it makes: what the gateway would do for its master's
    notifier; its planner processes inherit it too, so this is an experiment, not a setting)."""
    if not fifo:
        rig.start_gateway()
        return
    from drivers.realtime import MASTER_NOTIFIER_PRIORITY, process_realtime
    from tools.fault_rig import Proc

    rig.gateway = Proc("serve", [sys.executable, "-m", "vsgate.cli", "serve", "--profile", rig.profile, "--can",
                                 rig.spec, "--listen", rig.endpoint, "--name", rig.robot, "--plan-processes",
                                 str(rig.plan_processes), "--no-record"], rig.log_dir)
    process_realtime(rig.gateway.pid, MASTER_NOTIFIER_PRIORITY)
    rig._remember(rig.gateway.pid, "serve")
    rig.gateway.wait_line("ready on", 90)
    rig.track()


def one_boot(model: str, gateway_fifo: bool = False) -> dict:
    """One fresh rig: boot and enable; times in s."""
    rig = Rig("ur10", sim_args=("--model", model), bus_realtime=True)
    out: dict = {"booted": False, "enabled": False}
    try:
        try:
            rig.start_bus()
            rig.start_sim()
        except Exception as exc:  # noqa: BLE001 - the cell itself did not come up (a loaded host): say so
            out["error"] = f"before serve: {type(exc).__name__}: {str(exc)[:200]}"
            return out
        t0 = time.monotonic()
        try:
            start_gateway(rig, gateway_fifo)
            out["booted"], out["boot_s"] = True, time.monotonic() - t0
            rig.start_watcher()
            t1 = time.monotonic()
            reply = rig.enable()
            out["enabled"], out["enable_s"] = bool(reply.get("enabled")), time.monotonic() - t1
            if not out["enabled"]:
                out["error"] = f"enable answered: {str(reply)[:300]}"
        except Exception as exc:  # noqa: BLE001 - a failed boot is the figure, with its reason
            out["error"] = f"{type(exc).__name__}: {str(exc)[:200]}"
            if rig.gateway is not None:
                out["serve_said"] = last_error(rig.gateway.stderr_tail(4000))
    finally:
        if rig.sim is not None:
            sim_log = rig.sim.stderr_tail(20000)
            out["sim_lag_warnings"] = sim_log.count("not real time")
            out["sim_dropped_lines"] = [ln for ln in sim_log.splitlines() if "not real time" in ln][-1:]
        rig.teardown()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=TARGET, help=f"boots against the twin (default {TARGET})")
    ap.add_argument("--kinematic-runs", type=int, default=5, help="boots against the kinematic drives (default 5)")
    ap.add_argument("--model", choices=("twin", "kinematic"), default=None, help="only this model, --runs times")
    ap.add_argument("--nice", type=int, default=0, metavar="N",
                    help="niceness added to every process of the cell (root: e.g. -10 on a shared host; default 0)")
    ap.add_argument("--gateway-fifo", action="store_true",
                    help="experiment: serve's threads at SCHED_FIFO 75 from its start (see start_gateway)")
    args = ap.parse_args(argv)
    import tools.fault_rig as fault_rig

    fault_rig.CELL_NICENESS = args.nice
    plan = [(args.model, args.runs)] if args.model else [("twin", args.runs), ("kinematic", args.kinematic_runs)]
    for model, runs in plan:
        ok_boot = ok_enable = 0
        boots = []
        for i in range(runs):
            r = one_boot(model, args.gateway_fifo)
            ok_boot += r["booted"]
            ok_enable += r["enabled"]
            if "boot_s" in r:
                boots.append(r["boot_s"])
            detail = (f"boot {r.get('boot_s', float('nan')):.2f} s, enable {r.get('enable_s', float('nan')):.2f} s"
                      if r["enabled"] else f"FAILED: {r.get('error')} | serve: {r.get('serve_said', '')}")
            print(f"{model:9s} run {i + 1:2d}/{runs}: booted {r['booted']}, enabled {r['enabled']}; {detail}; "
                  f"sim lag warnings {r.get('sim_lag_warnings', 0)} {' '.join(r.get('sim_dropped_lines', []))}",
                  flush=True)
        if not runs:
            continue
        spread = f", boot {min(boots):.2f}-{max(boots):.2f} s" if boots else ""
        verdict = "" if model != "twin" else f" (target {runs} of {runs}: {'PASS' if ok_enable == runs else 'MISS'})"
        print(f"{model}{' (serve at SCHED_FIFO)' if args.gateway_fifo else ''}: booted {ok_boot} of {runs}, enabled {ok_enable} of {runs}{spread}{verdict}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
