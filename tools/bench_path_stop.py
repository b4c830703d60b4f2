"""Benchmark of the stop along the path and the speed override as deployed, under planning load (issue #19 item 3).

    .venv/bin/python tools/bench_path_stop.py [--quick] [--clients 8] [--seed 1] [--json out.json]

Three processes as deployed (``vsgate serve`` with its planner and re-timing processes, ``vsgate sim-drives``,
a python-can-remote bus server: tools/fault_rig.py), a warm Python Zenoh client asking for path stops at random
instants, and ``--clients`` client processes planning at full rate meanwhile (each: plan, answer, plan again):

- 10 stops in a long joint move, 5 during approach moves (``"approach": true`` from a far start), 5 in the
  UR10 pick-and-place program (blends, an arc, exact stops); ``--quick``: 4, 2 and 2. After each stop the
  motion is resumed to its end (so resume runs too).
- per stop, from the reply: ``start_cycle`` (the cycle after the request in which the first re-timed setpoint
  went out: 1 = the next cycle) and ``mode`` (a quick stop instead counts as a miss); the stopping distance
  measured from the request (``s_stop`` − ``s_request``: the state of the sample the loop had sent when the
  request came) against the minimum the limits allow from that state
  (:func:`vsgate.planner.retiming.retime.reference_stopping_distance`, computed here from the leg's own plan).
- overrides 100 % → 10 % → 100 % in long moves: the cycle in which each took effect, from the reply's
  ``effect_cycle``: the loop's sample counter at the request against the first setpoint that differs from the
  samples the loop would have sent without the override (1 = the next cycle), and how the first part was made
  (``stop table``: a slower override's first part is the stop from the table, taken by the loop thread;
  ``computed``: by the re-timing process).

Printed: every stop and override, then the target's verdicts. Wall-clock figures come from the replies and
this machine; nothing here is a test.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import random
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

import vsgate  # noqa: E402
from vsgate.gateway.client import Client, GatewayError  # noqa: E402
from vsgate.planner.planning import cached_profile  # noqa: E402
from vsgate.planner.retiming.retime import Retimer, reference_stopping_distance  # noqa: E402
from vsgate.planner.retiming.retime_data import RetimeData  # noqa: E402
from vsgate.profile import load_profile  # noqa: E402

PROGRAM = json.loads((ROOT / "examples" / "ur10-pick-place.json").read_text())
SCALE = {"velocity_scale": 0.6, "acceleration_scale": 0.6}


def joint_request(q0, q1, grid: int = 300) -> dict:
    return {"profile": "ur10", "path": {"kind": "joint", "waypoints": [list(map(float, q0)), list(map(float, q1))]},
            "grid": grid, "limits": dict(SCALE)}


def approach_request(request: dict, q_actual, q_start) -> dict:
    """The approach move the gateway plans for ``request`` (Gateway._plan_approach)."""
    out = {"profile": "ur10", "path": {"kind": "joint", "waypoints": [list(map(float, q_actual)),
                                                                      list(map(float, q_start))]}}
    for key in ("limits", "servo_period", "grid", "override"):
        if key in request:
            out[key] = request[key]
    return out


# --------------------------------------------------------------------------- planning load
def planning_client(endpoint: str, stop, counter, seed: int) -> None:
    """A client process planning at full rate (joint moves and the program) until ``stop`` is set; at niceness
    +10: clients are not on the gateway's host in a cell, here they share its two cores, and what loads the
    gateway is the planning they ask for (its planner processes), not their own imports and JSON."""
    import os

    os.nice(10)
    rng = np.random.default_rng(seed)
    client = Client("ur10", connect=[endpoint], timeout=30)
    home = np.array(PROGRAM["path"]["start"])
    try:
        while not stop.is_set():
            request = PROGRAM if rng.random() < 0.3 else joint_request(home, home + rng.uniform(-0.8, 0.8, 6))
            try:
                client.plan(request)
                with counter.get_lock():
                    counter.value += 1
            except GatewayError:
                time.sleep(0.01)
    finally:
        client.close()


# --------------------------------------------------------------------------- one stop
class Bench:
    def __init__(self, rig, rng: random.Random):
        self.rig = rig
        self.w = rig.watcher
        self.rng = rng
        self.period = load_profile("ur10").servo_period
        self._retimers: dict[str, Retimer] = {}

    def retimer(self, request: dict) -> Retimer:
        key = json.dumps(request, sort_keys=True)
        if key not in self._retimers:
            plan = vsgate.plan(request)
            self._retimers[key] = Retimer(RetimeData.from_plan(plan), cached_profile("ur10").model)
        return self._retimers[key]

    def q(self) -> np.ndarray:
        return np.asarray(self.rig.current_q())

    def run_stop(self, kind: str, request: dict, approach: bool, window: tuple[float, float]) -> dict:
        """Execute, stop at a random instant of ``window`` (s from the execute reply), resume to the end."""
        self.rig.settle()
        q_actual = self.q()
        accepted = self.w.query("execute", {"request": request, "approach": approach}, timeout=60)
        lead = (accepted.get("approach") or {}).get("duration", 0.0)
        lo, hi = window
        delay = self.rng.uniform(lo, hi) * (lead if kind == "approach" else accepted["duration"] - lead) + \
            (0.0 if kind == "approach" else lead)
        time.sleep(delay)
        reply = self.w.query("stop", {"mode": "path"}, timeout=60)
        out = {"kind": kind, "mode": reply.get("mode"), "start_cycle": reply.get("start_cycle"),
               "message": reply.get("message"), "leg": reply.get("leg"), "at": delay}
        if reply.get("mode") == "path" and "s_request" in reply:
            if accepted.get("approach") and reply["leg"] == 0:  # the approach move the gateway planned
                plan = vsgate.plan(request)
                leg_request = approach_request(request, q_actual, plan.samples.q[0])
            else:
                leg_request = request
            minimum = reference_stopping_distance(self.retimer(leg_request), reply["s_request"], reply["sd_request"])
            out.update(distance=reply["s_stop"] - reply["s_request"], minimum=minimum,
                       excess=(reply["s_stop"] - reply["s_request"]) / minimum - 1 if minimum > 0 else 0.0)
        try:
            if reply.get("resumable"):
                resumed = self.w.query("resume", {}, timeout=60)
                self.wait_end(resumed["execution_id"], 60)
            elif reply.get("mode") == "quick":
                self.w.query("enable", timeout=20)
        except GatewayError as exc:  # a fault of the loaded host (lost SYNC, heartbeat): noted, enabled again
            out["after"] = str(exc)
            self.recover()
        return out

    def recover(self) -> None:
        for _ in range(5):
            try:
                self.w.query("enable", timeout=20)
                return
            except GatewayError:
                time.sleep(2.0)

    def wait_end(self, execution_id: str, timeout: float) -> dict | None:
        got = self.w.wait_event(lambda e: e.get("execution_id") == execution_id and
                                e.get("event") in ("finished", "stopped", "fault"), timeout)
        return None if got is None else got[1]

    def run_override(self, request: dict) -> dict:
        self.rig.settle()
        accepted = self.w.query("execute", {"request": request}, timeout=60)
        time.sleep(self.rng.uniform(0.15, 0.3) * accepted["duration"])
        down = self.w.query("override", {"factor": 0.1}, timeout=60)
        time.sleep(0.3)
        up = self.w.query("override", {"factor": 1.0}, timeout=60)
        end = self.wait_end(accepted["execution_id"], 120)
        return {"down": down.get("effect_cycle", down.get("start_cycle")),
                "up": up.get("effect_cycle", up.get("start_cycle")),
                "down_first": down.get("first_part_kind", "computed"), "up_first": up.get("first_part_kind", "computed"),
                "end": None if end is None else end.get("event")}


def one_case(bench: Bench, kind: str, home: np.ndarray, sign: float) -> dict:
    """One stop: in a long joint move (from where the arm is to far away or home), during an approach move,
    or in the program (after an approach when the arm is elsewhere)."""
    if kind == "long":
        q = bench.q()
        target = far_target(home, sign) if np.max(np.abs(q - home)) < 0.3 else home
        return bench.run_stop("long", joint_request(q, target), False, (0.1, 0.9))
    if kind == "approach":
        a = far_target(home, 0.6 * sign)
        return bench.run_stop("approach", joint_request(a, a + np.array([0.2, 0.1, -0.1, 0.1, 0.1, 0.1])),
                              True, (0.1, 0.9))
    return bench.run_stop("program", PROGRAM, True, (0.05, 0.95))


def far_target(q: np.ndarray, sign: float) -> np.ndarray:
    return q + sign * np.array([1.4, -0.5, 0.7, 0.9, -0.8, 1.2])


class InprocRig:
    """``--inproc``: the gateway (planner and re-timing processes as deployed) and its simulated drives in this
    process, for a host too loaded for the three-process rig to boot; the same interface as fault_rig.Rig here."""

    def __init__(self):
        import secrets

        from fault_rig import Watcher
        from vsgate.gateway.config import ZenohSettings, build_config, free_port, loopback_endpoint
        from vsgate.gateway.motion_control.loop_motion import open_drive_side
        from vsgate.gateway.service import Gateway, GatewayOptions

        profile = load_profile("ur10")
        self.motion = open_drive_side(profile, f"virtual:bench-stop-{secrets.token_hex(4)}", sim_drives=True)
        port = free_port()
        self.endpoint = loopback_endpoint(port)
        self.gateway = Gateway(build_config(ZenohSettings(listen=(self.endpoint,), loopback_only=True)), profile,
                               self.motion, GatewayOptions(robot="ur10", plan_processes=1))
        self.gateway.start()
        self.gateway.wait_planners_warm(60)
        self.watcher = Watcher("ur10", self.endpoint)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.watcher.close()
        self.gateway.close()

    def start(self):
        self.enable()

    def enable(self):
        return self.watcher.query("enable", timeout=20)

    def settle(self) -> None:
        st = self.watcher.wait_state(lambda s: self.watcher.state_time > time.time() - 0.1, 5)
        if st is not None and (st.get("cause") is not None or not st.get("enabled")):
            self.enable()

    def current_q(self, timeout: float = 5.0) -> list[float]:
        after = time.time()
        st = self.watcher.wait_state(lambda s: self.watcher.state_time > after, timeout)
        return st["q"]


def start_rig(rig, tries: int = 10) -> None:
    """Start the three processes and enable (again after an SDO timeout: a loaded host)."""
    if not isinstance(rig, InprocRig):
        for step in (rig.start_bus, rig.start_sim, rig.start_gateway, rig.start_sniffer, rig.start_watcher):
            step()
    for attempt in range(tries):
        try:
            rig.enable()
            return
        except GatewayError as exc:
            print(f"  enable failed ({exc}); again", flush=True)
            time.sleep(3.0)
    rig.enable()


def campaign(args) -> dict:
    from fault_rig import Rig as ProcRig

    rng = random.Random(args.seed)
    n_long, n_approach, n_program = (4, 2, 2) if args.quick else (10, 5, 5)
    if args.overrides_only:
        n_long = n_approach = n_program = 0
    out = {"stops": [], "overrides": [], "plans": 0}
    with (InprocRig() if args.inproc else ProcRig("ur10", robot="ur10", plan_processes=1,
                                                  sim_args=("--model", "kinematic"))) as rig:
        start_rig(rig)
        bench = Bench(rig, rng)
        ctx = multiprocessing.get_context("spawn")
        stop, counter = ctx.Event(), ctx.Value("i", 0)
        clients = [ctx.Process(target=planning_client, args=(rig.endpoint, stop, counter, i), daemon=True)
                   for i in range(args.clients)]
        for p in clients:
            p.start()
        time.sleep(2.0)  # the clients connected and planning
        t0 = time.monotonic()
        try:
            home = np.array(PROGRAM["path"]["start"])
            sign = 1.0
            plan_of = []
            plan_of += [("long", None)] * n_long + [("approach", None)] * n_approach + [("program", None)] * n_program
            rng.shuffle(plan_of)
            for kind, _ in plan_of:
                try:
                    result = one_case(bench, kind, home, sign)
                except GatewayError as exc:
                    print(f"  {kind:8s} refused or faulted: {exc}", flush=True)
                    out["stops"].append({"kind": kind, "mode": "fault", "start_cycle": None, "message": str(exc),
                                         "at": 0.0})
                    bench.recover()
                    continue
                sign = -sign
                out["stops"].append(result)
                if "after" in result:
                    print(f"    (afterwards: {result['after']})", flush=True)
                print(f"  {result['kind']:8s} stop at {result['at']:.2f} s: {result['mode']}, start cycle "
                      f"{result['start_cycle']}" + (f", stopping distance {result['distance']:.5f} vs minimum "
                                                    f"{result['minimum']:.5f} ({result['excess'] * 100:+.2f} %)"
                                                    if "distance" in result else f" ({result.get('message')})"),
                      flush=True)
            for _ in range(args.overrides or (2 if args.quick else 3)):
                q = bench.q()
                target = far_target(home, sign) if np.max(np.abs(q - home)) < 0.3 else home
                sign = -sign
                try:
                    ov = bench.run_override(joint_request(q, target))
                except GatewayError as exc:
                    print(f"  override refused or faulted: {exc}", flush=True)
                    ov = {"down": None, "up": None, "end": str(exc)}
                    bench.recover()
                out["overrides"].append(ov)
                print(f"  override 100 % -> 10 % -> 100 %: took effect in cycles {ov['down']} "
                      f"({ov.get('down_first')}) and {ov['up']} ({ov.get('up_first')}); end {ov['end']}", flush=True)
        finally:
            stop.set()
            out["plans"] = counter.value
            out["seconds"] = time.monotonic() - t0
            for p in clients:
                p.join(10)
                if p.is_alive():
                    p.kill()
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="8 stops and 2 overrides instead of 20 and 3")
    parser.add_argument("--clients", type=int, default=8, help="client processes planning at full rate")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", help="write the figures here too")
    parser.add_argument("--overrides", type=int, default=0, help="overrides (default 3, --quick 2)")
    parser.add_argument("--overrides-only", action="store_true", help="no stops, only the overrides")
    parser.add_argument("--inproc", action="store_true",
                        help="gateway and simulated drives in this process (a host too loaded for three processes)")
    args = parser.parse_args(argv)
    print(f"Path stops as deployed (vsgate serve + sim-drives kinematic + bus server, over Zenoh), "
          f"{args.clients} clients planning at full rate")
    out = campaign(args)
    stops = out["stops"]
    cycles = [s["start_cycle"] if s["mode"] == "path" else None for s in stops]
    handed = [c for c in cycles if c is not None]
    next_cycle = sum(1 for c in handed if c <= 1)
    within3 = sum(1 for c in handed if c <= 3)
    excess = [s["excess"] for s in stops if "excess" in s]
    n = len(stops)
    print(f"Planning load: {out['plans']} plans answered in {out['seconds']:.0f} s "
          f"({out['plans'] / max(out['seconds'], 1e-9):.1f} per s)")
    print("Summary")
    need = n - 1 if n >= 20 else n
    print(f"  {'PASS' if next_cycle >= need else 'MISS'}  first re-timed setpoint <= 1 cycle after the request: "
          f"{next_cycle} of {n} (target >= {need}); start cycles {cycles}")
    print(f"  {'PASS' if within3 == n else 'MISS'}  <= 3 cycles: {within3} of {n} (quick stops: "
          f"{sum(1 for s in stops if s['mode'] == 'quick')})")
    worst = max(excess) if excess else float("nan")
    print(f"  {'PASS' if excess and worst <= 0.01 else 'MISS'}  stopping distance within 1 % of the minimum from the "
          f"request: worst {worst * 100:+.2f} % over {len(excess)} path stops")
    ov = [c for o in out["overrides"] for c in (o["down"], o["up"])]
    print(f"  {'PASS' if ov and all(c is not None and c <= 3 for c in ov) else 'MISS'}  override took effect within "
          f"3 cycles (first changed setpoint after the request, loop cycles): {ov}; ends "
          f"{[o['end'] for o in out['overrides']]}")
    for kind, key in (("slower (100 % -> 10 %)", "down"), ("faster (10 % -> 100 %)", "up")):
        cs = [o[key] for o in out["overrides"]]
        print(f"        {kind}: {cs}, first parts {[o.get(key + '_first') for o in out['overrides']]}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
