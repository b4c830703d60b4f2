"""Benchmark of the physical twin (drivers.sim.twin): following error, torque honesty, CPU cost.

    .venv/bin/python tools/bench_twin.py

Drives the twin directly with vsgate's servo samples, one latch per servo period (what the CSP cycle
does at each SYNC), and measures the following error as a drive defines it (0x60F4: the interpolated
position demand minus the actual position, at every SYNC), in mrad at the joint.
Nothing here is timed as a pass/fail test; the numbers are printed.
"""
from __future__ import annotations

import time

import numpy as np

import vsgate
from drivers.sim.twin import TwinOptions, twin_for_profile
from vsgate.commands.demo import PAPER_PATHS, demo_requests
from vsgate.profile import load_profile

UR10_PATHS = [
    [[0.0, -1.57, 1.57, 0.0, 1.57, 0.0], [1.0, -1.0, 1.0, 0.5, 1.0, 0.5], [2.0, -1.5, 0.5, -0.5, 1.5, 1.0]],
]


def cases() -> list[tuple[str, dict]]:
    out = [(f"paper-arm {name}", {"profile": "paper-arm", "path": path, "grid": 1000})
           for name, path in PAPER_PATHS.items()]
    ur10 = load_profile("ur10")
    out += [(f"ur10 {label}", req) for label, req in demo_requests(ur10, 1000)]
    out += [("ur10 example joint path", {"profile": "ur10", "grid": 1000,
                                          "path": {"kind": "joint", "waypoints": UR10_PATHS[0]}})]
    return out


def run(profile, samples, options: TwinOptions) -> dict:
    """Peak |0x60F4| (rad, per joint), saturation time (s, per joint), CPU s per period."""
    q = samples.q
    twin = twin_for_profile(profile, q[0], options)
    n, period = profile.dof, profile.servo_period
    peak = np.zeros(n)
    axes = [twin.axis(j) for j in range(n)]
    cpu = 0.0
    counts = [[a._counts(x) for x in q[:, j]] for j, a in enumerate(axes)]
    hold = int(round(0.2 / period))  # 0.2 s at rest after the end
    for k in range(len(q) + hold):
        kk = min(k, len(q) - 1)
        t0 = time.thread_time()
        for j, axis in enumerate(axes):
            axis.track(counts[j][kk], period)
        cpu += time.thread_time() - t0
        d = twin.dynamics
        demand = np.array([s.demand() for s in twin.servos])
        peak = np.maximum(peak, np.abs(demand - d.q))
    return {"peak": peak, "saturation": twin.saturation_seconds.copy(), "cpu": cpu / (len(q) + hold)}


def main() -> None:
    print("following error 0x60F4 (interpolated demand - actual), peak over joints, mrad; 4 ms servo period")
    print(f"{'case':34s} {'duration s':>10s} {'with FF':>9s} {'without FF':>11s} {'CPU/period ms':>14s} {'of 4 ms':>8s}")
    for label, req in cases():
        plan = vsgate.plan(req)
        profile = load_profile(req["profile"])
        s = plan.sample()
        ff = run(profile, s, TwinOptions())
        noff = run(profile, s, TwinOptions(feed_forward=False))
        print(f"{label:34s} {plan.duration:10.3f} {1e3 * ff['peak'].max():9.3f} {1e3 * noff['peak'].max():11.3f} "
              f"{1e3 * ff['cpu']:14.3f} {ff['cpu'] / profile.servo_period:8.1%}")
    print()
    print("torque honesty: motor torque limits 0.77 x the profile's")
    for label, req in cases():
        profile = load_profile(req["profile"])
        full = vsgate.plan(req).sample()
        scaled = vsgate.plan({**req, "limits": {"torque_scale": 0.77}}).sample()
        weak = TwinOptions(motor_torque_scale=0.77)
        a, b = run(profile, full, weak), run(profile, scaled, weak)
        ratio = a["peak"].max() / max(b["peak"].max(), 1e-12)
        print(f"{label:34s} full limits: peak {1e3 * a['peak'].max():8.3f} mrad, saturated s per joint "
              f"{np.round(a['saturation'], 3).tolist()}")
        print(f"{'':34s} torque_scale 0.77: peak {1e3 * b['peak'].max():8.3f} mrad, saturated s per joint "
              f"{np.round(b['saturation'], 3).tolist()}; ratio {ratio:.1f} ({'PASS' if ratio >= 10 else 'MISS'} >= 10)")


if __name__ == "__main__":
    main()
