"""A live speed override takes effect within 3 cycles of the request (issue #19 item 3), in a single move, a
blended program, during an approach and during a resume, with the joint velocity and acceleration limits held
across the splice: the real servo loop, LoopMotion and PathControl on simulated CiA 402 drives (python-can
virtual bus, canopen), paced by the lock-step clock (tests/test_path_stop_table.py's rig).

Each override is asked for from a lock-step hook, i.e. in the loop thread between two cycles with the loop
standing still until the override has handed its first part to the loop; what is asserted is the sequence
(which sample first differs from the samples as they were before the override, which SYNC latched it), never a
duration. A slower override's first part is the stop from the stop table (the same minimum admissible s̈ the
re-timing at the new factor starts with), taken by the loop thread at the start of the next cycle."""
from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from test_path_stop_table import PROGRAM, StopRig, joint, wait_for
from vsgate.planner.retiming.retime import SAMPLE_TOLERANCE


@pytest.fixture
def rig():
    r = StopRig()
    try:
        yield r
    finally:
        r.close()


def override_at(rig: StopRig, k: int, factor: float, hold_rest: bool = True) -> dict:
    """An override to ``factor`` asked for after cycle k of the next motion (call before it is handed over),
    from another thread (it waits for the loop's answers); the loop stands still until its first part is with
    the loop and, with ``hold_rest``, after the next cycle until the rest is too (or the override answered)."""
    box: dict = {}

    def call():
        try:
            box["reply"] = rig.path.override(factor)
        except Exception as exc:  # noqa: BLE001 - the test reads it
            box["error"] = exc

    def ask():
        run = rig.loop.motion
        box.update(sample=run.sample, sync=rig.loop.syncs_sent, counts=run.prepared.counts.copy(), run=run)
        thread = threading.Thread(target=call, daemon=True)
        thread.start()
        box["thread"] = thread
        wait_for(lambda: run.splice_request is not None or "reply" in box or "error" in box)

    def rest():
        run = box["run"]
        wait_for(lambda: run.splice_request is not None or "reply" in box or "error" in box)

    rig.at_cycle(k, ask)
    if hold_rest:
        rig.at_cycle(k + 1, rest)
    return box


def finish(rig: StopRig, box: dict) -> dict:
    wait_for(lambda: "thread" in box, 120.0)  # generous: the lock-step loop is slow on a loaded host
    box["thread"].join(120)
    assert "error" not in box, box.get("error")
    return box["reply"]


def first_change(box: dict, run) -> int:
    """Cycles from the request to the first setpoint that differs from the samples as they were before it
    (1: the next cycle), checked against what the drive latched at that SYNC."""
    before, after = box["counts"], run.prepared.counts
    n = min(len(before), len(after))
    differs = np.nonzero((before[:n] != after[:n]).any(axis=1))[0]
    d = int(differs[0]) if differs.size else n
    assert d > box["sample"], "a sample already sent changed"
    cycles = d - box["sample"]
    log = {e.sync_count: e.counts for e in rig_arm(run).drives[0].latch_log}
    assert log[box["sync"] + cycles] == after[d, 0]
    return cycles


_ARM: dict = {}


def rig_arm(run):
    return _ARM["arm"]


def assert_limits(rig: StopRig, run, scale: float) -> None:
    """The streamed samples (the splices included) within the move's velocity and acceleration limits (1.001),
    and their finite differences of the setpoints themselves within them too (5 %: sampling of a constant-s̈
    profile)."""
    p = rig.profile
    traj = run.prepared.trajectory
    vmax, amax = p.velocity_limits * scale, p.acceleration_limits * scale
    assert (np.abs(traj.qd) <= vmax * SAMPLE_TOLERANCE + 1e-12).all()
    assert (np.abs(traj.qdd) <= amax * SAMPLE_TOLERANCE + 1e-9).all()
    q = traj.q
    T = traj.period
    assert (np.abs(np.diff(q, axis=0)) / T <= vmax * 1.05).all()
    assert (np.abs(np.diff(q, 2, axis=0)) / T ** 2 <= amax * 1.05).all()


def check(rig: StopRig, box: dict, factor: float, scale: float) -> dict:
    reply = finish(rig, box)
    run = box["run"]
    _ARM["arm"] = rig.session.arm
    assert reply["factor"] == factor and reply["start_cycle"] == 1, reply
    assert reply.get("first_part_kind") == "stop table" and "rest_from_sample" in reply, reply
    assert first_change(box, run) <= 3 and reply["effect_cycle"] <= 3
    assert_limits(rig, run, scale)  # the samples as they now stream to their end (the rest spliced)
    return reply


def test_an_override_of_a_single_move_takes_effect_in_the_next_cycle(rig):
    q0 = rig.q()
    box = override_at(rig, 60, 0.3)
    rig.execute("exec-single", [joint(q0, q0 + np.array([1.0, -0.5, 0.5, 0.7, -0.6, 0.8]))])
    reply = check(rig, box, 0.3, 0.5)
    assert reply["from_sample"] == box["sample"]
    assert rig.path.status()["override"] == 0.3  # running at it


def test_an_override_in_a_blended_program_takes_effect_in_the_next_cycle(rig):
    request = json.loads(PROGRAM.read_text())
    box = override_at(rig, int(round(1.2 / rig.profile.servo_period)), 0.4)
    rig.execute("exec-program", [request])
    check(rig, box, 0.4, 1.0)


def test_an_override_during_the_approach_takes_effect_in_the_next_cycle(rig):
    q0 = rig.q()
    qa = q0 + np.array([0.6, -0.3, 0.4, 0.4, -0.3, 0.5])
    approach, main = joint(q0, qa), joint(qa, qa + np.array([0.4, 0.2, -0.3, 0.3, 0.2, -0.2]))
    box = override_at(rig, 40, 0.2)
    rig.execute("exec-approach", [approach, main])
    reply = check(rig, box, 0.2, 0.5)
    assert reply["leg"] == 0


def test_an_override_during_a_resume_takes_effect_in_the_next_cycle(rig):
    q0 = rig.q()
    request = joint(q0, q0 + np.array([-0.9, 0.4, -0.5, -0.6, 0.5, -0.7]))
    stop = rig.stop_at(60, "exec-first")
    rig.execute("exec-first", [request])
    assert rig.reply(stop)["resumable"] is True
    point, samples, legs = rig.path.resume_samples()
    box = override_at(rig, 30, 0.5)
    rig.execute("exec-resume", legs=legs, samples=samples)
    check(rig, box, 0.5, 0.5)


def test_a_path_stop_during_an_overrides_stop_part_keeps_that_stop(rig):
    """The path stop asked for while the override's first part (a stop) runs and its rest is not spliced yet:
    the motion is on a stop along the path already, which the loop keeps (start_cycle 1, no quick stop), even
    with no stop of the re-timed samples in the table."""
    q0 = rig.q()
    box = override_at(rig, 60, 0.1, hold_rest=False)

    def forget(run):
        table = rig.path._tracked.table
        table.close()
        table.entries.clear()

    stop = rig.stop_at(61, "exec-stop-part", before=forget)
    rig.execute("exec-stop-part", [joint(q0, q0 + np.array([1.0, -0.5, 0.5, 0.7, -0.6, 0.8]))])
    reply = rig.reply(stop)
    assert reply["mode"] == "path" and reply["start_cycle"] == 1 and reply["from_sample"] == stop["sample"], reply
    assert reply["resumable"] is True
    override = finish(rig, box)
    assert override["start_cycle"] == 1 and "rest_from_sample" not in override, override
