"""``vsgate-replay`` and ``vsgate replay``: replay a recorded execution or a plan file cyclically on the drives.

    vsgate-replay recordings/20261212T191500.123456Z-ur10.log --profile ur10 --can virtual:arm --sim-drives
    vsgate-replay plan.npz --profile ur10 --can socketcan:can0 --loop 10 --return-move --verify
    vsgate-replay plan.npz --profile ur10 --rate 0.5 --from 0.2 --to 1.4 --dry-run
    vsgate-replay plan.npz --profile ur10 --override 0.25      # then type 50 (Enter) or kill -USR2 <pid>

The command line over :mod:`vsgate.replay` (read, crop, re-time and check in :mod:`vsgate.replay.prepare`;
boot, stream and record in :mod:`vsgate.replay.execute`): the argument parser, what is printed, and the
exit codes. ``--dry-run`` stops after the checks and prints the duration, bus load and peak
velocity/acceleration per joint; the bus is not even opened. ``--verify`` prints the peak deviation of
the drive feedback per joint, from the recording's feedback (recordings replayed at rate 1) and from the
setpoints.

Speed override (:mod:`vsgate.replay.override`, :mod:`vsgate.replay.live`): ``--override F`` at start; while
it runs, a line on stdin sets it (``50`` or ``50%`` = 50 %, ``0.5`` = 50 %, ``1`` = 100 %; ``+`` doubles,
``-`` halves), SIGUSR1 halves it and SIGUSR2 doubles it (clipped to 1 %..100 %); ``--no-override-input``
leaves stdin alone.

Exit codes: 0 done; those of :mod:`vsgate.errors` for a refusal before motion (2 bad file or option,
7 a safety check, 10 another master is active on the bus: :mod:`drivers.bus_guard` listened before anything
was sent, and the other master's drives were not touched, ...); 6 a fault stopped the arm; 16 ``--verify`` found a
peak deviation beyond ``--verify-tolerance`` (default the profile's ``streaming.following_error_window``); 130
Ctrl-C or SIGTERM (the servo loop quick-stopped every drive). Time: :func:`main` takes a ``timebase`` (clock, sleep) so tests run in lockstep with a
manual clock; the default is real time.
"""
from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path
from typing import TextIO

from vsgate.commands.output.progress import ProgressDisplay
from vsgate.errors import DriveError, RequestError, VsgateError
from vsgate.profile import Profile, load_profile
from vsgate.replay.execute import (COMPLETED, INTERRUPTED_BEFORE_MOTION, INTERRUPTED_BETWEEN_RUNS, STOPPED,
                                   ReplayHooks, ReplayOutcome, execute)
from vsgate.replay.live import OverrideControl
from vsgate.replay.options import ReplayOptions
from vsgate.replay.override import parse_factor
from vsgate.replay.prepare import ReplayPlan, prepare
from vsgate.replay.verify import Verification
from vsgate.streaming.session import RealTime

PROG = "vsgate-replay"
EXIT_INTERRUPTED = 130
#: --verify found a peak deviation beyond --verify-tolerance
EXIT_VERIFY_FAILED = 16


# --------------------------------------------------------------------------- arguments

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The replay's arguments (``vsgate-replay`` and ``vsgate replay`` take the same)."""
    parser.add_argument("file", type=Path, help="recording (.log with its .json sidecar) or plan file (.npz, .csv)")
    parser.add_argument("--profile", required=True, help="profile name (e.g. ur10) or path to its YAML")
    parser.add_argument("--can", metavar="INTERFACE:CHANNEL",
                        help="virtual:NAME, remote:ws://127.0.0.1:PORT or socketcan:can0 (default: the profile's bus)")
    loops = parser.add_mutually_exclusive_group()
    loops.add_argument("--loop", type=int, default=1, metavar="N", help="replay N times (default 1)")
    loops.add_argument("--forever", action="store_true", help="replay until Ctrl-C")
    parser.add_argument("--rate", type=float, default=1.0, metavar="R",
                        help="time scale: 0.5 = half speed along the same path (default 1)")
    parser.add_argument("--override", type=float, default=1.0, metavar="F",
                        help="speed override at start, 0.01..1 of the recorded speed (after --rate), default 1. "
                             "While a run streams, a line on stdin changes it: 50 or 50%% or 0.5 (= 50 %%), "
                             "1 (= 100 %%), + (double), - (halve); SIGUSR1 halves it, SIGUSR2 doubles it "
                             "(clipped to 0.01..1); the rest of the run is re-timed with a ramp within the "
                             "acceleration limits and still ends at the recording's last position")
    parser.add_argument("--no-override-input", action="store_true",
                        help="do not read override changes from stdin (the signals still work)")
    parser.add_argument("--from", dest="t_from", type=float, metavar="T", help="start of the window to replay (s)")
    parser.add_argument("--to", dest="t_to", type=float, metavar="T", help="end of the window to replay (s)")
    parser.add_argument("--dry-run", action="store_true", help="check the file and print duration, bus load, peaks; "
                                                               "do not touch the bus")
    parser.add_argument("--verify", action="store_true", help="compare drive feedback with the recording")
    parser.add_argument("--verify-tolerance", type=float, metavar="RAD",
                        help="with --verify: fail (exit 16) when a peak deviation exceeds RAD (default: the profile's "
                             "streaming.following_error_window)")
    parser.add_argument("--sim-drives", action="store_true", help="run the profile's simulated drives in this process")
    parser.add_argument("--sim-initial", metavar="Q1,...,QN",
                        help="with --sim-drives: where the simulated axes stand (rad; default: the first setpoint)")
    parser.add_argument("--return-move", action="store_true",
                        help="between loops, a time-optimal move from the end back to the start (planned by VS)")
    parser.add_argument("--record-dir", type=Path, metavar="DIR",
                        help="where recordings of this replay go (default $VSGATE_RECORDINGS or ./recordings)")
    parser.add_argument("--keep", type=int, metavar="N", help="recordings to keep (default $VSGATE_RECORDINGS_KEEP or 20)")
    parser.add_argument("--no-record", action="store_true", help="do not record this replay")


def build_parser() -> argparse.ArgumentParser:
    """The parser of the ``vsgate-replay`` console script."""
    p = argparse.ArgumentParser(prog=PROG, description="Replay a recorded execution or a plan file cyclically "
                                                       "through vsgate's servo loop and safety checks.")
    add_arguments(p)
    return p


def options_from_args(a: argparse.Namespace) -> ReplayOptions:
    """Parsed arguments as checked :class:`ReplayOptions` (errors name the flag)."""
    return ReplayOptions(file=a.file, profile=a.profile, can=a.can, loops=None if a.forever else a.loop,
                         rate=a.rate, override=a.override, t_from=a.t_from, t_to=a.t_to, dry_run=a.dry_run, verify=a.verify,
                         sim_drives=a.sim_drives, sim_initial=a.sim_initial, return_move=a.return_move,
                         record=not a.no_record, record_dir=a.record_dir, keep=a.keep).check()


# --------------------------------------------------------------------------- printing

def describe(plan: ReplayPlan) -> str:
    """Human summary of a replay plan (what --dry-run prints)."""
    prof, sp, traj = plan.profile, plan.setpoints, plan.trajectory
    lines = [f"file: {sp.source} ({sp.kind}, {sp.trajectory.n_samples} samples"
             + (f", recorded {sp.sidecar.get('start_time')} under profile {sp.sidecar.get('profile')}"
                if sp.sidecar else "") + ")"]
    lines += [f"note: {n}" for n in sp.notes]
    loops = "forever" if plan.loops is None else str(plan.loops)
    lines.append(f"replay: {traj.n_samples} samples every {traj.period * 1e3:g} ms from sample {plan.first_sample}, "
                 f"rate {plan.rate:.6g}, loops {loops}" + (f", override {plan.override:.0%}" if plan.override != 1 else ""))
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


def print_verification(v: Verification, profile: Profile, out: TextIO) -> None:
    """What --verify prints: the peak deviations per joint (rad)."""
    print("verify: peak deviation per joint (rad)", file=out)
    for j, name in enumerate(profile.joint_names):
        rec = "n/a" if v.vs_recording is None else f"{v.vs_recording[j]:.3e}"
        sp = "n/a" if v.vs_setpoints is None else f"{v.vs_setpoints[j]:.3e}"
        print(f"  {name}: feedback vs recorded feedback {rec}; feedback vs setpoints {sp}", file=out)
    if v.sent_vs_planned is not None:
        print(f"  targets sent vs the run's (re-timed) trajectory: peak {v.sent_vs_planned.max():.3e} rad", file=out)
    for note in v.skipped:
        print(f"  recorded feedback not compared for some runs: {note}", file=out)
    if v.vs_recording is None and not v.skipped:
        print("  (no recorded feedback to compare: a plan file, or a rate other than 1)", file=out)



class Console:
    """The replay's output: summaries and run lines on ``out``, progress, warnings and errors on ``err``."""

    def __init__(self, out: TextIO, err: TextIO, prog: str = PROG, verify_tolerance: float | None = None):
        self.out, self.err, self.prog = out, err, prog
        #: rad; None: the profile's following-error window
        self.verify_tolerance = verify_tolerance
        self.progress = ProgressDisplay(err)

    def hooks(self) -> ReplayHooks:
        return ReplayHooks(progress=lambda label, t, total: self.progress.update(t, total, label),
                           run_ended=self.run_ended, warning=self.warning, override=self.override)

    def override(self, label: str, factor: float, after: int) -> None:
        where = f"after sample {after} (re-timed to the end)" if after > 0 else "from the start"
        print(f"{label}: override {factor:.0%} {where}", file=self.err)

    def run_ended(self, label: str, result) -> None:
        self.progress.finish(completed=result.completed)
        if result.completed:
            stats = result.stats
            print(f"{label}: completed {stats.samples_sent} samples, {stats.cycles} cycles, overruns "
                  f"{stats.overruns}, peak following error {max(stats.peak_following_error, default=0.0):.3e} rad",
                  file=self.out)

    def warning(self, text: str) -> None:
        print(f"{self.prog}: warning: {text}", file=self.err)

    def verdict(self, v: Verification, profile: Profile) -> int:
        """--verify's verdict against the tolerance (rad): 0, or :data:`EXIT_VERIFY_FAILED` naming what strayed."""
        tol = profile.streaming.following_error_window if self.verify_tolerance is None else self.verify_tolerance
        beyond = v.beyond(tol, profile.joint_names)
        if not beyond:
            print(f"verify: every peak deviation within {tol:.3e} rad", file=self.out)
            return 0
        print(f"{self.prog}: error: verify: peak deviation beyond the tolerance {tol:.3e} rad (--verify-tolerance): "
              + "; ".join(beyond), file=self.err)
        return EXIT_VERIFY_FAILED

    def report(self, outcome: ReplayOutcome, profile: Profile) -> int:
        """Print how the replay ended; returns the exit code."""
        if outcome.status == COMPLETED:
            if outcome.verification is not None:
                print_verification(outcome.verification, profile, self.out)
                return self.verdict(outcome.verification, profile)
            return 0
        if outcome.status == INTERRUPTED_BEFORE_MOTION:
            print(f"{self.prog}: interrupted before motion", file=self.err)
            return EXIT_INTERRUPTED
        if outcome.status == INTERRUPTED_BETWEEN_RUNS:
            print(f"{self.prog}: interrupted between runs (no motion was running); disabling the drives",
                  file=self.err)
            return EXIT_INTERRUPTED
        result, label = outcome.result, outcome.label
        cause = result.cause
        if outcome.status == STOPPED:
            print(f"{self.prog}: stopped in {label} at cycle {result.stats.cycles}: quick stop sent to every drive "
                  f"({cause.message}); stopped nodes {list(result.stopped_nodes)}"
                  + (f", UNCONFIRMED {list(result.unconfirmed_nodes)}" if result.unconfirmed_nodes else ""),
                  file=self.err)
            return EXIT_INTERRUPTED
        print(f"{self.prog}: error: {label} stopped by a fault at cycle {result.stats.cycles}: "
              f"{cause.message if cause else 'incomplete'}; the arm was quick-stopped (stopped nodes "
              f"{list(result.stopped_nodes)}, unconfirmed {list(result.unconfirmed_nodes)})", file=self.err)
        return DriveError.exit_code


# --------------------------------------------------------------------------- entry points

def replay(options: ReplayOptions, timebase=None, out: TextIO | None = None, err: TextIO | None = None,
           prog: str = PROG, stdin: TextIO | None = None, control: OverrideControl | None = None,
           verify_tolerance: float | None = None) -> int:
    """Prepare, print the summary, and (unless a dry run) execute; returns the exit code. Refusals
    before motion raise :class:`vsgate.errors.VsgateError`. ``stdin``: where override lines are read
    (None: not read); ``control``: the live override (default: one at ``options.override``);
    ``verify_tolerance``: rad (None: the profile's following-error window)."""
    if verify_tolerance is not None and not verify_tolerance > 0:
        raise RequestError(f"--verify-tolerance: {verify_tolerance:g} rad must be positive")
    console = Console(out or sys.stdout, err or sys.stderr, prog, verify_tolerance)
    profile = load_profile(options.profile)
    plan = prepare(options, profile)
    print(describe(plan), file=console.out)
    if options.dry_run:
        print("dry run: nothing sent on the bus", file=console.out)
        return 0
    control = control or OverrideControl(plan.override)
    if stdin is not None:
        threading.Thread(target=read_overrides, args=(stdin, control, console.warning), daemon=True,
                         name="vsgate-replay-override-input").start()
    try:
        outcome = execute(plan, options, timebase or RealTime(), console.hooks(), control)
    finally:
        console.progress.finish()
    return console.report(outcome, profile)


def read_overrides(stdin: TextIO, control: OverrideControl, warn) -> None:
    """Override lines from ``stdin`` until it ends: a factor (50, 50%, 0.5), ``+`` (double), ``-`` (halve)."""
    try:
        for line in stdin:
            text = line.strip()
            try:
                if text in ("+", "-"):
                    control.step(up=text == "+")
                elif text:
                    control.set(parse_factor(text))
            except VsgateError as exc:
                warn(f"{exc} (ignored)")
    except (OSError, ValueError):  # no readable stdin (closed, or captured by a test runner)
        return


def run(args: argparse.Namespace) -> int:
    """``vsgate replay ...`` (errors are printed by :mod:`vsgate.cli`)."""
    from vsgate.commands.output.log_format import configure

    configure("vsgate replay")
    return replay(options_from_args(args), prog="vsgate replay",
                  stdin=None if args.no_override_input else sys.stdin, verify_tolerance=args.verify_tolerance)


def main(argv: list[str] | None = None, *, timebase=None, out: TextIO | None = None,
         err: TextIO | None = None, stdin: TextIO | None = None, control: OverrideControl | None = None) -> int:
    """Console script ``vsgate-replay``. ``timebase``: clock/sleep provider (default :class:`RealTime`);
    ``stdin``: override lines (default ``sys.stdin`` when run as the console script, i.e. without a
    timebase); ``control``: the live override (tests drive it directly)."""
    err = err or sys.stderr
    try:
        args = build_parser().parse_args(argv)
        if stdin is None and timebase is None and not args.no_override_input:
            stdin = sys.stdin
        return replay(options_from_args(args), timebase, out, err, stdin=stdin, control=control,
                      verify_tolerance=args.verify_tolerance)
    except VsgateError as exc:
        print(f"{PROG}: error: {exc}", file=err)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=err)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
