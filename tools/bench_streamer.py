"""Benchmark of the CSP servo loop with six simulated drives on the in-process virtual bus.

Three measurements, all in one run so that they share the machine's state:

1. throughput: the loop paced only by the drives' answers (manual clock; after each SYNC it waits for
   the six TPDO1, then goes on): cycles/s and CAN frames/s (sent + received) it sustains, and the loop
   thread's CPU time per cycle (its thread CPU clock, minus the time spent in the pacing sleep);
2. baseline: a bare absolute-deadline timing loop (``time.monotonic`` + ``time.sleep``) at the servo
   period: lateness of each wake-up;
3. the servo loop in real time at the same period (real clock, real sleep, drives ticked by their own
   thread): cycle lateness, overruns of one motion.

The ratio of (3) to (2) is printed: lateness the loop adds beyond what the OS timer gives any loop.
Absolute numbers vary with the machine; compare ratios. Usage::

    python tools/bench_streamer.py [--profile ur10] [--cycles 1000] [--period 0.004]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.sim.clock import Lockstep  # noqa: E402
from vsgate.profile import load_profile  # noqa: E402
from vsgate.planner.samples import SampledTrajectory  # noqa: E402
from vsgate.streaming.session import DriveSession, RealTime  # noqa: E402


def trajectory(q0: np.ndarray, period: float, cycles: int, amplitude: float = 0.2) -> SampledTrajectory:
    """Rest-to-rest quintic over ``cycles`` samples, every joint moving by ``amplitude`` rad."""
    s = np.linspace(0.0, 1.0, cycles)
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    return SampledTrajectory(q0 + amplitude * s[:, None], period)


def bench_throughput(profile, cycles: int) -> dict:
    """The servo loop paced only by the drives' answers (lock-step clock): cycles/s, frames/s, and the loop
    thread's CPU per cycle (its thread CPU clock, minus what it spent inside the pacing sleep)."""
    session = DriveSession(profile, "virtual:bench-streamer-throughput", Lockstep(0.0), sim_drives=True).open()
    pacer, loop = session.timebase, session.loop
    try:
        traj = trajectory(session.master.actual_positions(), profile.servo_period, cycles)
        cpu_clock = time.pthread_getcpuclockid(loop.thread_ident)
        wall0 = time.perf_counter()
        cpu0, pacer.cpu = time.clock_gettime(cpu_clock), 0.0
        r = loop.run(traj)
        cpu = time.clock_gettime(cpu_clock) - cpu0 - pacer.cpu
        wall = time.perf_counter() - wall0
        st = r.stats
        return {
            "completed": r.completed,
            "cycles": st.cycles,
            "wall_s": wall,
            "cycles_per_s": st.cycles / wall,
            "frames_per_s": (st.frames_sent + st.frames_received) / wall,
            "frames_sent": st.frames_sent,
            "frames_received": st.frames_received,
            "cpu_per_cycle_us": cpu / st.cycles * 1e6,
        }
    finally:
        session.close(disable=False)


def bench_bare_loop(period: float, cycles: int) -> np.ndarray:
    """Lateness (s) of a bare absolute-deadline loop: the OS timer's own jitter at this period."""
    lateness = np.empty(cycles)
    deadline = time.monotonic()
    for k in range(cycles):
        now = time.monotonic()
        if now < deadline:
            time.sleep(deadline - now)
            now = time.monotonic()
        lateness[k] = now - deadline
        deadline += period
        if now - deadline > 0.1 * period:  # same re-anchoring as the streamer
            deadline = now + period
    return lateness


def bench_realtime(profile, cycles: int, realtime: bool) -> dict:
    options = {"realtime": realtime, "feedback_timeout": 0.5}
    with DriveSession(profile, "virtual:bench-streamer-realtime", RealTime(0.005), sim_drives=True,
                      streamer_options=options) as session:
        traj = trajectory(session.master.actual_positions(), profile.servo_period, cycles)
        return {"result": session.loop.run(traj)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="ur10")
    ap.add_argument("--cycles", type=int, default=1000)
    ap.add_argument("--period", type=float, default=None, help="servo period (s); default: the profile's")
    ap.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO")
    args = ap.parse_args(argv)
    profile = load_profile(args.profile)
    if args.period:
        profile = dataclasses.replace(profile, servo_period=args.period)
    period = profile.servo_period
    print(f"bench_streamer: {profile.name}, {profile.dof} simulated drives, period {period * 1e3:g} ms, "
          f"{args.cycles} cycles, pid {os.getpid()}")

    tp = bench_throughput(profile, args.cycles)
    print(f"[throughput] paced by the drives' answers: {tp['cycles_per_s']:.0f} cycles/s, "
          f"{tp['frames_per_s']:.0f} frames/s ({tp['frames_sent']} sent, {tp['frames_received']} received "
          f"in {tp['wall_s']:.2f} s); streamer CPU {tp['cpu_per_cycle_us']:.0f} us/cycle "
          f"(servo period {period * 1e6:.0f} us: {tp['cycles_per_s'] * period:.1f}x real time)")

    bare = bench_bare_loop(period, args.cycles)
    rt = bench_realtime(profile, args.cycles, not args.no_realtime)["result"]
    st = rt.stats
    b50, b99, bmax = np.percentile(bare, 50), np.percentile(bare, 99), bare.max()
    print(f"[baseline] bare timing loop: lateness p50 {b50 * 1e6:.0f} us, p99 {b99 * 1e6:.0f} us, "
          f"max {bmax * 1e6:.0f} us")
    print(f"[streamer] real time ({st.realtime_note}): lateness p50 {st.lateness_p50 * 1e6:.0f} us, "
          f"p99 {st.lateness_p99 * 1e6:.0f} us, max {st.lateness_max * 1e6:.0f} us, overruns {st.overruns}"
          f"/{st.cycles}, completed {rt.completed}" + ("" if rt.completed else f" ({rt.cause.message})"))
    ratio50 = st.lateness_p50 / b50 if b50 > 0 else float("inf")
    ratio99 = st.lateness_p99 / b99 if b99 > 0 else float("inf")
    print(f"[ratio] streamer / bare loop lateness: p50 {ratio50:.2f}x, p99 {ratio99:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
