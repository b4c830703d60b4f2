"""Benchmark: does an open console cost the servo loop anything? And how fast does its live view update?

One simulated cell (``vsgate serve --sim-drives``, its own process, as ``./dev.sh console`` runs it) executes
the same joint motion (there and back, planned once, about 4 s each) ``--runs`` times without a console and
``--runs`` times with one, alternating (without, with, with, without, ...: both sides see the same drift of the
host's load). "With": ``vsgate console --frame-rate 20`` in its own process (as an operator runs it), connected
to the gateway, and the page open in headless Chromium (the system's), plotting live. "Without": no console
process, no page (no Zenoh subscriber of the state but the benchmark's client). Per run the gateway's own
statistics (its ``finished`` event): cycles, overruns and lateness (p50 / p99 / max, ms) of the servo loop;
with the console, the WebSocket frames and plot redraws per second the page made. Prints both side by side.
No assertion: this host is shared and stalls (compare the two columns, not absolute numbers).

    .venv/bin/python tools/bench_console.py [--runs 4] [--scale 0.12] [--sim-model twin|kinematic] [--console-nice N]
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vsgate.console.cell import SimCell  # noqa: E402
from vsgate.gateway.client import Client, GatewayError  # noqa: E402

DELTA = np.array([0.8, -0.3, 0.4, 0.6, -0.5, 0.8])
FRAME_RATE = 20.0


def plan_twice(client: Client, request: dict, attempts: int = 10) -> dict:
    """The gateway's plan of ``request``, asked again when planning timed out (a loaded host)."""
    for n in range(attempts):
        try:
            return client.plan(request)
        except GatewayError as exc:
            if n == attempts - 1 or "took longer" not in str(exc):
                raise
    raise AssertionError("unreachable")


def plans(client: Client, q0: np.ndarray, scale: float) -> dict[bool, dict]:
    """The two motions, planned once (planning stays out of the measured runs): there (False) and back (True)."""
    out = {}
    for back in (False, True):
        a, b = (q0 + DELTA, q0) if back else (q0, q0 + DELTA)
        out[back] = plan_twice(client, {"path": {"kind": "joint", "waypoints": [a.tolist(), b.tolist()]},
                                        "grid": 300, "limits": {"velocity_scale": scale, "acceleration_scale": scale}})
    return out


def motion(client: Client, plan: dict) -> dict:
    """Execute one planned motion; the gateway's statistics of it."""
    end = client.execute_and_wait(plan_id=plan["plan_id"], approach=True)
    if end["event"] != "finished":
        if client.next_state(5.0)["status"] != "enabled":
            client.enable()
        return {"event": end["event"], "cycles": 0, "overruns": 0, "p50": float("nan"), "p99": float("nan"),
                "max": float("nan")}
    s = end["statistics"]
    return {"event": "finished", "cycles": s["cycles"], "overruns": s["overruns"], "p50": 1e3 * s["lateness_p50"],
            "p99": 1e3 * s["lateness_p99"], "max": 1e3 * s["lateness_max"], "realtime": s["realtime"],
            "period": s["period"]}


class ConsoleProcess:
    """``vsgate console --connect ENDPOINT --port 0 --frame-rate 20`` in its own process; :attr:`url` once up."""

    def __init__(self, endpoint: str, nice: int | None):
        extra = [] if nice is None else ["--nice", str(nice)]
        self.proc = subprocess.Popen([sys.executable, "-m", "vsgate.cli", "console", "--connect", endpoint,
                                      "--port", "0", "--frame-rate", str(FRAME_RATE), *extra],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.url: str | None = None
        self.lines: list[str] = []
        up = threading.Event()

        def pump() -> None:
            for line in self.proc.stdout:
                self.lines.append(line.rstrip())
                if " open http" in line:
                    self.url = line.split(" open ", 1)[1].strip()
                    up.set()
        threading.Thread(target=pump, daemon=True).start()
        if not up.wait(60):
            self.close()
            raise RuntimeError("the console did not start:\n" + "\n".join(self.lines[-10:]))

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def with_console(browser, endpoint: str, client: Client, plan: dict, nice: int | None) -> tuple[dict, dict]:
    """One motion with the console process up and its page open and plotting; (statistics, page rates)."""
    console = ConsoleProcess(endpoint, nice)
    try:
        page = browser.new_page(viewport={"width": 1500, "height": 1400})
        page.goto(console.url)
        page.wait_for_function("window.vsgateConsole && vsgateConsole.states > 0", timeout=60_000)
        time.sleep(1.0)  # the page settled (first frames, the plots drawn once): measure its steady state
        # frames counted between two frame arrivals (the page's own times of them), so the rate is not off by
        # the fraction of a frame period a probe falls between frames
        probe = ("[vsgateConsole.frames, vsgateConsole.states, vsgateConsole.draws || 0, "
                 "vsgateConsole.lastFrameAt, performance.now()]")
        f0, s0, d0, a0, t0 = page.evaluate(probe)
        row = motion(client, plan)
        f1, s1, d1, a1, t1 = page.evaluate(probe)
        page.close()
    finally:
        console.close()
    dt = (t1 - t0) / 1e3
    return row, {"frames": (f1 - f0) / ((a1 - a0) / 1e3), "states": (s1 - s0) / dt, "draws": (d1 - d0) / dt}


def fmt(r: dict) -> str:
    return (f"{r['overruns']:>4} of {r['cycles']:>5}  {r['p50']:5.2f} {r['p99']:6.2f} {r['max']:6.2f}"
            + ("" if r["event"] == "finished" else f" ({r['event']})"))


def report(rows: dict, rates: list[dict], args, period: float, realtime: bool) -> None:
    print(f"servo loop of a ur10 gateway ({args.sim_model} sim drives, its own process, servo period "
          f"{1e3 * period:g} ms, SCHED_FIFO {'on' if realtime else 'off'}; overrun: a cycle started > 10 % of a "
          f"period late), {args.runs} runs each side, alternating;")
    nice = "its default niceness" if args.console_nice is None else f"--nice {args.console_nice}"
    print(f"with: vsgate console --frame-rate {FRAME_RATE:g} in its own process ({nice}), the page open in "
          "headless Chromium (normal priority, on the gateway's host)")
    print(f"{'run':>4} | {'without console':^35} | {'with console open, plotting':^35} | page per s")
    print(f"{'':>4} | {'overruns cycles  late p50 p99  max':>35} | {'overruns cycles  late p50 p99  max':>35} |"
          " frames states draws")
    for i, (a, b) in enumerate(zip(rows["without"], rows["with"])):
        r = rates[i]
        print(f"{i + 1:>4} | {fmt(a):>35} | {fmt(b):>35} | {r['frames']:6.1f} {r['states']:6.1f} {r['draws']:5.1f}")
    for side in ("without", "with"):
        done = [r for r in rows[side] if r["event"] == "finished"]
        ov, cyc = sum(r["overruns"] for r in done), sum(r["cycles"] for r in done)
        print(f"{side:>8} console: {ov} overruns in {cyc} cycles ({100 * ov / max(cyc, 1):.2f} %), "
              f"median per run {statistics.median([r['overruns'] for r in done]) if done else float('nan'):g}; "
              f"lateness median of the runs' p50 {statistics.median([r['p50'] for r in done]):.3f} ms, "
              f"p99 {statistics.median([r['p99'] for r in done]):.3f} ms, worst max "
              f"{max(r['max'] for r in done):.2f} ms; runs not finished: {len(rows[side]) - len(done)}")
    print(f"live view: {statistics.median(r['frames'] for r in rates):.1f} WebSocket frames/s, "
          f"{statistics.median(r['states'] for r in rates):.1f} state messages/s, "
          f"{statistics.median(r['draws'] for r in rates):.1f} plot redraws/s reaching the page (medians)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=4, help="runs per side (default 4)")
    ap.add_argument("--scale", type=float, default=0.12, help="velocity and acceleration scale of the motion "
                                                                "(default 0.12: about 4 s)")
    ap.add_argument("--sim-model", choices=("twin", "kinematic"), default="kinematic")
    ap.add_argument("--console-nice", type=int, help="the console's --nice (default: its own default)")
    args = ap.parse_args()
    chromium = os.environ.get("VSGATE_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        print("bench_console: no Chromium (tools/install_browser.sh installs it)", file=sys.stderr)
        return 1
    from playwright.sync_api import sync_playwright

    rows: dict[str, list[dict]] = {"without": [], "with": []}
    rates: list[dict] = []
    cell = SimCell("ur10", sim_model=args.sim_model, extra_args=("--no-record",)).start(timeout=600)  # a loaded host
    with cell, Client("ur10", connect=[cell.endpoint], timeout=120) as client, sync_playwright() as pw:
        client.wait_alive(30)
        client.enable()
        q0 = np.asarray(client.next_state(5.0)["q"])
        planned = plans(client, q0, args.scale)
        motion(client, planned[False])  # warm-up, not counted
        back = True
        browser = pw.chromium.launch(executable_path=chromium, headless=True, args=["--no-sandbox"])
        try:
            for i in range(args.runs):
                for side in (("without", "with") if i % 2 == 0 else ("with", "without")):
                    if side == "without":
                        rows["without"].append(motion(client, planned[back]))
                    else:
                        row, rate = with_console(browser, cell.endpoint, client, planned[back], args.console_nice)
                        rows["with"].append(row)
                        rates.append(rate)
                    back = not back
        finally:
            browser.close()
    done = [r for r in rows["without"] + rows["with"] if r["event"] == "finished"]
    report(rows, rates, args, done[0]["period"] if done else float("nan"), bool(done and done[0]["realtime"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
