"""``vsgate-replay``: replay a recorded execution or a plan file cyclically on the drives.

    vsgate-replay recordings/20261212T191500.123456Z-ur10.log --profile ur10 --can virtual:arm --sim-drives
    vsgate-replay plan.npz --profile ur10 --can socketcan:can0 --loop 10 --return-move --verify
    vsgate-replay plan.npz --profile ur10 --rate 0.5 --from 0.2 --to 1.4 --dry-run

What happens, in order (any failure before motion is an error naming what is wrong; nothing is sent):

1. The file is read (:func:`vsgate.recording.store.load_setpoints`): a recording (``.log`` + ``.json``
   sidecar, checked against the profile: joint count, node ids, counts mapping, servo period, frame
   order, truncation, checksum) or a ``vsgate plan --out`` file (``.npz``/``.csv``).
2. ``--from``/``--to`` (s) crop it to the samples inside the window.
3. ``--rate R`` re-times it along the same path: q_R(t) = q(R·t), evaluated on a cubic spline through
   the samples (clamped to zero velocity at ends that are at rest), resampled at the servo period; the
   duration becomes ceil(T / (R·period))·period (the effective rate is printed).
4. Checks on the setpoints as they will be sent, in counts (the streamer's own checks from
   :mod:`vsgate.streaming.checks`): position limits, finite-difference velocity limits, and here also the
   finite-difference acceleration limits, with the arm at rest before the first and after the last
   sample (so a window that starts or ends in motion, or a rate that is too fast, is refused); the
   worst-case bus load; faster than recorded (``--rate`` > 1), the joint torques too (inverse dynamics
   of the re-timed samples plus friction).
5. Loops (``--loop N``, ``--forever``): the end of the motion must be within
   ``streaming.start_tolerance`` (and one cycle at the velocity limit) of its start, or
   ``--return-move`` plans a time-optimal return move with ``vsgate.plan`` (joint path end -> start)
   that is streamed between loops.
6. ``--dry-run`` stops here and prints the duration, bus load and peak velocity/acceleration per
   joint; the bus is not even opened.
7. Otherwise: open the bus (``--sim-drives``: the profile's simulated drives in this process, placed at
   the first setpoint unless ``--sim-initial``), boot and enable the drives
   (:class:`drivers.master.Cia402Master`), refuse if the first setpoint is farther than the start
   tolerance from the actual positions (every joint listed with its distance), then stream every loop
   and return move through :class:`vsgate.streaming.streamer.Streamer` (which repeats its own pre-motion checks
   before each run). Each run is recorded (:class:`vsgate.recording.store.RecordingStore`).
8. Ctrl-C or SIGTERM: the streamer quick-stops every drive; exit code 130. A fault: the streamer stops the arm,
   the cause is printed, exit code 6. At the end the drives are disabled (switch on disabled), so that
   the gateway heartbeat stopping does not trip their heartbeat consumer.

``--verify`` compares the drive feedback (TPDO1 position actual answering each SYNC) with the
recording's feedback for the same cycle (recordings replayed at rate 1) and with the setpoints,
and prints the peak deviation per joint.

Time: everything cyclic runs on a :class:`Timebase` (clock, sleep); :func:`main` takes one so tests run
in lockstep with a manual clock. The default is real time.
"""
from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TextIO

import can
import numpy as np
from scipy.interpolate import CubicSpline

from vsgate.streaming.busload import BusLoad, check_bus_load
from vsgate.errors import DriveError, RequestError, SafetyError, VsgateError
from vsgate.profile import Profile, load_profile
from vsgate.recording.store import RecordingStore, Setpoints, decode_cycles, load_setpoints
from vsgate.planner.samples import SampledTrajectory
from vsgate.profile import VELOCITY_TOLERANCE
from vsgate.streaming.session import DriveSession, RealTime
from vsgate.streaming.checks import (check_limits, check_shape, counts_to_rad,
                                  to_counts)

PROG = "vsgate-replay"
#: relative slack on acceleration limits for finite differences
ACCELERATION_TOLERANCE = 1e-3
#: below this speed (rad/s) an end of the motion counts as at rest for the spline's end condition
REST_SPEED = 1e-6
EXIT_INTERRUPTED = 130


# --------------------------------------------------------------------------- options

@dataclass
class ReplayOptions:
    """Parsed command line. Times in s; loops None = forever."""

    file: Path
    profile: str
    can: str | None = None
    loops: int | None = 1
    rate: float = 1.0
    t_from: float | None = None
    t_to: float | None = None
    dry_run: bool = False
    verify: bool = False
    sim_drives: bool = False
    sim_initial: list[float] | None = None
    return_move: bool = False
    record: bool = True
    record_dir: Path | None = None
    keep: int | None = None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Replay a recorded execution or a plan file cyclically "
                                                       "through vsgate's streamer and safety checks.")
    p.add_argument("file", type=Path, help="recording (.log with its .json sidecar) or plan file (.npz, .csv)")
    p.add_argument("--profile", required=True, help="profile name (e.g. ur10) or path to its YAML")
    p.add_argument("--can", metavar="INTERFACE:CHANNEL",
                   help="virtual:NAME, remote:ws://127.0.0.1:PORT or socketcan:can0 (default: the profile's bus)")
    loops = p.add_mutually_exclusive_group()
    loops.add_argument("--loop", type=int, default=1, metavar="N", help="replay N times (default 1)")
    loops.add_argument("--forever", action="store_true", help="replay until Ctrl-C")
    p.add_argument("--rate", type=float, default=1.0, metavar="R",
                   help="time scale: 0.5 = half speed along the same path (default 1)")
    p.add_argument("--from", dest="t_from", type=float, metavar="T", help="start of the window to replay (s)")
    p.add_argument("--to", dest="t_to", type=float, metavar="T", help="end of the window to replay (s)")
    p.add_argument("--dry-run", action="store_true", help="check the file and print duration, bus load, peaks; "
                                                          "do not touch the bus")
    p.add_argument("--verify", action="store_true", help="compare drive feedback with the recording")
    p.add_argument("--sim-drives", action="store_true", help="run the profile's simulated drives in this process")
    p.add_argument("--sim-initial", metavar="Q1,...,QN",
                   help="with --sim-drives: where the simulated axes stand (rad; default: the first setpoint)")
    p.add_argument("--return-move", action="store_true",
                   help="between loops, a time-optimal move from the end back to the start (planned by VS)")
    p.add_argument("--record-dir", type=Path, metavar="DIR",
                   help="where recordings of this replay go (default $VSGATE_RECORDINGS or ./recordings)")
    p.add_argument("--keep", type=int, metavar="N", help="recordings to keep (default $VSGATE_RECORDINGS_KEEP or 20)")
    p.add_argument("--no-record", action="store_true", help="do not record this replay")
    return p


def parse_options(argv: list[str] | None) -> ReplayOptions:
    a = build_parser().parse_args(argv)
    if not a.forever and a.loop < 1:
        raise RequestError(f"--loop: {a.loop} must be >= 1")
    if not (math.isfinite(a.rate) and a.rate > 0):
        raise RequestError(f"--rate: {a.rate} must be a positive number")
    for name, v in (("--from", a.t_from), ("--to", a.t_to)):
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise RequestError(f"{name}: {v} must be a time >= 0 s")
    if a.t_from is not None and a.t_to is not None and not a.t_from < a.t_to:
        raise RequestError(f"--from {a.t_from} must be before --to {a.t_to}")
    if a.sim_initial is not None and not a.sim_drives:
        raise RequestError("--sim-initial needs --sim-drives")
    if a.keep is not None and a.keep < 1:
        raise RequestError(f"--keep: {a.keep} must be >= 1")
    initial = a.sim_initial.split(",") if a.sim_initial is not None else None  # checked against the dof later
    return ReplayOptions(file=a.file, profile=a.profile, can=a.can, loops=None if a.forever else a.loop,
                         rate=a.rate, t_from=a.t_from, t_to=a.t_to, dry_run=a.dry_run, verify=a.verify,
                         sim_drives=a.sim_drives, sim_initial=initial, return_move=a.return_move,
                         record=not a.no_record, record_dir=a.record_dir, keep=a.keep)


# --------------------------------------------------------------------------- setpoint transformations

def crop(traj: SampledTrajectory, t_from: float | None, t_to: float | None) -> tuple[SampledTrajectory, int]:
    """Samples with t_from <= k·period <= t_to; returns (trajectory, index of its first sample)."""
    p, n = traj.period, traj.n_samples
    duration = (n - 1) * p
    if t_from is None and t_to is None:
        return traj, 0
    a = 0.0 if t_from is None else t_from
    b = duration if t_to is None else t_to
    if a > duration + 1e-9:
        raise RequestError(f"--from {a} s is after the end of the motion ({duration:.4f} s)")
    if t_to is not None and b > duration + 1e-9:
        raise RequestError(f"--to {b} s is after the end of the motion ({duration:.4f} s)")
    k0 = int(math.ceil(a / p - 1e-9))
    k1 = min(n - 1, int(math.floor(b / p + 1e-9)))
    if k1 - k0 < 1:
        raise RequestError(f"window --from {a} --to {b} s holds fewer than 2 samples at {p * 1e3:g} ms")
    return SampledTrajectory(q=traj.q[k0:k1 + 1].copy(), period=p), k0


def retime(traj: SampledTrajectory, rate: float) -> tuple[SampledTrajectory, float]:
    """The same path at ``rate`` × speed: q_R(t) = q(R_eff·t), R_eff = T / (ceil(T / (R·p))·p) <= R.
    Rate 1 returns the samples unchanged. Returns (trajectory, R_eff)."""
    if rate == 1.0 or traj.n_samples < 2:
        return traj, 1.0
    p, n = traj.period, traj.n_samples
    duration = (n - 1) * p
    m = max(1, int(math.ceil(duration / (rate * p) - 1e-9)))
    eff = duration / (m * p)
    t = np.arange(n) * p
    q = traj.q
    v0 = (q[1] - q[0]) / p
    v1 = (q[-1] - q[-2]) / p
    start = (1, np.zeros(q.shape[1])) if np.all(np.abs(v0) < REST_SPEED) else "not-a-knot"
    end = (1, np.zeros(q.shape[1])) if np.all(np.abs(v1) < REST_SPEED) else "not-a-knot"
    try:
        spline = CubicSpline(t, q, axis=0, bc_type=(start, end))
    except ValueError:  # too few samples for the end conditions
        spline = CubicSpline(t, q, axis=0)
    tau = np.minimum(np.arange(m + 1) * p * eff, duration)
    q_new = spline(tau)
    q_new[0], q_new[-1] = q[0], q[-1]
    return SampledTrajectory(q=q_new, period=p), eff


def sent_positions(traj: SampledTrajectory, profile: Profile) -> np.ndarray:
    """The setpoints as the drives will get them (rad, after rounding to counts)."""
    return counts_to_rad(to_counts(traj, profile), profile)


def rest_padded_differences(q: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """Finite-difference velocity (n+1, dof) and acceleration (n, dof) with the arm at rest before the first
    and after the last sample (what the drives do: they hold before and after)."""
    padded = np.concatenate([q[:1], q, q[-1:]], axis=0)
    v = np.diff(padded, axis=0) / period
    a = np.diff(v, axis=0) / period
    return v, a


def check_acceleration(traj: SampledTrajectory, profile: Profile) -> np.ndarray:
    """Refuse a finite-difference acceleration above the limit (× (1 + tolerance) + count rounding).
    Returns the peak |acceleration| per joint (rad/s²)."""
    q = sent_positions(traj, profile)
    _, a = rest_padded_differences(q, traj.period)
    rounding = np.array([2.0 / abs(d.counts_per_rad) for d in profile.drives]) / traj.period ** 2
    amax = profile.acceleration_limits * (1.0 + ACCELERATION_TOLERANCE) + rounding
    over = np.abs(a) > amax
    if over.any():
        k, j = np.argwhere(over)[0]
        where = ("the first sample, starting from rest" if k == 0 else
                 "the last sample, stopping there" if k == traj.n_samples - 1 else f"sample {k}")
        raise SafetyError(f"replay refused: sample {k} (t = {k * traj.period:.4f} s), joint {j} "
                          f"({profile.joint_names[j]}): acceleration {a[k, j]:.6g} rad/s² at {where} exceeds the "
                          f"limit {profile.acceleration_limits[j]:g} rad/s²"
                          + ("; the window or the recording does not start/end at rest" if k in (0, traj.n_samples - 1)
                             else ""))
    return np.abs(a).max(axis=0)


def joint_torques(traj: SampledTrajectory, profile: Profile) -> np.ndarray:
    """Worst-case joint torque magnitudes (n, dof) in N·m of the setpoints as sent: rigid-body inverse
    dynamics (Pinocchio) on finite-difference velocity (central) and acceleration (rest-padded), plus the
    profile's Coulomb and viscous friction at their worst sign."""
    from vsgate.planner.dynamics import InverseDynamics

    q = sent_positions(traj, profile)
    v, a = rest_padded_differences(q, traj.period)
    qd = 0.5 * (v[:-1] + v[1:])
    tau = InverseDynamics(profile.model)(q, qd, a)
    return np.abs(tau) + profile.coulomb_friction * (np.abs(qd) > 0) + profile.viscous_friction * np.abs(qd)


def check_torque(traj: SampledTrajectory, profile: Profile) -> np.ndarray:
    """Refuse a sample whose torque (:func:`joint_torques`) exceeds a joint's limit × (1 + tolerance);
    returns the peak per joint (N·m). Used when re-timing faster than recorded: slowing down a feasible
    motion never raises torque above max(original, gravity), speeding it up can."""
    tau = joint_torques(traj, profile)
    over = tau > profile.torque_limits * (1.0 + ACCELERATION_TOLERANCE)
    if over.any():
        k, j = np.argwhere(over)[0]
        raise SafetyError(f"replay refused: sample {k} (t = {k * traj.period:.4f} s), joint {j} "
                          f"({profile.joint_names[j]}): torque {tau[k, j]:.6g} N·m exceeds the limit "
                          f"{profile.torque_limits[j]:g} N·m")
    return tau.max(axis=0)


def check_replayable(traj: SampledTrajectory, profile: Profile) -> tuple[BusLoad, np.ndarray, np.ndarray]:
    """The streamer's checks (shape, period, position and velocity limits in counts, bus load) plus the
    acceleration check. Returns (bus load, peak |velocity|, peak |acceleration|) per joint."""
    check_shape(traj, profile)
    counts = to_counts(traj, profile)
    check_limits(traj, counts, profile)
    peak_acc = check_acceleration(traj, profile)
    load = check_bus_load(profile, traj.period)
    v, _ = rest_padded_differences(sent_positions(traj, profile), traj.period)
    return load, np.abs(v).max(axis=0), peak_acc


def loop_gap(traj: SampledTrajectory, profile: Profile) -> np.ndarray:
    """Per joint |end - start| of the setpoints as sent (rad)."""
    q = sent_positions(SampledTrajectory(q=traj.q[[0, -1]], period=traj.period), profile)
    return np.abs(q[1] - q[0])


def seam_limit(profile: Profile, period: float) -> np.ndarray:
    """Largest per-joint jump (rad) between the end of one loop and the start of the next that stays within
    the acceleration limit: from rest, one step d and back to rest is a finite-difference acceleration of
    d / period² (plus count rounding). Tighter than the streamer's start tolerance, which bounds a jump
    by the velocity limit only."""
    rounding = np.array([2.0 / abs(d.counts_per_rad) for d in profile.drives])
    return profile.acceleration_limits * period ** 2 * (1.0 + ACCELERATION_TOLERANCE) + rounding


def loop_closes(gap: np.ndarray, profile: Profile, period: float) -> bool:
    """Loops can follow each other directly: every joint's end-to-start jump is within :func:`seam_limit`."""
    return bool(np.all(gap <= seam_limit(profile, period)))


def plan_return_move(profile_arg: str, profile: Profile, end: np.ndarray, start: np.ndarray) -> SampledTrajectory:
    """Time-optimal rest-to-rest move end -> start along a straight joint path, planned by VS."""
    import vsgate

    request = {"profile": profile_arg, "servo_period": profile.servo_period, "label": "replay return move",
               "path": {"kind": "joint", "waypoints": [end.tolist(), start.tolist()]}}
    return vsgate.plan(request).samples


# --------------------------------------------------------------------------- the replay plan (no bus)

@dataclass
class ReplayPlan:
    """Everything decided before the bus is touched. Times in s, velocities rad/s, accelerations rad/s²."""

    profile: Profile
    setpoints: Setpoints
    trajectory: SampledTrajectory
    first_sample: int
    rate: float
    loops: int | None
    return_move: SampledTrajectory | None
    gap: np.ndarray
    bus_load: BusLoad
    peak_velocity: np.ndarray
    peak_acceleration: np.ndarray

    @property
    def loop_duration(self) -> float:
        return self.trajectory.duration

    def total_duration(self) -> float | None:
        if self.loops is None:
            return None
        back = self.return_move.duration if self.return_move is not None else 0.0
        return self.loops * self.loop_duration + (self.loops - 1) * back


def prepare(options: ReplayOptions, profile: Profile) -> ReplayPlan:
    """Read, crop, re-time and check; raises before anything touches the bus."""
    setpoints = load_setpoints(options.file, profile)
    traj, k0 = crop(setpoints.trajectory, options.t_from, options.t_to)
    traj, eff = retime(traj, options.rate)
    try:
        load, peak_v, peak_a = check_replayable(traj, profile)
        if options.rate != 1.0:  # re-timed: the recorded torques no longer apply, check the new ones
            check_torque(traj, profile)
    except SafetyError as exc:
        if options.rate == 1.0:
            raise
        raise SafetyError(f"{exc} (re-timed at --rate {options.rate:g}; use a lower --rate)") from None
    gap = loop_gap(traj, profile)
    back = None
    repeats = options.loops is None or options.loops > 1
    if repeats and not loop_closes(gap, profile, traj.period):
        worst = int(np.argmax(gap))
        if not options.return_move:
            per_joint = ", ".join(f"{n} {g:.4g}" for n, g in zip(profile.joint_names, gap))
            limit = seam_limit(profile, traj.period)
            raise SafetyError(f"loop refused: the motion ends {gap[worst]:.4g} rad from its start at joint {worst} "
                              f"({profile.joint_names[worst]}); jumping back would exceed its acceleration limit "
                              f"(at most {limit[worst]:.3g} rad in one {traj.period * 1e3:g} ms cycle from rest; "
                              f"per joint, rad: {per_joint}); add --return-move for a time-optimal return move "
                              f"between loops")
        q_sent = sent_positions(SampledTrajectory(q=traj.q[[0, -1]], period=traj.period), profile)
        back = plan_return_move(options.profile, profile, q_sent[1], q_sent[0])
        check_replayable(back, profile)
    return ReplayPlan(profile, setpoints, traj, k0, eff, options.loops, back, gap, load, peak_v, peak_a)


def describe(plan: ReplayPlan) -> str:
    """Human summary of a replay plan (what --dry-run prints)."""
    prof, sp, traj = plan.profile, plan.setpoints, plan.trajectory
    lines = [f"file: {sp.source} ({sp.kind}, {sp.trajectory.n_samples} samples"
             + (f", recorded {sp.sidecar.get('start_time')} under profile {sp.sidecar.get('profile')}"
                if sp.sidecar else "") + ")"]
    lines += [f"note: {n}" for n in sp.notes]
    loops = "forever" if plan.loops is None else str(plan.loops)
    lines.append(f"replay: {traj.n_samples} samples every {traj.period * 1e3:g} ms from sample {plan.first_sample}, "
                 f"rate {plan.rate:.6g}, loops {loops}")
    total = plan.total_duration()
    lines.append(f"duration: {plan.loop_duration:.4f} s per loop"
                 + (f", {total:.4f} s in total" if total is not None else ""))
    if plan.return_move is not None:
        lines.append(f"return move between loops: {plan.return_move.duration:.4f} s "
                     f"(loop ends {plan.gap.max():.4g} rad from its start)")
    lines.append(f"bus load: {plan.bus_load.describe()} (limit {prof.streaming.max_bus_load:.0%})")
    lines.append("peak velocity per joint (rad/s, % of limit):")
    for j, name in enumerate(prof.joint_names):
        lines.append(f"  {name}: {plan.peak_velocity[j]:.4f} ({plan.peak_velocity[j] / prof.velocity_limits[j]:.1%}); "
                     f"acceleration {plan.peak_acceleration[j]:.4f} rad/s² "
                     f"({plan.peak_acceleration[j] / prof.acceleration_limits[j]:.1%})")
    return "\n".join(lines)


# --------------------------------------------------------------------------- time base

def start_deviation(master, traj: SampledTrajectory, profile: Profile) -> np.ndarray:
    """Per joint |first setpoint (as sent) - actual position 0x6064| (rad)."""
    q0 = sent_positions(SampledTrajectory(q=traj.q[:1], period=traj.period), profile)[0]
    return np.abs(q0 - master.actual_positions())


def check_first_setpoint(master, traj: SampledTrajectory, profile: Profile) -> None:
    """Refuse when the first setpoint is farther than the start tolerance (or one cycle at the velocity
    limit) from the actual position, naming every joint and its distance."""
    dev = start_deviation(master, traj, profile)
    tol = np.minimum(profile.streaming.start_tolerance,
                     profile.velocity_limits * traj.period * (1.0 + VELOCITY_TOLERANCE))
    if np.any(dev > tol):
        parts = [f"joint {j} ({n}): {dev[j]:.6g} rad" + (" TOO FAR" if dev[j] > tol[j] else "")
                 for j, n in enumerate(profile.joint_names)]
        raise SafetyError(f"replay refused: the first setpoint is not where the arm stands (tolerance "
                          f"{profile.streaming.start_tolerance:g} rad, one cycle at the velocity limit at most); "
                          f"distance per joint: " + "; ".join(parts) + ". Move the arm to the start of the motion")


# --------------------------------------------------------------------------- execution

class ProgressBar:
    """Progress bar on ``stream``: in place (``\\r``) on a terminal, else one line per 10 %."""

    def __init__(self, stream: TextIO, width: int = 30):
        self.stream = stream
        self.width = width
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._last_decile = -1
        self.drawn = False

    def update(self, label: str, cycle: int, total: int, period: float) -> None:
        frac = 0.0 if total <= 0 else min(1.0, cycle / total)
        if not self.tty:
            decile = int(frac * 10)
            if decile == self._last_decile:
                return
            self._last_decile = decile
        filled = int(round(frac * self.width))
        text = (f"{label} [{'#' * filled}{'.' * (self.width - filled)}] {frac * 100:5.1f}%  "
                f"{cycle * period:7.2f} / {total * period:.2f} s")
        self.stream.write(("\r" + text) if self.tty else (text + "\n"))
        self.stream.flush()
        self.drawn = self.tty

    def finish(self) -> None:
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()
        self.drawn = False
        self._last_decile = -1


class FrameTee:
    """Fan-out recorder for the streamer: the recording file and, for --verify, a list of frames."""

    def __init__(self, *sinks):
        self.sinks = [s for s in sinks if s is not None]

    def __call__(self, msg: can.Message) -> None:
        for s in self.sinks:
            s(msg)


@dataclass
class Verification:
    """Peak deviations per joint (rad): feedback vs the recording's feedback, feedback vs setpoints."""

    vs_recording: np.ndarray | None = None
    vs_setpoints: np.ndarray | None = None
    cycles_compared: int = 0


def verify_run(frames: list[can.Message], plan: ReplayPlan, run_traj: SampledTrajectory, is_main: bool,
               acc: Verification) -> None:
    """Fold one run's feedback into ``acc`` (see :class:`Verification`)."""
    prof = plan.profile
    cycles = decode_cycles(((None, m) for m in frames), prof, "replay")
    n = min(run_traj.n_samples, cycles.n_cycles)
    scale = np.array([abs(d.counts_per_rad) for d in prof.drives])
    fb = cycles.feedback[:n]
    dev_sp = np.nanmax(np.abs(fb - cycles.targets[:n]), axis=0, initial=0.0) / scale
    acc.vs_setpoints = dev_sp if acc.vs_setpoints is None else np.maximum(acc.vs_setpoints, dev_sp)
    ref = plan.setpoints.recorded_feedback
    if is_main and ref is not None and plan.rate == 1.0:
        ref = ref[plan.first_sample: plan.first_sample + n]
        m = min(len(ref), n)
        d = np.abs(fb[:m] - ref[:m])
        dev_rec = np.nanmax(np.where(np.isnan(d), -np.inf, d), axis=0, initial=0.0) / scale
        acc.vs_recording = dev_rec if acc.vs_recording is None else np.maximum(acc.vs_recording, dev_rec)
        acc.cycles_compared += m


def execute(plan: ReplayPlan, options: ReplayOptions, timebase, out: TextIO, err: TextIO) -> int:
    """Boot, check, stream every loop (and return move); returns the exit code."""
    prof = plan.profile
    sim_initial = None
    if options.sim_drives:
        if options.sim_initial is not None:
            from vsgate.commands.sim_drives import parse_initial

            sim_initial = np.array(parse_initial(",".join(options.sim_initial), prof.dof))
        else:
            sim_initial = sent_positions(SampledTrajectory(q=plan.trajectory.q[:1], period=plan.trajectory.period),
                                         prof)[0]
    store = None
    if options.record:
        source = plan.setpoints.source
        store = RecordingStore(options.record_dir, options.keep,
                               protect=(source, source.with_suffix(".json")))  # never delete what we replay
    side = DriveSession(prof, options.can, timebase, sim_drives=options.sim_drives, sim_initial=sim_initial)
    interrupted = threading.Event()

    def on_sigint(signum, frame):  # noqa: ARG001
        interrupted.reason = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        interrupted.set()
        if side.streamer is not None:
            side.streamer.stop(interrupted.reason)

    previous = {}
    if threading.current_thread() is threading.main_thread():
        # SIGTERM too (kill, systemctl stop): the drives are quick-stopped through the streamer, not left
        # holding a target with a velocity step until their heartbeat consumer trips
        previous = {sig: signal.signal(sig, on_sigint) for sig in (signal.SIGINT, signal.SIGTERM)}
    bar = ProgressBar(err)
    verification = Verification() if options.verify else None
    code = 0
    disable = True
    try:
        side.open()
        if interrupted.is_set():
            raise KeyboardInterrupt
        check_first_setpoint(side.master, plan.trajectory, prof)
        loop = 0
        while plan.loops is None or loop < plan.loops:
            runs = [("return", plan.return_move)] if loop > 0 and plan.return_move is not None else []
            runs.append(("loop", plan.trajectory))
            for kind, traj in runs:
                if interrupted.is_set():
                    break
                label = (f"loop {loop + 1}" + (f"/{plan.loops}" if plan.loops else "")
                         if kind == "loop" else f"return move before loop {loop + 1}")
                result = run_once(side, plan, options, store, traj, kind, label, loop, bar, verification, interrupted)
                if not result.completed:
                    cause = result.cause
                    disable = False
                    if cause is not None and cause.kind == "stop_requested":
                        print(f"{PROG}: stopped in {label} at cycle {result.stats.cycles}: quick stop sent to every "
                              f"drive ({cause.message}); stopped nodes {list(result.stopped_nodes)}"
                              + (f", UNCONFIRMED {list(result.unconfirmed_nodes)}" if result.unconfirmed_nodes else ""),
                              file=err)
                        return EXIT_INTERRUPTED
                    print(f"{PROG}: error: {label} stopped by a fault at cycle {result.stats.cycles}: "
                          f"{cause.message if cause else 'incomplete'}; the arm was quick-stopped (stopped nodes "
                          f"{list(result.stopped_nodes)}, unconfirmed {list(result.unconfirmed_nodes)})", file=err)
                    return DriveError.exit_code
                print(f"{label}: completed {result.stats.samples_sent} samples, {result.stats.cycles} cycles, "
                      f"overruns {result.stats.overruns}, peak following error "
                      f"{max(result.stats.peak_following_error, default=0.0):.3e} rad", file=out)
            if interrupted.is_set():
                print(f"{PROG}: interrupted between runs (no motion was running); disabling the drives", file=err)
                return EXIT_INTERRUPTED
            loop += 1
        if verification is not None:
            print_verification(verification, prof, out)
        return code
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted before motion", file=err)
        return EXIT_INTERRUPTED
    finally:
        bar.finish()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for problem in side.close(disable=disable):
            print(f"{PROG}: warning: {problem}", file=err)


def run_once(side: DriveSession, plan: ReplayPlan, options: ReplayOptions, store: RecordingStore | None,
             traj: SampledTrajectory, kind: str, label: str, loop: int, bar: ProgressBar,
             verification: Verification | None, interrupted: threading.Event):
    """One streamer run of ``traj``, recorded, with progress; returns the ExecutionResult."""
    streamer = side.streamer
    recorder = None
    if store is not None:
        summary = {"replay_of": str(options.file), "kind": kind, "loop": loop + 1, "rate": plan.rate,
                   "first_sample": plan.first_sample, "duration": traj.duration}
        cfg = side.config
        recorder = store.new(plan.profile, n_samples=traj.n_samples, settle_cycles=streamer.settle_cycles,
                             label=f"replay-{kind}", plan_summary=summary, bus=f"{cfg.interface}:{cfg.channel}",
                             channel=cfg.channel if cfg.interface in ("virtual", "socketcan") else cfg.interface)
    frames: list[can.Message] | None = [] if verification is not None else None
    streamer.recorder = FrameTee(recorder, frames.append if frames is not None else None)
    result = None
    try:
        try:
            handle = streamer.start(traj)
        except VsgateError as exc:  # refused before the first frame: say so in the recording
            result = {"completed": False, "refused": str(exc)}
            raise
        if interrupted.is_set():  # Ctrl-C while the run was being prepared (start() clears earlier stop requests)
            handle.stop(getattr(interrupted, "reason", "Ctrl-C"))
        while True:
            result = handle.wait(0.1)
            progress = handle.progress
            bar.update(label, progress.cycle, progress.total, traj.period)
            if result is not None or handle.done:
                result = handle.wait()
                break
        bar.finish()
    finally:
        streamer.recorder = None
        if recorder is not None:
            recorder.finish(result)
    if verification is not None and frames is not None:
        verify_run(frames, plan, traj, kind == "loop", verification)
    return result


def print_verification(v: Verification, profile: Profile, out: TextIO) -> None:
    print("verify: peak deviation per joint (rad)", file=out)
    for j, name in enumerate(profile.joint_names):
        rec = "n/a" if v.vs_recording is None else f"{v.vs_recording[j]:.3e}"
        sp = "n/a" if v.vs_setpoints is None else f"{v.vs_setpoints[j]:.3e}"
        print(f"  {name}: feedback vs recorded feedback {rec}; feedback vs setpoints {sp}", file=out)
    if v.vs_recording is None:
        print("  (no recorded feedback to compare: a plan file, or a rate other than 1)", file=out)


# --------------------------------------------------------------------------- entry point

def main(argv: list[str] | None = None, *, timebase=None, out: TextIO | None = None,
         err: TextIO | None = None) -> int:
    """Console script ``vsgate-replay``. ``timebase``: clock/sleep provider (default :class:`RealTime`)."""
    out = out or sys.stdout
    err = err or sys.stderr
    try:
        options = parse_options(argv)
        profile = load_profile(options.profile)
        plan = prepare(options, profile)
        print(describe(plan), file=out)
        if options.dry_run:
            print("dry run: nothing sent on the bus", file=out)
            return 0
        return execute(plan, options, timebase or RealTime(), out, err)
    except VsgateError as exc:
        print(f"{PROG}: error: {exc}", file=err)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=err)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
