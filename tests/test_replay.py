"""vsgate-replay (vsgate/commands/replay.py over the vsgate.replay library) end to end through ``main(argv)``: simulated CiA 402 drives in-process
(``--sim-drives``) on a python-can virtual bus (a unique channel per test), the real canopen master and the
streamer, in lockstep with a manual clock (drivers.sim.clock.Lockstep): no wall-clock assertion anywhere.

A listener bus on the same virtual channel sees every frame anyone sends, so "nothing sent" is checked on the
bus itself.
"""
from __future__ import annotations

import dataclasses
import io
import itertools
import json
import os
import shutil
import signal

import can
import numpy as np
import pytest

from drivers.cia402_objects import Cia402State, RPDO1_STRUCT, Sync
from drivers.sim.clock import Lockstep
from vsgate.commands.replay import main
from vsgate.errors import SafetyError
from vsgate.recording.reader import read_recording, write_plan_npz
from vsgate.recording.writer import RecordingStore
from vsgate.replay.prepare import retime
from vsgate.planner.samples import SampledTrajectory
from sim_helpers import quintic

_channels = itertools.count()
DELTA = np.array([0.3, -0.2, 0.25, 0.4, -0.3, 0.5])
SETTLE = 5  # the streamer's settle cycles
STOPPED = (Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED, Cia402State.FAULT_REACTION_ACTIVE,
           Cia402State.FAULT)


@pytest.fixture(scope="module")
def files(ur10, tmp_path_factory):
    """Plan NPZs (out-and-back loop, one-way move) and a recording of the out-and-back plan made by the tool."""
    d = tmp_path_factory.mktemp("replay")
    p = ur10.servo_period
    there = quintic(ur10.home, DELTA, p)
    loop = np.concatenate([there, there[::-1][1:]])
    out = {"loop_npz": write_plan_npz(d / "loop.npz", loop, p), "oneway_npz": write_plan_npz(d / "oneway.npz", there, p),
           "loop_q": loop, "oneway_q": there}
    code, tb, _, _ = run([str(out["loop_npz"]), "--profile", "ur10", "--record-dir", str(d / "rec")])
    assert code == 0
    (side,) = RecordingStore(d / "rec").recordings()
    out["recording"] = side.with_suffix(".log")
    out["dir"] = d
    return out


def run(argv, tb: Lockstep | None = None, listen: bool = False):
    """main() on a fresh virtual channel with simulated drives. Returns (exit code, timebase, stdout, stderr)
    and, with listen=True, every frame seen on the bus as the 5th item."""
    channel = f"test-replay-{next(_channels)}"
    tb = tb or Lockstep()
    listener = can.Bus(interface="virtual", channel=channel) if listen else None
    out, err = io.StringIO(), io.StringIO()
    args = list(argv)
    if "--can" not in args:
        args += ["--can", f"virtual:{channel}"]
    if "--sim-drives" not in args and "--dry-run" not in args:
        args.append("--sim-drives")
    if "--record-dir" not in args and "--no-record" not in args:
        args.append("--no-record")
    try:
        code = main(args, timebase=tb, out=out, err=err)
    finally:
        frames = []
        if listener is not None:
            while (m := listener.recv(timeout=0)) is not None:
                frames.append(m)
            listener.shutdown()
    result = (code, tb, out.getvalue(), err.getvalue())
    return result + (frames,) if listen else result


def latched(tb: Lockstep) -> dict[int, list[int]]:
    """What every drive latched during the motions (the servo loop holds the arm between them)."""
    ranges = [(first, first + cycles) for first, cycles in tb.loop.recent_motions]
    return {d.node_id: [e.counts for e in d.latch_log if any(a <= e.sync_count < b for a, b in ranges)]
            for d in tb.arm}


def motion_frames(frames) -> list:
    """SYNC frames and RPDO1 frames (setpoints or quick stops) among ``frames``."""
    return [m for m in frames if m.arbitration_id == Sync.COB_ID or 0x201 <= m.arbitration_id <= 0x27F]


# --------------------------------------------------------------------------- replaying recordings

def test_replayed_recording_is_latched_frame_for_frame_and_loops_are_honoured(files, ur10, tmp_path):
    rec = read_recording(files["recording"], ur10)
    n_cycles = rec.cycles.n_cycles
    assert n_cycles == len(files["loop_q"]) + SETTLE
    code, tb, out, err = run([str(files["recording"]), "--profile", "ur10", "--loop", "3", "--verify",
                              "--record-dir", str(tmp_path / "again")])
    assert code == 0, err
    got = latched(tb)
    for j, d in enumerate(ur10.drives):
        recorded = rec.cycles.targets[:, j].tolist()
        assert got[d.node_id] == recorded * 3  # every SYNC of every loop latched exactly the recorded target
    assert out.count("completed") == 3 and "loop 3/3: completed" in out
    # each loop was recorded again, and that recording decodes to the same targets
    again = RecordingStore(tmp_path / "again").recordings()
    assert len(again) == 3
    for side in again:
        assert np.array_equal(read_recording(side.with_suffix(".log"), ur10).cycles.targets, rec.cycles.targets)
    # one interface name on every line, both directions (the virtual channel), and the bus in the sidecar
    bus = json.loads(again[0].read_text())["bus"]
    channels = {line.split()[1] for line in again[0].with_suffix(".log").read_text().splitlines()}
    assert bus.startswith("virtual:test-replay-") and channels == {bus.split(":", 1)[1]}
    # loops 2 and 3 start where loop 1 settled (a residual following error, or none once the drives had time to
    # settle fully: how long depends on the host), not at rest on the setpoint as the recording did: close to
    # the recorded feedback
    dev = verified_deviations(out)
    assert len(dev) == ur10.dof and 0 <= max(dev) < 1e-4


def verified_deviations(out: str) -> list[float]:
    assert "verify: peak deviation per joint (rad)" in out
    return [float(line.split("feedback vs recorded feedback ")[1].split(";")[0])
            for line in out.splitlines() if "feedback vs recorded feedback" in line]


def test_verify_of_a_single_replay_matches_the_recorded_feedback_exactly(files, ur10):
    code, tb, out, err = run([str(files["recording"]), "--profile", "ur10", "--verify"])
    assert code == 0, err
    assert verified_deviations(out) == [0.0] * ur10.dof  # deterministic simulated drives, same start state
    assert "feedback vs setpoints 1.5" in out  # the following error is reported too


def test_plan_file_replay_latches_its_counts(files, ur10):
    code, tb, out, err = run([str(files["loop_npz"]), "--profile", "ur10"])
    assert code == 0, err
    expected = np.stack([d.to_counts(files["loop_q"][:, j]) for j, d in enumerate(ur10.drives)], axis=1)
    for j, d in enumerate(ur10.drives):
        got = latched(tb)[d.node_id]
        assert got == expected[:, j].tolist() + [int(expected[-1, j])] * SETTLE


# --------------------------------------------------------------------------- rate

def test_rate_half_doubles_the_duration_along_the_same_path(files, ur10, tmp_path):
    q = files["loop_q"]
    n = len(q)
    code, tb, out, err = run([str(files["loop_npz"]), "--profile", "ur10", "--rate", "0.5",
                              "--record-dir", str(tmp_path / "slow")])
    assert code == 0, err
    (side,) = RecordingStore(tmp_path / "slow").recordings()
    sidecar = json.loads(side.read_text())
    assert sidecar["n_samples"] == 2 * (n - 1) + 1
    assert sidecar["plan_summary"]["duration"] == pytest.approx(2 * (n - 1) * ur10.servo_period)
    slow = read_recording(side.with_suffix(".log"), ur10).trajectory.q
    # same path: every second re-timed sample is an original sample (to within a count)
    count = np.array([1.0 / abs(d.counts_per_rad) for d in ur10.drives])
    assert np.all(np.abs(slow[::2] - q) <= count)
    # and feasible: finite-difference velocity and acceleration are half / a quarter of the original's, within limits
    v_fast, v_slow = np.abs(np.diff(q, axis=0)).max(0), np.abs(np.diff(slow, axis=0)).max(0)
    assert np.all(v_slow / ur10.servo_period <= ur10.velocity_limits)
    assert np.allclose(v_slow, v_fast / 2, rtol=0.02)
    assert "rate 0.5" in out
    assert latched(tb)[1][-1] == int(ur10.drives[0].to_counts(q[-1, 0]))


def test_retime_is_exact_at_rate_one_and_rounds_the_duration_up():
    q = quintic(np.zeros(2), np.array([1.0, -0.5]), 0.004)
    traj = SampledTrajectory(q, 0.004)
    same, eff = retime(traj, 1.0)
    assert same is traj and eff == 1.0
    slower, eff = retime(traj, 0.3)
    assert slower.n_samples - 1 == int(np.ceil(100 / 0.3)) and eff <= 0.3
    assert np.array_equal(slower.q[0], q[0]) and np.array_equal(slower.q[-1], q[-1])


@pytest.mark.parametrize("rate, what", [("2", "velocity 3.1"), ("1.2", "joint 0 (shoulder_pan_joint): acceleration 12.")])
def test_rate_that_exceeds_a_limit_is_refused_before_the_bus(files, rate, what):
    # the recorded motion peaks at 75 % of wrist_3's velocity limit and 90 % of shoulder_pan's acceleration limit
    code, tb, out, err, frames = run([str(files["loop_npz"]), "--profile", "ur10", "--rate", rate], listen=True)
    assert code == 7
    assert what in err and "exceeds the limit" in err and f"re-timed at --rate {rate}; use a lower --rate" in err
    assert frames == [] and tb.arm is None


# --------------------------------------------------------------------------- refusals before the first frame

def _damage(kind: str, src, dst_dir):
    log = dst_dir / f"{kind}.log"
    shutil.copy(src, log)
    shutil.copy(src.with_suffix(".json"), log.with_suffix(".json"))
    lines = log.read_text().splitlines(keepends=True)
    if kind == "truncated":
        raw = log.read_bytes()
        log.write_bytes(raw[: int(len(raw) * 0.6)])
    elif kind == "corrupt":
        lines[20] = "(garbage\n"
        log.write_text("".join(lines))
    elif kind == "out_of_order":
        k = next(i for i in range(60, len(lines)) if " 080#" in lines[i])
        lines[k - 1], lines[k] = lines[k], lines[k - 1]
        log.write_text("".join(lines))
    elif kind == "other_profile":
        side = json.loads(log.with_suffix(".json").read_text())
        side["node_ids"] = [11, 12, 13, 14, 15, 16]
        log.with_suffix(".json").write_text(json.dumps(side))
    return log


@pytest.mark.parametrize("kind, message", [
    ("truncated", "truncated"),
    ("corrupt", "not a candump log line"),
    ("out_of_order", "frames out of order"),
    ("other_profile", r"recorded for node ids [11, 12, 13, 14, 15, 16]"),
])
def test_bad_recordings_are_refused_before_any_frame(files, tmp_path, kind, message):
    log = _damage(kind, files["recording"], tmp_path)
    code, tb, out, err, frames = run([str(log), "--profile", "ur10"], listen=True)
    assert code == 2
    assert message in err and log.name in err
    assert frames == []  # not even the bus was opened
    assert tb.arm is None


def test_start_far_from_the_actual_positions_is_refused_naming_every_joint(files, ur10):
    start = ur10.home.copy()
    start[1] += 0.05
    start[4] -= 0.2
    initial = ",".join(repr(float(x)) for x in start)
    code, tb, out, err, frames = run([str(files["loop_npz"]), "--profile", "ur10", "--sim-initial", initial],
                                     listen=True)
    assert code == 7
    assert "first setpoint is not where the arm stands" in err
    assert "joint 1 (shoulder_lift_joint): 0.05 rad TOO FAR" in err
    assert "joint 4 (wrist_2_joint): 0.2 rad TOO FAR" in err and "joint 0 (shoulder_pan_joint): 0 rad;" in err
    # booted and held by the servo loop where the arm stood, but not one setpoint of the refused motion
    for d in ur10.drives:
        targets = {RPDO1_STRUCT.unpack(bytes(m.data))[1] for m in motion_frames(frames)
                   if m.arbitration_id == 0x200 + d.node_id}
        assert targets == {int(d.to_counts(start[d.node_id - 1]))}
    assert all(latched(tb)[d.node_id] == [] for d in ur10.drives)


def test_dry_run_sends_nothing(files):
    code, tb, out, err, frames = run([str(files["recording"]), "--profile", "ur10", "--dry-run", "--sim-drives",
                                      "--loop", "4", "--rate", "0.5"], listen=True)
    assert code == 0, err
    assert frames == [] and tb.arm is None and tb.master is None
    assert "duration: 1.6000 s per loop, 6.4000 s in total" in out
    assert "bus load: " in out and "50.6%" in out
    assert "peak velocity per joint" in out and "shoulder_pan_joint: 0.70" in out
    assert "dry run: nothing sent on the bus" in out


# --------------------------------------------------------------------------- loops that do not close

def test_open_loop_is_refused_without_return_move(files):
    code, tb, out, err, frames = run([str(files["oneway_npz"]), "--profile", "ur10", "--loop", "2"], listen=True)
    assert code == 7
    assert "loop refused: the motion ends 0.5 rad from its start at joint 5 (wrist_3_joint)" in err
    assert "--return-move" in err and frames == []


def test_a_jump_within_the_start_tolerance_still_needs_a_return_move(ur10, tmp_path):
    """0.005 rad passes the streamer's start tolerance (0.01 rad), but from rest in one 4 ms cycle it is
    300 rad/s²: the loop seam is held to the acceleration limit."""
    q = quintic(ur10.home, np.array([0.005, 0, 0, 0, 0, 0]), ur10.servo_period)
    npz = write_plan_npz(tmp_path / "tiny.npz", q, ur10.servo_period)
    code, tb, out, err = run([str(npz), "--profile", "ur10", "--loop", "2", "--dry-run"])
    assert code == 7 and "ends 0.005 rad from its start at joint 0" in err and "acceleration limit" in err
    code, tb, out, err = run([str(npz), "--profile", "ur10", "--loop", "2", "--dry-run", "--return-move"])
    assert code == 0, err
    assert "return move between loops" in out


def test_return_move_brings_the_arm_back_between_loops(files, ur10):
    q = files["oneway_q"]
    n = len(q)
    code, tb, out, err = run([str(files["oneway_npz"]), "--profile", "ur10", "--loop", "2", "--return-move"])
    assert code == 0, err
    assert "return move before loop 2: completed" in out and "loop 2/2: completed" in out
    expected = np.stack([d.to_counts(q[:, j]) for j, d in enumerate(ur10.drives)], axis=1)
    for j, d in enumerate(ur10.drives):
        got = latched(tb)[d.node_id]
        first, back, second = got[: n + SETTLE], got[n + SETTLE: -(n + SETTLE)], got[-(n + SETTLE):]
        assert first == second == expected[:, j].tolist() + [int(expected[-1, j])] * SETTLE
        assert back[0] == pytest.approx(expected[-1, j], abs=2) and back[-1] == expected[0, j]
        # the return move respects the velocity limit at every step
        step = np.abs(np.diff(back)) / abs(d.counts_per_rad) / ur10.servo_period
        assert step.max() <= ur10.velocity_limits[j] * 1.001


# --------------------------------------------------------------------------- windows

def test_window_must_start_and_end_at_rest(files):
    # the apex of the out-and-back motion (t = 0.4 s) is at rest: the return leg alone is fine
    code, tb, out, err = run([str(files["loop_npz"]), "--profile", "ur10", "--from", "0.4", "--dry-run"])
    assert code == 0, err
    assert "101 samples every 4 ms from sample 100" in out
    code, tb, out, err = run([str(files["loop_npz"]), "--profile", "ur10", "--from", "0.2", "--dry-run"])
    assert code == 7 and "at the first sample, starting from rest exceeds the limit" in err
    code, tb, out, err = run([str(files["loop_npz"]), "--profile", "ur10", "--to", "9", "--dry-run"])
    assert code == 2 and "--to 9.0 s is after the end of the motion (0.8000 s)" in err


# --------------------------------------------------------------------------- stopping

@pytest.mark.parametrize("sig,reason", [(signal.SIGINT, "Ctrl-C"), (signal.SIGTERM, "SIGTERM")])
def test_ctrl_c_quick_stops_the_drives_of_a_forever_replay(files, ur10, sig, reason):
    per_loop = len(files["loop_q"]) + SETTLE
    tb = Lockstep()

    def ctrl_c():  # in the third loop; the cycle thread waits until the main thread's handler asked for the stop
        os.kill(os.getpid(), sig)
        assert tb.loop._wait_for(lambda: tb.loop._stop_reason is not None or not tb.loop.busy, 10.0)

    tb.at(2 * per_loop + 40, ctrl_c)
    code, tb, out, err, frames = run([str(files["loop_npz"]), "--profile", "ur10", "--forever"], tb=tb,
                                     listen=True)
    assert code == 130
    assert "loop 2: completed" in out
    assert "stopped in loop 3" in err and f"quick stop sent to every drive ({reason})" in err
    for d in tb.arm:
        assert d.state in STOPPED, f"node {d.node_id} still {d.state}"
    # after the first quick-stop frame no setpoint with 'enable operation' follows
    rpdos = [m for m in frames if 0x201 <= m.arbitration_id <= 0x27F]
    cws = [RPDO1_STRUCT.unpack(bytes(m.data))[0] for m in rpdos]
    first_stop = cws.index(0x0002)
    # the very next cycle after Ctrl-C is the quick stop: the cycle before it carried sample 39 of loop 3
    # (the servo loop held the arm between the loops, so count from the stop backwards)
    last = [RPDO1_STRUCT.unpack(bytes(m.data))[1] for m in rpdos[first_stop - ur10.dof:first_stop]]
    assert last == [int(d.to_counts(files["loop_q"][39, j])) for j, d in enumerate(ur10.drives)]
    assert all(cw == 0x000F for cw in cws[first_stop - ur10.dof:first_stop])
    assert all(cw == 0x0002 for cw in cws[first_stop:])
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_a_drive_fault_stops_the_replay_and_is_reported(files, ur10, tmp_path):
    tb = Lockstep()
    tb.at(30, lambda: tb.arm.drive(3).inject_fault(0x2310))
    code, tb, out, err = run([str(files["loop_npz"]), "--profile", "ur10", "--loop", "2",
                              "--record-dir", str(tmp_path)], tb=tb)
    assert code == 6
    assert "loop 1/2 stopped by a fault" in err and "node 3" in err
    assert "loop 2/2" not in out
    for d in tb.arm:
        assert d.state in STOPPED
    # the stopped run was recorded; replaying it is refused: it ends in motion
    (side,) = RecordingStore(tmp_path).recordings()
    assert json.loads(side.read_text())["result"]["completed"] is False
    code, tb, out, err = run([str(side.with_suffix(".log")), "--profile", "ur10", "--dry-run"])
    assert code == 7 and "at the last sample, stopping there exceeds the limit" in err


def test_bad_options_are_named(files):
    for argv, msg in ((["--rate", "0"], "--rate: 0.0 must be a positive number"),
                      (["--loop", "0"], "--loop: 0 must be >= 1"),
                      (["--from", "0.5", "--to", "0.1"], "--from 0.5 must be before --to 0.1"),
                      (["--can", "socketcan:can0/x"], "is not a network interface name")):
        code, tb, out, err = run([str(files["loop_npz"]), "--profile", "ur10", *argv])
        assert code == 2 and msg in err, err


def test_a_real_time_optimal_plan_replays_in_loops_and_at_half_rate(ur10, tmp_path):
    """vsgate.plan output (limits reached on some joint) written by vsgate.planner.trajectory_io, as vsgate plan --out
    does: accepted at rate 1 (the finite-difference acceleration check does not refuse a feasible plan),
    re-timed at 0.5, looped."""
    import vsgate
    from vsgate.planner.trajectory_io import write_samples

    goal = ur10.home + np.array([0.6, -0.3, 0.4, -0.5, 0.6, 0.9])
    plan = vsgate.plan({"profile": "ur10", "grid": 300,
                        "path": {"kind": "joint", "waypoints": [ur10.home.tolist(), goal.tolist(),
                                                                ur10.home.tolist()]}})
    npz, csv = write_samples(plan.samples, tmp_path / "plan", "ur10", ur10.joint_names)
    code, tb, out, err = run([str(csv), "--profile", "ur10", "--dry-run"])
    assert code == 0, err
    assert f"duration: {plan.duration:.4f} s per loop" in out
    code, tb, out, err = run([str(npz), "--profile", "ur10", "--rate", "0.5", "--loop", "2"])
    assert code == 0, err
    n_slow = 2 * (len(plan.samples.t) - 1) + 1
    assert all(len(t) == 2 * (n_slow + SETTLE) for t in latched(tb).values())
    assert "loop 2/2: completed" in out


def test_console_script_dry_run_in_its_own_process(files):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "vsgate.commands.replay", str(files["recording"]), "--profile", "ur10",
                           "--dry-run"], capture_output=True, text=True, timeout=120,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert proc.returncode == 0, proc.stderr
    assert "dry run: nothing sent on the bus" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "vsgate.commands.replay", str(files["recording"]), "--profile", "ur10",
                           "--rate", "-1"], capture_output=True, text=True, timeout=120,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert proc.returncode == 2 and "vsgate-replay: error: --rate: -1.0 must be a positive number" in proc.stderr


def test_replay_over_a_loopback_remote_bus(files, ur10):
    """python-can-remote server (child process, 127.0.0.1) serving a virtual backend; drives and master are
    its clients."""
    from drivers.bus import RemoteBusServer

    with RemoteBusServer(channel=f"test-replay-remote-{next(_channels)}") as server:
        code, tb, out, err = run([str(files["recording"]), "--profile", "ur10", "--can", server.spec])
    assert code == 0, err
    rec = read_recording(files["recording"], ur10)
    for j, d in enumerate(ur10.drives):
        assert latched(tb)[d.node_id] == rec.cycles.targets[:, j].tolist()


def test_torque_check_for_faster_replays(files, ur10):
    from vsgate.streaming.checks import check_torque, joint_torques

    traj = SampledTrajectory(files["loop_q"], ur10.servo_period)
    peak = check_torque(traj, ur10)
    assert np.all(peak > 0) and np.all(peak <= ur10.torque_limits)
    # gravity alone holds the shoulder: the torque at rest is the static load (RNEA at q, 0, 0)
    at_rest = joint_torques(SampledTrajectory(files["loop_q"][:1].repeat(3, axis=0), ur10.servo_period), ur10)
    assert at_rest[1, 1] > 10.0
    weak = dataclasses.replace(ur10, torque_limits=peak * np.array([1, 0.5, 1, 1, 1, 1]))
    with pytest.raises(SafetyError, match=r"joint 1 \(shoulder_lift_joint\): torque .* exceeds the limit"):
        check_torque(traj, weak)


def test_a_faster_replay_within_every_limit_is_accepted(ur10, tmp_path):
    q = quintic(ur10.home, DELTA, ur10.servo_period, duration=0.8)  # 37 % of wrist_3's velocity limit
    npz = write_plan_npz(tmp_path / "slow.npz", q, ur10.servo_period)
    code, tb, out, err = run([str(npz), "--profile", "ur10", "--rate", "1.5", "--dry-run"])
    assert code == 0, err
    assert "rate 1.49" in out or "rate 1.5" in out
    assert "duration: 0.5360 s per loop" in out  # ceil(0.8 / 1.5 / 4 ms) = 134 cycles


# --------------------------------------------------------------------------- recordings of earlier versions

#: a 0.2 s one-way motion from the ur10 home recorded by vsgate at commit ca3ad0f, before recording and replay
#: were restructured (tests/data/make_pre_restructure_recording.py says how)
OLD_RECORDING = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data",
                             "20261215T025120.400957Z-ur10-replay-loop.log")


def test_a_recording_written_before_the_restructure_still_replays(ur10):
    rec = read_recording(OLD_RECORDING, ur10)
    assert rec.kind == "recording" and rec.notes == []
    assert rec.trajectory.n_samples == 51 and rec.cycles.n_cycles == 51 + SETTLE
    assert np.allclose(rec.trajectory.q[0], ur10.home, atol=1e-5)  # it starts at home ...
    assert not np.allclose(rec.trajectory.q[-1], ur10.home, atol=1e-3)  # ... and moves
    code, tb, out, err, frames = run([OLD_RECORDING, "--profile", "ur10", "--dry-run"], listen=True)
    assert code == 0, err
    assert "51 samples every 4 ms from sample 0" in out and "duration: 0.2000 s per loop" in out
    assert frames == [] and tb.arm is None
    code, tb, out, err = run([OLD_RECORDING, "--profile", "ur10", "--verify"])
    assert code == 0, err
    assert "loop 1/1: completed 51 samples" in out
    for j, d in enumerate(ur10.drives):  # every recorded target latched again, settle cycles included
        assert latched(tb)[d.node_id] == rec.cycles.targets[:, j].tolist()
    assert max(verified_deviations(out)) < 1e-6  # the simulated drives follow as they did then
