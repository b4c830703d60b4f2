"""The servo loop's splice (vsgate.streaming.servo_loop.ServoLoop.splice): a re-timed rest replaces the samples of
the running motion after a given sample, taken at the start of a cycle only if that sample's successor has not gone
out. Six simulated CiA 402 drives on a python-can virtual bus, real canopen stack, paced by the lock-step clock
(every figure counted in cycles, none in wall-clock time)."""
from __future__ import annotations

import numpy as np
import pytest

from vsgate.errors import SafetyError
from vsgate.planner.samples import SampledTrajectory


@pytest.fixture
def rig(loop_rig):
    return loop_rig


def slower_tail(rig, traj: SampledTrajectory, after: int, stretch: int = 2) -> SampledTrajectory:
    """The rest of ``traj`` after sample ``after``, played ``stretch`` times slower (each step split evenly)."""
    rest = traj.q[after:]
    t = np.arange(1, (len(rest) - 1) * stretch + 1) / stretch
    q = np.stack([np.interp(t, np.arange(len(rest)), rest[:, j]) for j in range(rest.shape[1])], axis=1)
    return SampledTrajectory(q, traj.period)


def test_an_accepted_splice_replaces_the_rest_and_the_drives_latch_head_then_tail(rig):
    traj = rig.quintic([0.2, -0.15, 0.1, 0.3, -0.3, 0.25], duration=0.4)
    answers = []

    def splice_now():  # in the loop thread, between two cycles: the next cycle takes it
        run = rig.loop.motion
        answers.append((run.sample, rig.loop.splice(run, run.sample, slower_tail(rig, traj, run.sample), wait=False)))

    rig.lockstep.at(20, splice_now)
    result = rig.run(traj)
    after, req = answers[0]
    assert req.done.is_set() and req.accepted
    tail = slower_tail(rig, traj, after)
    expected = np.concatenate([rig.expected_counts(traj)[:after + 1], rig.expected_counts(tail)])
    assert result.completed
    n, settle = len(expected), rig.loop.settle_cycles
    assert result.stats.cycles == n + settle and result.stats.n_samples == n
    for j, node in enumerate(rig.loop.node_ids):
        latched = [e.counts for e in rig.latch_log(node)[: n + settle]]
        assert latched == expected[:, j].tolist() + [expected[-1, j]] * settle


def test_a_late_splice_is_refused_and_changes_nothing(rig):
    traj = rig.quintic([0.1, 0.1, -0.1, 0.2, -0.2, 0.1], duration=0.3)
    answers = []

    def too_late():
        run = rig.loop.motion
        answers.append(rig.loop.splice(run, run.sample - 1, slower_tail(rig, traj, run.sample - 1), wait=False))

    rig.lockstep.at(15, too_late)
    result = rig.run(traj)
    req = answers[0]
    assert req.done.is_set() and not req.accepted and "already sent" in req.reason
    assert result.completed and result.stats.n_samples == traj.n_samples
    expected = rig.expected_counts(traj)
    for j, node in enumerate(rig.loop.node_ids):
        assert [e.counts for e in rig.latch_log(node)[: traj.n_samples]] == expected[:, j].tolist()


def test_a_tail_whose_first_step_is_too_long_is_refused_before_hand_over(rig):
    traj = rig.quintic([0.2, 0.0, 0.0, 0.0, 0.0, 0.0], duration=0.4)
    errors = []

    def jump():
        run = rig.loop.motion
        bad = SampledTrajectory(traj.q[run.sample:] + 0.05, traj.period)  # 0.05 rad in one cycle
        try:
            rig.loop.splice(run, run.sample, bad, wait=False)
        except SafetyError as exc:
            errors.append(str(exc))

    rig.lockstep.at(10, jump)
    result = rig.run(traj)
    assert errors and "trajectory refused" in errors[0]
    assert result.completed and result.stats.n_samples == traj.n_samples


def test_an_accepted_splice_drops_the_motion_queued_behind(rig):
    first = rig.quintic([0.1, -0.1, 0.1, 0.1, -0.1, 0.1], duration=0.3)
    back = SampledTrajectory(first.q[::-1].copy(), first.period)
    queued = []

    def queue_then_splice():
        queued.append(rig.loop.submit(back))
        run = rig.loop.motion
        rig.loop.splice(run, run.sample, slower_tail(rig, first, run.sample), wait=False)

    rig.lockstep.at(10, queue_then_splice)
    result = rig.run(first)
    dropped = queued[0].wait(30.0)
    assert result.completed
    assert not dropped.completed and "re-timed" in dropped.cause.message
