"""FollowingWatch on its own: the answer-to-SYNC matching when answers go missing (a lost TPDO1 or a SYNC the
drive skipped: counting cannot tell that from a late answer). A drive that follows exactly is never a
following error however many answers it skips, as long as its target stays within the window of the last
position actual it answered; once the target has moved on beyond it (after more than FROZEN_ANSWERS + delay
SYNCs of silence), the loop cannot tell the drive follows and stops the arm (``feedback_lost``). One that
does not follow is a fault, whichever SYNC it answered."""
from __future__ import annotations

import struct

from drivers.cia402_monitor import Tpdo1Feedback
from vsgate.profile import load_profile
from vsgate.streaming.following import FROZEN_ANSWERS, FollowingWatch

PROFILE = load_profile("ur10")


def answer(feedback: Tpdo1Feedback, position: int) -> None:
    feedback.on_tpdo(0x181, bytearray(struct.pack("<Hi", 0x0027, int(position))), 0.0)


def run(skipped: set[int], follows: bool, cycles: int = 120, moving: bool = True) -> list:
    """Joint 1 moves 0.03 rad per cycle (3 cycles of lag are about the 0.1 rad window); its drive answers
    SYNC k with the target of SYNC k - 1 (delay 1) when it ``follows``, else stands still, and sends no answer
    to the SYNCs in ``skipped``. Returns the faults the watch raised."""
    feedback = [Tpdo1Feedback(d.node_id, clock=lambda: 0.0) for d in PROFILE.drives]
    watch = FollowingWatch(PROFILE, feedback, history=50)
    cpr = abs(PROFILE.drives[0].counts_per_rad)
    targets = [[int(round(0.03 * k * cpr * moving))] + [0] * 5 for k in range(cycles + 1)]
    faults = []
    for k in range(1, cycles + 1):
        watch.latched(k, targets[k])
        for j, f in enumerate(feedback):
            if j == 0 and k in skipped:
                continue
            answer(f, targets[k - 1][j] if (follows or j) else 0)
        fault = watch.check(float(k), k, targets[k], first_sync=1)
        if fault is not None:
            faults.append(fault)
    return faults


def test_a_following_drive_that_skips_answers_is_no_following_error():
    skipped = {20, 21, 22, 23, 40, 41, 42, 43, 60, 61, 80}  # up to FROZEN_ANSWERS + delay in a row
    assert FROZEN_ANSWERS + PROFILE.streaming.feedback_delay_cycles == 4
    assert run(skipped, follows=True) == []


def test_a_following_drive_silent_while_its_target_moves_beyond_the_window_is_stopped_not_while_holding():
    skipped = set(range(40, 49))  # 9 SYNCs without an answer
    faults = run(skipped, follows=True)
    assert faults and faults[0].kind == "feedback_lost" and faults[0].detected_at == 44.0, faults
    assert faults[0].message == ("node 1 (shoulder_pan_joint): no TPDO1 for 5 SYNCs while the target moved 0.18 rad "
                                 "from the last position actual answered (beyond the following window 0.1 rad; "
                                 "cycle 44 of the motion)")
    assert run(skipped, follows=True, moving=False) == []  # holding: the feedback timeout's business


def test_a_drive_that_does_not_follow_is_a_following_error_even_while_skipping():
    for skipped in (set(), {5, 6, 7}):
        faults = run(skipped, follows=False)
        assert faults and faults[0].kind in ("following_error", "frozen_feedback"), faults
        assert faults[0].node_id == PROFILE.drives[0].node_id
        assert "node 1 (shoulder_pan_joint)" in faults[0].message

