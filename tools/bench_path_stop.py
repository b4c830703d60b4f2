"""Benchmark of the stop along the path and the speed override (robot programs issue), numbers printed.

    .venv/bin/python tools/bench_path_stop.py [--runs 3] [--sim-model kinematic|twin]

Through the real stack: simulated CiA 402 drives on a python-can virtual bus in real time, the CiA 402 master
on canopen, the always-on servo loop, the gateway's drive side (LoopMotion) and its PathControl (the
re-timing data fetched as the gateway does, the re-timed rest spliced into the running motion). No Zenoh:
the figures are those of the drive side.

1. **Path stop from full speed on the paper's line** (paper-arm): at the sample of the highest path speed,
   a stop along the path, then the same run with the CiA 402 quick stop instead. Printed: the tool point's
   largest distance from the line during the stop, from the setpoints the gateway sent (path stop) and from
   the drives' own ramp (quick stop: each axis on its 0x6085 ramp, which the master sets to the joint's
   acceleration limit; taken from the drives' TPDO1 positions, and for reference from an ideal per-axis ramp
   from the state at the stop sample); the stopping distance along the path against the minimum the limits
   allow (:func:`vsgate.planner.retime.reference_stopping_distance`, a fine forward integration at the minimum
   admissible s̈); in which cycle after the request the first re-timed setpoint went out (1 = the next one),
   and how long the re-timing took.
2. **Override 100 % → 10 % → 100 %** during the paper line and during the ur10 pick-and-place program: the
   peak utilization of every sent sample (velocity, acceleration, torque: the spliced trajectory's own q̇, q̈,
   τ against the limits) and of the setpoints' finite differences, and whether the motion ended at the end.
"""
from __future__ import annotations

import argparse
import json
import secrets
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

import vsgate  # noqa: E402
from drivers.cia402_objects import TPDO1_STRUCT  # noqa: E402
from vsgate.commands.demo import PAPER_PATHS  # noqa: E402
from vsgate.gateway.loop_motion import LoopMotion  # noqa: E402
from vsgate.gateway.path_control import Leg, PathControl  # noqa: E402
from vsgate.gateway.planner_pool import Planner  # noqa: E402
from vsgate.planner.retime import Retimer, reference_stopping_distance  # noqa: E402
from vsgate.planner.retime_data import RetimeData  # noqa: E402
from vsgate.profile import load_profile  # noqa: E402
from vsgate.streaming.session import DriveSession, RealTime  # noqa: E402

LINE = {"profile": "paper-arm", "path": PAPER_PATHS["line"], "grid": 1000}


class Rig:
    """Drive side of a gateway on simulated drives, with a PathControl, and a log of TPDO1 positions."""

    def __init__(self, profile, start_q, sim_model: str):
        self.profile = profile
        session = DriveSession(profile, f"virtual:bench-stop-{secrets.token_hex(4)}", RealTime(0.002),
                               sim_drives=True, sim_initial=np.asarray(start_q), sim_model=sim_model).open()
        self.motion = LoopMotion(session)
        self.planner = Planner(0)
        self.path = PathControl(profile, self.motion, processes=1)  # as the gateway: re-timing in its own process
        self.path.retimers.ping()  # warm, as it is by the time a gateway executes
        self.feedback: list[tuple[float, int, int]] = []
        self._nodes = {0x180 + d.node_id: j for j, d in enumerate(profile.drives)}
        session.master.add_listener(self._on_frame)

    def _on_frame(self, msg) -> None:
        j = self._nodes.get(msg.arbitration_id)
        if j is not None and len(msg.data) >= TPDO1_STRUCT.size:
            self.feedback.append((time.monotonic(), j, TPDO1_STRUCT.unpack(bytes(msg.data[:6]))[1]))

    def start(self, request: dict, execution_id: str):
        result = self.planner.plan(request)
        samples = result.servo_samples
        self.motion.start(execution_id, samples)
        self.path.begin(execution_id, [Leg(request, samples)])
        return samples

    def wait_sample(self, k: int, timeout: float = 20.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            run = self.motion.loop.motion
            if run is not None and run.sample >= k:
                return run
            time.sleep(0.0002)
        raise RuntimeError(f"sample {k} not reached")

    def latched(self, since: list[int]) -> np.ndarray:
        cols = [np.array([d.to_rad(c) for c in list(sim.latched_targets)[n:]])
                for d, sim, n in zip(self.profile.drives, self.motion.sim_arm.drives, since)]
        n = min(len(c) for c in cols)
        return np.stack([c[:n] for c in cols], axis=1)

    def positions_since(self, t0: float) -> np.ndarray:
        """Joint positions (rad) from the TPDO1 answers after t0, one row per complete set of six."""
        rows, cur = [], {}
        for t, j, counts in list(self.feedback):
            if t < t0:
                continue
            cur[j] = self.profile.drives[j].to_rad(counts)
            if len(cur) == self.profile.dof:
                rows.append([cur[i] for i in range(self.profile.dof)])
                cur = {}
        return np.array(rows)

    def since(self) -> list[int]:
        return [len(d.latched_targets) for d in self.motion.sim_arm.drives]

    def close(self) -> None:
        self.motion.close()
        self.path.close()


def local_retimer(request: dict) -> Retimer:
    """The request's Retimer in this process (for the reference figures)."""
    plan = vsgate.plan(request)
    return Retimer(RetimeData.from_plan(plan), plan.profile.model)


def tool_points(profile, q: np.ndarray) -> np.ndarray:
    model, data = profile.model, profile.model.createData()
    frame = model.getFrameId(profile.tool_frame)
    out = []
    for qk in q:
        pin.framesForwardKinematics(model, data, qk)
        out.append(data.oMf[frame].translation.copy())
    return np.array(out)


def line_deviation(profile, q: np.ndarray) -> float:
    """Largest distance (m) of the tool point from the paper's line over the joint positions q."""
    a, b = np.array(PAPER_PATHS["line"]["start"]), np.array(PAPER_PATHS["line"]["end"])
    d = (b - a) / np.linalg.norm(b - a)
    p = tool_points(profile, q) - a
    return float(np.max(np.linalg.norm(p - np.outer(p @ d, d), axis=1))) if len(q) else float("nan")


def ideal_quick_stop(samples, k: int, amax: np.ndarray, period: float) -> np.ndarray:
    """Each axis from (q, q̇) of sample k on its own ramp at amax (the 0x6085 the master writes) to rest."""
    q0, v0 = samples.q[k], samples.qd[k]
    t_stop = np.abs(v0) / amax
    t = np.arange(0.0, t_stop.max() + period, period / 4)[:, None]
    tt = np.minimum(t, t_stop)
    return q0 + v0 * tt - 0.5 * np.sign(v0) * amax * tt * tt


def stop_case(sim_model: str) -> dict:
    profile = load_profile("paper-arm")
    plan = vsgate.plan(LINE)
    k = int(np.argmax(plan.samples.sd))
    out = {}
    rig = Rig(profile, plan.samples.q[0], sim_model)
    try:
        rig.motion.enable()
        since = rig.since()
        samples = rig.start(LINE, "bench-path-stop")
        run = rig.wait_sample(k - 2)
        t_req = time.monotonic()
        reply = rig.path.path_stop()
        sent = rig.latched(since)
        start = reply["from_sample"]
        out["path"] = {"deviation_setpoints": line_deviation(profile, sent[start:]),
                       "deviation_actual": line_deviation(profile, rig.positions_since(t_req)),
                       "distance": reply["s_stop"] - reply["s_start"],
                       "minimum": reference_stopping_distance(local_retimer(LINE), reply["s_start"],
                                                              float(run.prepared.trajectory.sd[start])),
                       "start_cycle": reply["start_cycle"], "compute_ms": reply["compute_ms"],
                       "attempts": reply["attempts"]}
        rig.motion.enable()
    finally:
        rig.close()
    rig = Rig(profile, plan.samples.q[0], sim_model)
    try:
        rig.motion.enable()
        rig.start(LINE, "bench-quick-stop")
        run = rig.wait_sample(k - 2)
        t_req = time.monotonic()
        k_stop = run.sample
        rig.motion.stop(5.0)
        time.sleep(0.3)
        out["quick"] = {"deviation_actual": line_deviation(profile, rig.positions_since(t_req)),
                        "deviation_ideal": line_deviation(profile, ideal_quick_stop(
                            plan.samples, k_stop, profile.acceleration_limits, profile.servo_period))}
    finally:
        rig.close()
    return out


def deployed_stops(runs: int) -> list[dict]:
    """Path stops through ``vsgate serve`` over Zenoh, the drives in ``vsgate sim-drives`` and the bus in a
    python-can-remote server (three processes, as deployed: tools/fault_rig.py): the reply's start cycle and
    re-timing time, and the tool's deviation from the line from the RPDO1 targets a sniffer saw."""
    from fault_rig import RPDO1_BASE, SYNC_ID, Rig as ProcRig

    profile = load_profile("paper-arm")
    plan = vsgate.plan(LINE)
    k = int(np.argmax(plan.samples.sd))
    start = ",".join(f"{x:.9f}" for x in plan.samples.q[0])
    out = []
    with ProcRig("paper-arm", robot="paper-arm", sim_args=("--model", "kinematic", "--initial", start)) as rig:
        rig.start()
        w = rig.watcher
        for _ in range(runs):
            rig.settle()
            accepted = w.query("execute", {"request": LINE, "approach": True}, timeout=30)
            lead = accepted.get("approach") or {}
            time.sleep(lead.get("duration", 0.0) + (k - 3) * profile.servo_period)
            mark = rig.sniffer.mark()
            reply = w.query("stop", {"mode": "path"}, timeout=30)
            time.sleep(0.2)
            targets = _targets(rig.sniffer.since(mark), profile, RPDO1_BASE, SYNC_ID)
            out.append({"start_cycle": reply.get("start_cycle"), "compute_ms": reply.get("compute_ms"),
                        "mode": reply.get("mode"), "deviation": line_deviation(profile, targets)})
            w.query("resume", {}, timeout=30)
            time.sleep(plan.duration + 0.5)
    return out


def _targets(frames, profile, rpdo_base: int, sync_id: int) -> np.ndarray:
    """Joint targets (rad) of every cycle the frames hold (RPDO1 0x607A of each drive, latched by the SYNC)."""
    index = {rpdo_base + d.node_id: j for j, d in enumerate(profile.drives)}
    rows, cur = [], {}
    for f in frames:
        if f.id in index and len(f.data) >= 6:
            cur[index[f.id]] = profile.drives[index[f.id]].to_rad(int.from_bytes(f.data[2:6], "little", signed=True))
        elif f.id == sync_id and len(cur) == profile.dof:
            rows.append([cur[j] for j in range(profile.dof)])
    return np.array(rows)


def override_case(name: str, request: dict, sim_model: str) -> dict:
    profile = load_profile(request["profile"])
    plan = vsgate.plan(request)
    rig = Rig(profile, plan.samples.q[0], sim_model)
    try:
        rig.motion.enable()
        since = rig.since()
        samples = rig.start(request, f"bench-override-{name}")
        run = rig.wait_sample(len(samples) // 4)
        down = rig.path.override(0.1)
        time.sleep(max(0.3, 0.1 * samples.duration))
        up = rig.path.override(1.0)
        result = run.wait(60.0)
        traj = run.prepared.trajectory
        util = local_retimer(request).utilization(traj)
        sent = rig.latched(since)
        fd_v = np.abs(np.diff(sent, axis=0)) / profile.servo_period / profile.velocity_limits
        return {"peak": util.max(axis=0).tolist(), "peak_fd_velocity": float(fd_v.max()),
                "completed": bool(result is not None and result.completed),
                "end_error": float(np.abs(sent[-1] - plan.samples.q[-1]).max()),
                "planned": plan.duration, "executed": traj.duration, "splices": run.splices,
                "start_cycles": (down["start_cycle"], up["start_cycle"])}
    finally:
        rig.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--sim-model", choices=("kinematic", "twin"), default="kinematic")
    parser.add_argument("--json", help="write the figures here too")
    parser.add_argument("--deployed-runs", type=int, default=5, help="path stops through the three processes")
    args = parser.parse_args(argv)
    deployed = deployed_stops(args.deployed_runs) if args.deployed_runs else []
    stops = [stop_case(args.sim_model) for _ in range(args.runs)]
    program = json.loads((ROOT / "examples" / "ur10-pick-place.json").read_text())
    overrides = {name: override_case(name, req, args.sim_model)
                 for name, req in (("paper line", LINE), ("ur10 pick and place", program))}
    print(f"Path stop from full speed on the paper's line (paper-arm, N = 1000, {args.runs} runs, "
          f"sim drives {args.sim_model}, real time)")
    for i, s in enumerate(stops):
        p, q = s["path"], s["quick"]
        print(f"  run {i + 1}: path stop deviation {p['deviation_setpoints'] * 1e3:.4f} mm (setpoints), "
              f"{p['deviation_actual'] * 1e3:.3f} mm (drive feedback) | quick stop {q['deviation_actual'] * 1e3:.2f} mm "
              f"(drive feedback), {q['deviation_ideal'] * 1e3:.2f} mm (ideal per-axis 0x6085 ramps)")
        print(f"          stopping distance {p['distance'] * 1e3:.2f} mm vs minimum {p['minimum'] * 1e3:.2f} mm "
              f"({(p['distance'] / p['minimum'] - 1) * 100:+.2f} %); first re-timed setpoint in cycle "
              f"{p['start_cycle']} after the request ({p['attempts']} tries, re-timing {p['compute_ms']:.2f} ms)")
    if deployed:
        print(f"Path stop as deployed (vsgate serve + vsgate sim-drives kinematic + bus server, over Zenoh), "
              f"{len(deployed)} runs")
        for d in deployed:
            print(f"  {d['mode']} stop: first re-timed setpoint in cycle {d['start_cycle']} after the request "
                  f"(re-timing + hand-over {d['compute_ms']:.2f} ms); tool deviation from the line "
                  f"{d['deviation'] * 1e3:.4f} mm")
    print("Override 100 % -> 10 % -> 100 % during the motion")
    for name, o in overrides.items():
        print(f"  {name}: peak sampled utilization vel/acc/tor {o['peak'][0]:.5f} / {o['peak'][1]:.5f} / "
              f"{o['peak'][2]:.5f}, setpoint velocity (finite differences) {o['peak_fd_velocity']:.5f}; "
              f"completed {o['completed']}, end error {o['end_error']:.2e} rad; {o['planned']:.3f} s planned, "
              f"{o['executed']:.3f} s executed; first re-timed setpoints in cycles {o['start_cycles']}")
    worst_dev = max(s["path"]["deviation_setpoints"] for s in stops)
    worst_dist = max(abs(s["path"]["distance"] / s["path"]["minimum"] - 1) for s in stops)
    worst_util = max(max(o["peak"]) for o in overrides.values())
    print("Summary")
    for ok, text in ((worst_dev <= 1e-4, f"path stop tool deviation <= 0.1 mm: worst {worst_dev * 1e3:.4f} mm "
                      f"(quick stop: {min(s['quick']['deviation_actual'] for s in stops) * 1e3:.2f} mm at best)"),
                     (worst_dist <= 0.01, f"stopping distance within 1 % of the minimum: worst {worst_dist * 100:.2f} %"),
                     (worst_util <= 1.001 and all(o["completed"] for o in overrides.values()),
                      f"override 100-10-100 %: peak utilization <= 1.001 and the motion ends at its end: "
                      f"worst {worst_util:.5f}")):
        print(f"  {'PASS' if ok else 'MISS'}  {text}")
    if deployed:
        cycles = [d["start_cycle"] for d in deployed if d["start_cycle"] is not None]
        print(f"  {'PASS' if cycles and max(cycles) <= 1 else 'MISS'}  path stop started within one period "
              f"(first re-timed setpoint in the next cycle) as deployed: cycles {cycles}")
    if args.json:
        Path(args.json).write_text(json.dumps({"stops": stops, "overrides": overrides, "deployed": deployed},
                                              indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
