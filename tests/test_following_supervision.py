"""The servo loop's own following supervision (vsgate.streaming.following) against simulated drives: a window
exceeded quick-stops in the cycle its answer is seen, a drive whose feedback freezes is a fault, and a drive
that answers late is "no feedback yet", never a following error. Lock-step pacing on one manual clock (see
tests/test_servo_loop.py): every figure is counted in cycles, none in wall-clock time."""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from drivers.cia402_objects import TPDO1_STRUCT, Cia402State, FollowingErrorWindow
from test_servo_loop import assert_all_stopped, assert_quick_stop_follows
from vsgate.profile import load_profile


def profile_with(**streaming):
    base = load_profile("ur10")
    return dataclasses.replace(base, streaming=dataclasses.replace(base.streaming, **streaming))


def elbow_only(rig, amount: float, duration: float = 0.4):
    delta = np.zeros(rig.profile.dof)
    delta[2] = amount
    return rig.quintic(delta, duration=duration)


def drive_window_off(rig, node_id: int) -> None:
    """The drive stops supervising its own following error (0x6065 = 0xFFFFFFFF, by SDO)."""
    rig.master.drives[node_id - 1].node.sdo[FollowingErrorWindow.INDEX].raw = FollowingErrorWindow.OFF


def recorded_positions(rig, node_id: int) -> list[int]:
    """0x6064 of every TPDO1 of ``node_id`` the run's recorder got, in order (answer i: SYNC i + 1 of the run)."""
    return [TPDO1_STRUCT.unpack(bytes(m.data))[1] for m in rig.sent
            if m.is_rx and m.arbitration_id == 0x180 + node_id]


def test_following_window_exceeded_quick_stops_in_that_cycle_for_a_drive_that_does_not_supervise(make_loop_rig):
    window = 0.004
    rig = make_loop_rig(profile_with(following_error_window=window))
    drive_window_off(rig, 3)
    traj = elbow_only(rig, 0.3)
    counts = rig.expected_counts(traj)[:, 2]
    result = rig.run(traj)
    cause = result.cause
    assert (cause.kind, cause.node_id, cause.code) == ("following_error", 3, None)
    # the loop's own figure, on matching cycles: answer to SYNC i + 1 against the target of SYNC i (delay 1)
    cpr = abs(rig.profile.drives[2].counts_per_rad)
    delay = rig.profile.streaming.feedback_delay_cycles
    positions = recorded_positions(rig, 3)
    errors = [abs(p - counts[i - delay]) / cpr for i, p in enumerate(positions) if i >= delay]
    first = next(i for i, e in enumerate(errors) if e > window) + delay  # 0-based answer index
    cycle = first + 1
    assert result.stats.samples_sent == cycle  # seen at the start of the next cycle: its quick stop goes out instead
    assert_quick_stop_follows(rig, cycle)
    assert_all_stopped(rig, result)
    assert f"node 3 (elbow_joint): following error {errors[first - delay]:.4g} rad exceeds the window {window:g} rad" \
        in cause.message and f"cycle {cycle} of the motion" in cause.message
    assert result.stats.peak_following_error[2] > window
    # the drive itself saw nothing: no EMCY, no fault, only the loop's quick stop
    assert rig.drive(3).emcy_log == [] and rig.drive(3).state is Cia402State.QUICK_STOP_ACTIVE
    assert result.to_dict()["outcome"] == "fault"


def test_a_drive_whose_feedback_freezes_while_its_target_moves_is_a_fault(loop_rig):
    """Drive 3 stops taking setpoints (its RPDO1 frames are lost): it keeps answering every SYNC with the same
    position actual while the loop's targets move on."""
    rig = loop_rig
    traj = elbow_only(rig, 0.6, duration=0.6)
    rig.drive(3).drop_frames(lambda cid, data: cid == 0x203, direction="rx")
    result = rig.run(traj)
    rig.drive(3).clear_drops()
    cause = result.cause
    assert (cause.kind, cause.node_id) == ("frozen_feedback", 3), cause
    assert "node 3 (elbow_joint): position actual frozen" in cause.message and "of the motion" in cause.message
    window = rig.profile.streaming.following_error_window
    moved = float(cause.message.split("target moved ")[1].split(" rad")[0])
    assert 0.5 * window < moved < window  # before the following window would have caught it
    positions = recorded_positions(rig, 3)
    assert len(set(positions[-3:])) == 1
    assert_quick_stop_follows(rig, result.stats.samples_sent)
    assert 5 < result.stats.samples_sent < traj.n_samples


def stall_answers(rig, syncs: int) -> dict:
    """From sample 40 on, the drives' receive thread stalls until the loop has sent ``syncs`` more SYNCs: their
    answers then come in a burst. The returned dict gets ``behind`` (SYNCs sent during the stall)."""
    state = {"armed": False}

    def stall(cid, data):  # runs in the drives' receive thread: holds every drive's frames back
        if cid == 0x80 and state.get("armed") and "behind" not in state:
            start = rig.loop.syncs_sent
            deadline = time.monotonic() + 60
            while rig.loop.syncs_sent < start + syncs and time.monotonic() < deadline:
                time.sleep(0.001)
            state["behind"] = rig.loop.syncs_sent - start
            rig.lockstep.feedback_timeout = state["feedback_timeout"]
            rig.lockstep.ticking = True
        return False

    def arm():  # no clock-driven services of the drives meanwhile (they wait for the stalled thread)
        rig.lockstep.ticking = False
        # and only a short pacing wait for their answers, held back until the stall ends however long the
        # loop waits (the default, 2 s of real time per drive, made the first stalled cycle cost 12 s); a
        # wait still, so the loop sends about 8 SYNCs, not many more, before the stall sees them
        state["feedback_timeout"], rig.lockstep.feedback_timeout = rig.lockstep.feedback_timeout, 0.05
        state["armed"] = True

    rig.drive(1).drop_frames(stall, direction="rx")
    rig.lockstep.at(40, arm)
    return state


def test_a_drive_answering_late_is_no_feedback_yet_not_a_following_error(make_loop_rig):
    """Answers 8 SYNCs late, in a burst, each for its own SYNC: comparing the latest answer with the latest
    target would be off by 8 steps (over 0.02 rad; the loop measures less); the loop compares matching cycles,
    the target moved less than the window during the silence, and the motion finishes."""
    window = 0.1
    rig = make_loop_rig(profile_with(following_error_window=window))
    traj = elbow_only(rig, 0.3)
    state = stall_answers(rig, 8)
    result = rig.run(traj)
    rig.drive(1).clear_drops()
    assert state["behind"] >= 8
    assert result.completed, result.cause
    steps = np.abs(np.diff(traj.q[40:60, 2]))
    unmatched = state["behind"] * steps.min()  # what a comparison of unmatched cycles would have seen
    assert unmatched < window
    # a window of 0.02 rad: exceeded by unmatched cycles, not by the matched ones the loop compares
    assert result.stats.peak_following_error[2] < 0.02 < unmatched


def test_a_drive_silent_while_its_target_moves_beyond_the_window_is_a_fault_before_the_feedback_timeout(
        make_loop_rig):
    """Answers held back for 40 SYNCs mid-motion (less than the feedback timeout, 50): once the target has moved
    beyond the window from the last position actual the drive answered, the loop stops the arm."""
    window = 0.1
    rig = make_loop_rig(profile_with(following_error_window=window))
    traj = elbow_only(rig, 0.3)
    stall_answers(rig, 40)
    result = rig.run(traj)
    rig.drive(1).clear_drops()
    cause = result.cause
    assert (cause.kind, cause.node_id) == ("feedback_lost", 3), cause
    silent = int(cause.message.split("no TPDO1 for ")[1].split(" SYNCs")[0])
    gap = float(cause.message.split("target moved ")[1].split(" rad")[0])
    assert gap > window and silent < 40 < rig.profile.streaming.feedback_timeout / rig.profile.servo_period
    assert "node 3 (elbow_joint)" in cause.message and "of the motion" in cause.message
    assert not result.completed and result.to_dict()["outcome"] == "fault"
    assert result.stats.samples_sent < traj.n_samples
