"""The replay's speed override: the time-warp (vsgate.replay.override) on its own, then end to end through
``vsgate.commands.replay.main`` on simulated drives on a python-can virtual bus with the real canopen master
and servo loop, in lockstep with a manual clock (drivers.sim.clock.Lockstep): no wall-clock assertion.

Live changes come from a test thread (the stdin entry, ``read_overrides``) or a real signal to this process
(SIGUSR1 / SIGUSR2, the handlers ``execute`` installs), at a fixed motion cycle: a Lockstep hook holds the
loop thread until the replay has handed the re-timed rest to ``ServoLoop.splice``, so the sample where it
starts is the same on every run and the expected setpoints can be rebuilt exactly.
"""
from __future__ import annotations

import io
import itertools
import os
import signal
import threading
import time

import numpy as np
import pytest

import vsgate
from drivers.sim.clock import Lockstep
from vsgate.commands.replay import main, read_overrides
from vsgate.errors import RequestError
from vsgate.planner.samples import SampledTrajectory
from vsgate.recording.reader import write_plan_npz
from vsgate.recording.writer import RecordingStore
from vsgate.replay.live import OverrideControl, override_signals
from vsgate.replay.options import ReplayOptions
from vsgate.replay.override import (Recorded, fd_acceleration, identity, parse_factor, step_factor, warp_start,
                                    warp_tail)
from vsgate.replay.prepare import prepare
from vsgate.streaming.checks import counts_to_rad, rounding_acceleration, to_counts
from sim_helpers import quintic

_channels = itertools.count()
SETTLE = 5


@pytest.fixture(scope="module")
def vs_plan(ur10):
    """A time-optimal (bang-bang, second order) VS plan out and back: some joint at its acceleration limit
    almost everywhere, the hardest case for a transition."""
    goal = ur10.home + np.array([0.6, -0.3, 0.4, -0.5, 0.6, 0.9])
    plan = vsgate.plan({"profile": "ur10", "grid": 300,
                        "path": {"kind": "joint", "waypoints": [ur10.home.tolist(), goal.tolist(), ur10.home.tolist()]}})
    return plan.samples


@pytest.fixture(scope="module")
def recording(ur10, tmp_path_factory):
    """A recording made by the tool: an out-and-back quintic (shoulder_pan at 90 % of its acceleration limit)."""
    d = tmp_path_factory.mktemp("override")
    there = quintic(ur10.home, np.array([0.3, -0.2, 0.25, 0.4, -0.3, 0.5]), ur10.servo_period)
    npz = write_plan_npz(d / "loop.npz", np.concatenate([there, there[::-1][1:]]), ur10.servo_period)
    code, _, _, err = run([str(npz), "--profile", "ur10", "--record-dir", str(d / "rec")])
    assert code == 0, err
    (side,) = RecordingStore(d / "rec").recordings()
    return side.with_suffix(".log")


def run(argv, tb: Lockstep | None = None, control: OverrideControl | None = None):
    """main() on a fresh virtual channel with simulated drives; (exit code, timebase, stdout, stderr)."""
    tb = tb or Lockstep()
    out, err = io.StringIO(), io.StringIO()
    args = list(argv) + ["--can", f"virtual:test-override-{next(_channels)}"]
    if "--dry-run" not in args:
        args.append("--sim-drives")
    if "--record-dir" not in args:
        args.append("--no-record")
    code = main(args, timebase=tb, out=out, err=err, control=control)
    return code, tb, out.getvalue(), err.getvalue()


def latched(tb: Lockstep) -> np.ndarray:
    """(cycles, dof) targets every drive latched during the motions."""
    ranges = [(first, first + cycles) for first, cycles in tb.loop.recent_motions]
    cols = [[e.counts for e in d.latch_log if any(a <= e.sync_count < b for a, b in ranges)] for d in tb.arm]
    return np.array(cols).T


def assert_within_acceleration(q: np.ndarray, profile, period: float, slack: float = 1.001) -> None:
    acc = np.abs(fd_acceleration(q, period))
    assert np.all(acc <= profile.acceleration_limits * slack + rounding_acceleration(profile, period)), \
        (acc / profile.acceleration_limits).max(axis=0)


def base_of(recording, ur10) -> Recorded:
    plan = prepare(ReplayOptions(file=recording, profile="ur10"), ur10)
    return Recorded(plan.trajectory, ur10.acceleration_limits)


# --------------------------------------------------------------------------- the warp

def test_factor_one_reproduces_the_samples_and_a_tail_at_one_from_the_grid_too(vs_plan, ur10):
    rec = Recorded(vs_plan, ur10.acceleration_limits)
    w = warp_start(rec, 1.0)
    assert np.array_equal(w.q, vs_plan.q) and np.array_equal(w.tau, np.arange(vs_plan.n_samples) * vs_plan.period)
    tail = warp_tail(rec, w.tau[59], w.tau[60], 1.0)
    assert np.array_equal(tail.q, vs_plan.q[61:])


@pytest.mark.parametrize("factor", [0.5, 0.25, 0.1, 0.9])
def test_factor_f_scales_the_duration_by_one_over_f_along_the_same_path(vs_plan, ur10, factor):
    rec = Recorded(vs_plan, ur10.acceleration_limits)
    w = warp_start(rec, factor)
    n0 = vs_plan.n_samples - 1
    assert w.n_samples - 1 == pytest.approx(n0 / factor, abs=1.0)
    assert np.array_equal(w.q[0], vs_plan.q[0]) and np.array_equal(w.q[-1], vs_plan.q[-1])
    assert np.all(np.diff(w.tau) > 0) and w.tau[-1] == rec.T
    v0 = np.abs(np.diff(vs_plan.q, axis=0)).max(axis=0)
    v = np.abs(np.diff(w.q, axis=0)).max(axis=0)
    assert np.allclose(v, factor * v0, rtol=0.02)
    assert_within_acceleration(w.q, ur10, vs_plan.period)


@pytest.mark.parametrize("kind", ["vs", "quintic"])
@pytest.mark.parametrize("start, at, new", [(1.0, 60, 0.1), (1.0, 25, 0.5), (0.1, 300, 1.0), (0.5, 150, 1.0),
                                            (0.5, 40, 0.9), (1.0, 120, 0.01)])
def test_a_transition_stays_within_the_acceleration_limits_and_ends_at_rest_on_the_last_sample(
        vs_plan, ur10, kind, start, at, new):
    p = ur10.servo_period
    traj = vs_plan if kind == "vs" else SampledTrajectory(
        np.concatenate([q := quintic(ur10.home, np.array([0.3, -0.2, 0.25, 0.4, -0.3, 0.5]), p), q[::-1][1:]]), p)
    rec = Recorded(traj, ur10.acceleration_limits)
    w = warp_start(rec, start)
    at = min(at, w.n_samples - 20)
    tail = warp_tail(rec, w.tau[at - 1], w.tau[at], new)
    whole = w.spliced(at, tail)
    a = ur10.acceleration_limits
    acc = np.abs(fd_acceleration(whole.q, p))
    assert np.all(acc <= a * 1.001), (acc / a).max()
    # velocity continuous through the change: no step larger than the acceleration limit allows in one period
    v = np.diff(whole.q, axis=0) / p
    assert np.all(np.abs(np.diff(v, axis=0)) <= a * p * 1.001)
    # the rate really changes: it leaves the old factor and is within 2 % of the new one later on
    rates = np.diff(whole.tau) / p
    assert rates[at - 1] == pytest.approx(start, rel=1e-6)
    reached = np.flatnonzero(np.abs(rates[at:] - new) <= 0.02 * new)
    assert reached.size, rates[at:]
    # ends exactly at the recording's last position, at rest (the step into it within a_max·p of standstill)
    assert np.array_equal(whole.q[-1], traj.q[-1]) and whole.tau[-1] == rec.T
    assert np.all(np.abs(whole.q[-1] - whole.q[-2]) <= a * p * p * 1.001)
    # and the rest is the recording along the same path: recorded time only moves forward
    assert np.all(np.diff(whole.tau) > 0)


def test_operator_input_is_parsed_and_out_of_range_values_are_named():
    assert parse_factor("50") == 0.5 and parse_factor("50%") == 0.5 and parse_factor(" 0.5 ") == 0.5
    assert parse_factor("1") == 1.0 and parse_factor("100 %") == 1.0 and parse_factor("1%") == 0.01
    for bad in ("0", "200", "0.001", "abc", "nan", "-5"):
        with pytest.raises(RequestError, match=repr(bad)):
            parse_factor(bad)
    assert step_factor(0.5, up=False) == 0.25 and step_factor(0.6, up=True) == 1.0
    assert step_factor(0.015, up=False) == 0.01


def test_override_requests_apply_in_order_and_signals_step_the_factor():
    c = OverrideControl(0.8)
    assert c.take() is False
    c.set(0.2)
    c.step(up=True)
    c.step(up=True)
    assert c.take() is False and c.factor == pytest.approx(0.8)  # 0.2, 0.4, 0.8: back where it was
    c.set(0.2)
    c.step(up=True)
    assert c.take() is True and c.factor == pytest.approx(0.4)
    c.set(0.8)
    assert c.take()
    with pytest.raises(RequestError, match="1.5"):
        c.set(1.5)
    with override_signals(c):
        os.kill(os.getpid(), signal.SIGUSR1)
        assert c.take(timeout=5.0) is True and c.factor == pytest.approx(0.4)
        os.kill(os.getpid(), signal.SIGUSR2)
        os.kill(os.getpid(), signal.SIGUSR2)
        deadline = time.monotonic() + 5.0
        while c.factor != 1.0 and time.monotonic() < deadline:
            c.take(timeout=0.1)
    assert c.factor == 1.0  # 0.4 -> 0.8 -> 1.0 (clipped)
    read_overrides(io.StringIO("25%\n\n-\nbogus\n300\n"), c, warnings := [].append)
    assert c.take() and c.factor == 0.125


# --------------------------------------------------------------------------- end to end

@pytest.mark.parametrize("bad", ["0", "1.5", "0.005", "nan", "-1"])
def test_an_override_outside_its_range_is_refused_naming_the_value(recording, bad):
    code, tb, out, err = run([str(recording), "--profile", "ur10", "--override", bad])
    assert code == 2 and f"--override: {float(bad)!r} is not a speed override between 0.01 and 1" in err, err
    assert tb.arm is None  # nothing booted


def test_override_at_start_replays_the_recording_at_half_speed(recording, ur10):
    rec = base_of(recording, ur10)
    code, tb, out, err = run([str(recording), "--profile", "ur10", "--override", "0.5", "--verify"])
    assert code == 0, err
    expected = to_counts(warp_start(rec, 0.5).trajectory(), ur10)
    got = latched(tb)
    assert len(expected) == pytest.approx(2 * (rec.n - 1) + 1, abs=1)
    assert np.array_equal(got, np.vstack([expected, np.repeat(expected[-1:], SETTLE, axis=0)]))
    assert np.array_equal(got[-1], to_counts(SampledTrajectory(rec.q[-1:], rec.period), ur10)[0])
    assert_within_acceleration(counts_to_rad(got, ur10), ur10, rec.period)
    assert "override 50%" in out and f"duration: {(len(expected) - 1) * rec.period:.4f} s per loop" in out
    assert "targets sent vs the run's (re-timed) trajectory: peak 0.000e+00 rad" in out
    assert "recorded feedback not compared for some runs: speed override" in out


def _at_cycle(tb: Lockstep, cycle: int, request) -> None:
    """At motion cycle ``cycle``: ``request()`` in a test thread, then the loop thread held until the replay has
    handed the re-timed rest over (so it starts from a sample fixed by ``cycle``)."""
    def hook():
        t = threading.Thread(target=request)
        t.start()
        t.join(10.0)
        deadline = time.monotonic() + 20.0
        while tb.loop.motion.splice_request is None and time.monotonic() < deadline:
            time.sleep(0.001)
        assert tb.loop.motion.splice_request is not None, "the replay did not hand a re-timed rest over"
    tb.at(cycle, hook)


def _changes(err: str) -> list[tuple[int, float]]:
    lines = [ln for ln in err.splitlines() if ": override " in ln and " after sample " in ln]
    return [(int(ln.split(" after sample ")[1].split()[0]), float(ln.split(": override ")[1].split("%")[0]) / 100)
            for ln in lines]


def _expected(rec: Recorded, changes) -> np.ndarray:
    w = identity(rec)
    for after, factor in changes:
        w = w.spliced(after, warp_tail(rec, w.tau[after - 1], w.tau[after], factor))
    return w.q


def test_a_live_override_from_stdin_retimes_the_rest_of_the_run(recording, ur10):
    rec = base_of(recording, ur10)
    tb, control = Lockstep(), OverrideControl()
    _at_cycle(tb, 40, lambda: read_overrides(io.StringIO("50%\n"), control, print))
    code, tb, out, err = run([str(recording), "--profile", "ur10", "--verify"], tb, control)
    assert code == 0, err
    changes = _changes(err)
    assert len(changes) == 1 and changes[0][1] == 0.5 and 40 <= changes[0][0] < 80
    expected = to_counts(SampledTrajectory(_expected(rec, changes), rec.period), ur10)
    got = latched(tb)
    assert np.array_equal(got[: len(expected)], expected) and np.all(got[len(expected):] == expected[-1])
    assert len(expected) > rec.n + 50  # slower after the change: longer than the recording
    original = to_counts(rec.traj, ur10)
    assert np.array_equal(got[: changes[0][0] + 1], original[: changes[0][0] + 1])  # unchanged before it
    assert np.array_equal(got[-1], original[-1])  # completes at the last recorded position
    assert_within_acceleration(counts_to_rad(got, ur10), ur10, rec.period)
    assert "loop 1/1: completed" in out and "peak 0.000e+00 rad" in out


def test_signals_step_the_override_down_and_up_during_a_run(recording, ur10):
    rec = base_of(recording, ur10)
    tb = Lockstep()
    _at_cycle(tb, 30, lambda: os.kill(os.getpid(), signal.SIGUSR1))  # halve: 100 % -> 50 %
    _at_cycle(tb, 200, lambda: os.kill(os.getpid(), signal.SIGUSR2))  # double: back to 100 %
    code, tb, out, err = run([str(recording), "--profile", "ur10"], tb)
    assert code == 0, err
    changes = _changes(err)
    assert [f for _, f in changes] == [0.5, 1.0], err
    expected = to_counts(SampledTrajectory(_expected(rec, changes), rec.period), ur10)
    got = latched(tb)
    assert np.array_equal(got[: len(expected)], expected) and np.all(got[len(expected):] == expected[-1])
    assert np.array_equal(got[-1], to_counts(rec.traj, ur10)[-1])
    assert_within_acceleration(counts_to_rad(got, ur10), ur10, rec.period)
    assert "loop 1/1: completed" in out


def test_a_live_override_carries_over_to_the_next_loop(recording, ur10):
    rec = base_of(recording, ur10)
    tb, control = Lockstep(), OverrideControl()
    _at_cycle(tb, 40, lambda: control.set(0.5))
    code, tb, out, err = run([str(recording), "--profile", "ur10", "--loop", "2"], tb, control)
    assert code == 0, err
    (change,) = _changes(err)
    assert "loop 2/2: override 50% from the start" in err
    first = to_counts(SampledTrajectory(_expected(rec, [change]), rec.period), ur10)
    second = to_counts(warp_start(rec, 0.5).trajectory(), ur10)
    got = latched(tb)
    assert len(got) == len(first) + len(second) + 2 * SETTLE
    assert np.array_equal(got[: len(first)], first)
    assert np.array_equal(got[len(first) + SETTLE: len(first) + SETTLE + len(second)], second)
    assert "loop 2/2: completed" in out
