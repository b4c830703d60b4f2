"""An override that raises the speed takes effect within 3 cycles of the request while the re-timing side cannot
answer (issue #19 item 3): its first part is a speed-up part kept in the stop table beside the stops, taken by
the loop thread at the start of the next cycle. The real servo loop, LoopMotion and PathControl on simulated
CiA 402 drives (python-can virtual bus, canopen), paced by the lock-step clock (tests/test_path_stop_table.py's
rig), re-timing in this process (``processes=0``).

Each override is asked for from a lock-step hook (the loop stands still between two cycles) with the
re-timers' lock held: no re-timing, no stop batch, no computed first part can be answered until the next
hook, which checks that a probe call is still waiting, releases the lock and lets the rest be re-timed behind
the first part. Asserted: the sequence (which sample first differs from the samples as they were, which SYNC
latched it), the limits across the splices, and that the motion ends at its end after running at the new
factor; never a duration."""
from __future__ import annotations

import json
import threading

import numpy as np
import pytest

import vsgate
from test_path_override import _ARM, assert_limits, finish, first_change, override_at
from test_path_stop_table import PROGRAM, StopRig, joint, wait_for
from vsgate.gateway.motion_control.path_control import Leg, join_samples
from vsgate.gateway.motion_control.stop_table import UP_EVERY


@pytest.fixture
def rig():
    r = StopRig()
    try:
        yield r
    finally:
        r.close()


def start(rig: StopRig, exec_id: str, requests=None, legs=None, samples=None, factor: float = 1.0):
    """Stage (the first stops at hand), hand over, begin: the stop table's feeder fills the rest while it runs."""
    if legs is None:
        legs = [Leg(r, vsgate.plan(r).sample(rig.profile.servo_period)) for r in requests]
        samples = join_samples([lg.samples for lg in legs])
    assert rig.path.stage(exec_id, legs, factor, samples, wait=60.0)
    rig.motion.start(exec_id, samples)
    rig.path.begin(exec_id, legs, factor)
    return legs


def speed_up_at(rig: StopRig, k: int, factor: float) -> dict:
    """An override to ``factor`` asked for after cycle k of the next motion, with the re-timers' lock held from
    then until the hook after the next cycle (which releases it and holds the loop until the rest is spliced)."""
    box: dict = {}
    retimers = rig.path.retimers

    def call():
        try:
            box["reply"] = rig.path.override(factor)
        except Exception as exc:  # noqa: BLE001 - the test reads it
            box["error"] = exc

    def ask():
        run = rig.loop.motion
        table = rig.path._tracked.table
        # the speed-up parts for the next samples are kept (the feeder runs while the loop stands still)
        box["kept"] = _wait(lambda: any(a in table.ups for a in range(run.sample, run.sample + UP_EVERY)), 60.0)
        retimers._lock.acquire()  # from here the re-timers cannot answer anyone
        key = rig.path._tracked.legs[0].key
        probe = threading.Thread(target=lambda: box.setdefault("probe", retimers.from_rest(key, 0.5)), daemon=True)
        probe.start()
        box.update(sample=run.sample, sync=rig.loop.syncs_sent, counts=run.prepared.counts.copy(), run=run,
                   probe_thread=probe)
        thread = threading.Thread(target=call, daemon=True)
        thread.start()
        box["thread"] = thread
        box["handed"] = _wait(lambda: run.splice_request is not None or "reply" in box or "error" in box, 20.0)

    def rest():
        run = box["run"]
        box["spliced_blocked"] = run.splices  # the first part, taken while the re-timers were blocked
        box["probe_waited"] = "probe" not in box and box["probe_thread"].is_alive()
        retimers._lock.release()
        _wait(lambda: run.splice_request is not None or "reply" in box or "error" in box, 60.0)

    rig.at_cycle(k, ask)
    rig.at_cycle(k + 1, rest)
    return box


def _wait(pred, timeout: float) -> bool:
    try:
        wait_for(pred, timeout)
        return True
    except AssertionError:
        return False


def check(rig: StopRig, box: dict, factor: float, scale: float) -> dict:
    wait_for(lambda: "thread" in box, 120.0)
    box["thread"].join(120)
    assert "error" not in box, box.get("error")
    reply = box["reply"]
    run = box["run"]
    _ARM["arm"] = rig.session.arm
    assert box["kept"] and box["handed"], box
    assert box["spliced_blocked"] == 1 and box["probe_waited"], "the first part did not come from the table"
    assert reply["factor"] == factor and reply["first_part_kind"] == "speed-up table", reply
    assert 1 <= reply["start_cycle"] <= UP_EVERY and reply["effect_cycle"] <= 3, reply
    drive = rig.session.arm.drives[0]  # the drives latch the SYNCs after the request (they may lag the loop)
    wait_for(lambda: max(e.sync_count for e in drive.latch_log) >= box["sync"] + 3, 60.0)
    assert first_change(box, run) <= 3
    assert "rest_from_sample" in reply, reply
    assert_limits(rig, run, scale)
    assert not box["run"].done or box["run"].wait(1.0).completed
    return reply


def assert_runs_at(rig: StopRig, run, legs: list[Leg], reply: dict, factor: float) -> None:
    """After the rest's splice the motion runs at ``factor`` x the time-optimal speed of the leg it is in (the
    samples that follow ṡ* scaled), and it ends at rest at the end of the last leg."""
    traj = run.prepared.trajectory
    assert traj.sd[-1] == 0.0 and traj.s[-1] == pytest.approx(float(legs[-1].samples.s[-1]), abs=1e-12)
    leg = legs[reply["leg"]]
    a, b = reply["rest_from_sample"] + 1, leg.last + 1
    nominal = np.interp(traj.s[a:b], leg.samples.s, leg.samples.sd) / leg.planned_factor
    moving = nominal > 0.2 * nominal.max()
    ratio = traj.sd[a:b][moving] / nominal[moving]
    # ṡ* interpolated between the plan's samples (linearly: a little low where ṡ is concave in s)
    assert ratio.max() == pytest.approx(factor, rel=5e-3)
    assert (ratio <= factor * 1.005).all()


def with_override(request: dict, factor: float) -> dict:
    return {**request, "override": factor}


def test_a_speed_up_of_a_single_move_from_0_1_to_1_takes_effect_within_3_cycles(rig):
    q0 = rig.q()
    request = with_override(joint(q0, q0 + np.array([1.0, -0.5, 0.5, 0.7, -0.6, 0.8])), 0.1)
    box = speed_up_at(rig, 60, 1.0)
    legs = start(rig, "exec-up-single", [request], factor=0.1)
    reply = check(rig, box, 1.0, 0.5)
    assert reply["first_part_factor"] == 1.0
    assert_runs_at(rig, box["run"], legs, reply, 1.0)
    assert rig.path._tracked.factor == 1.0  # in force


def test_a_speed_up_from_0_3_to_0_8_starts_towards_the_ladder_factor_below_it(rig):
    q0 = rig.q()
    request = with_override(joint(q0, q0 + np.array([-0.8, 0.4, -0.5, -0.6, 0.5, -0.7])), 0.3)
    box = speed_up_at(rig, 50, 0.8)
    legs = start(rig, "exec-up-08", [request], factor=0.3)
    reply = check(rig, box, 0.8, 0.5)
    assert reply["first_part_factor"] == pytest.approx(0.65)  # half-way to full speed: the highest kept <= 0.8
    assert_runs_at(rig, box["run"], legs, reply, 0.8)


def test_a_speed_up_in_a_blended_program_takes_effect_within_3_cycles(rig):
    request = with_override(json.loads(PROGRAM.read_text()), 0.3)
    box = speed_up_at(rig, int(round(1.5 / rig.profile.servo_period)), 0.8)
    legs = start(rig, "exec-up-program", [request], factor=0.3)
    reply = check(rig, box, 0.8, 1.0)
    assert_runs_at(rig, box["run"], legs, reply, 0.8)


def test_a_speed_up_during_the_approach_takes_effect_within_3_cycles(rig):
    q0 = rig.q()
    qa = q0 + np.array([0.6, -0.3, 0.4, 0.4, -0.3, 0.5])
    approach = with_override(joint(q0, qa), 0.2)
    main = with_override(joint(qa, qa + np.array([0.4, 0.2, -0.3, 0.3, 0.2, -0.2])), 0.2)
    box = speed_up_at(rig, 60, 1.0)
    legs = start(rig, "exec-up-approach", [approach, main], factor=0.2)
    reply = check(rig, box, 1.0, 0.5)
    assert reply["leg"] == 0
    assert_runs_at(rig, box["run"], legs, reply, 1.0)


def test_a_speed_up_after_a_resume_takes_effect_within_3_cycles(rig):
    q0 = rig.q()
    request = with_override(joint(q0, q0 + np.array([-0.9, 0.4, -0.5, -0.6, 0.5, -0.7])), 0.3)
    table_has = lambda run: wait_for(lambda: run.sample in rig.path._tracked.table.entries, 60.0)  # noqa: E731
    stop = rig.stop_at(80, "exec-up-first", before=table_has)
    start(rig, "exec-up-first", [request], factor=0.3)
    assert rig.reply(stop)["resumable"] is True
    point, samples, legs = rig.path.resume_samples()
    assert point.factor == 0.3
    box = speed_up_at(rig, 30, 0.8)
    start(rig, "exec-up-resume", legs=legs, samples=samples, factor=point.factor)
    reply = check(rig, box, 0.8, 0.5)
    assert_runs_at(rig, box["run"], legs, reply, 0.8)


def test_a_speed_up_below_the_lowest_part_kept_is_computed_on_request_and_says_why(rig):
    """0.3 -> 0.4: the lowest speed-up part kept is a quarter of the way to full speed (0.475), too fast for it;
    the first part is computed on request (the re-timers answering), within the limits, and the reply says why."""
    q0 = rig.q()
    request = with_override(joint(q0, q0 + np.array([0.8, -0.4, 0.5, 0.6, -0.5, 0.7])), 0.3)
    box = override_at(rig, 50, 0.4)
    start(rig, "exec-up-small", [request], factor=0.3)
    reply = finish(rig, box)
    assert reply["first_part_kind"] == "computed" and "the lowest kept is 0.475" in reply["table_miss"], reply
    assert "rest_from_sample" in reply
    assert_limits(rig, box["run"], 0.5)


def test_speed_up_parts_start_as_the_retiming_at_their_factor_and_keep_every_limit():
    """The batch's speed-up parts against Retimer.profile at the same factor (the same grid x until the cut),
    their stop at the end, within every limit; a state at or above f·ṡ* has none."""
    from vsgate.planner.planning import cached_profile
    from vsgate.planner.retiming.retime import SAMPLE_TOLERANCE, Retimer
    from vsgate.planner.retiming.retime_data import RetimeData
    from vsgate.planner.retiming.speedup_batch import speedup_profiles, speedup_tails

    home = cached_profile("ur10").home
    plan = vsgate.plan(with_override(joint(home, home + np.array([1.0, -0.5, 0.5, 0.7, -0.6, 0.8])), 0.1))
    samples = plan.sample(0.004)
    r = Retimer(RetimeData.from_plan(plan), cached_profile("ur10").model)
    ks = np.array([0, 1, 150, 301, 1500, samples.n_samples - 1])
    for f in (0.55, 1.0):
        profiles = speedup_profiles(r, samples.s[ks], samples.sd[ks], f, 0.15)
        tails = speedup_tails(r, samples.s[ks], samples.sd[ks], f, 0.15)
        assert isinstance(profiles[0], str) and isinstance(profiles[-1], str)  # at rest at both ends: none
        for k, prof, tail in zip(ks[1:-1], profiles[1:-1], tails[1:-1]):
            s, x = r.profile(float(samples.s[k]), float(samples.sd[k]), f)
            grid, xg = prof
            cut = int(np.searchsorted(s, grid[np.argmax(xg)], side="right"))  # up to the fastest point
            np.testing.assert_allclose(xg[:cut], x[:cut], rtol=1e-12)
            assert xg[-1] == 0.0 and tail.sd[-1] == 0.0 and tail.sd[0] > samples.sd[k]
            assert r.utilization(tail).max() <= SAMPLE_TOLERANCE
            assert (tail.sd <= f * np.interp(tail.s, samples.s, samples.sd) / 0.1 * 1.005 + 1e-9).all()


def test_a_path_stop_asked_for_while_a_speed_up_waits_for_the_loop_wins_with_the_retimers_blocked(rig):
    """The speed-up's part is with the loop (not taken yet) when a path stop is asked for, the re-timers
    blocked throughout: the loop takes the stop from the table at its next cycle (start_cycle 1), and the
    override is refused without waiting for the re-timers."""
    q0 = rig.q()
    request = with_override(joint(q0, q0 + np.array([1.0, -0.5, 0.5, 0.7, -0.6, 0.8])), 0.2)
    box: dict = {}
    retimers = rig.path.retimers

    def call():
        try:
            box["reply"] = rig.path.override(1.0)
        except Exception as exc:  # noqa: BLE001 - the test reads it
            box["error"] = exc

    def ask():
        run = rig.loop.motion
        table = rig.path._tracked.table
        box["kept"] = _wait(lambda: run.sample in table.entries
                            and any(a in table.ups for a in range(run.sample, run.sample + UP_EVERY)), 60.0)
        retimers._lock.acquire()
        box.update(sample=run.sample, sync=rig.loop.syncs_sent)
        thread = threading.Thread(target=call, daemon=True)
        thread.start()
        box["thread"] = thread
        box["handed"] = _wait(lambda: run.splice_request is not None, 20.0)
        box["asked"] = rig.path.request_stop()  # replaces the override's part in the loop's slot
        box["refused"] = _wait(lambda: "error" in box, 20.0)  # with the re-timers still blocked

    def release():
        retimers._lock.release()

    rig.at_cycle(60, ask)
    rig.at_cycle(61, release)
    start(rig, "exec-up-stop", [request], factor=0.2)
    wait_for(lambda: "refused" in box, 120.0)  # the hook has run
    box["thread"].join(60)
    assert box["kept"] and box["handed"] and box["asked"] and box["refused"], box
    assert "a stop along the path came first" in str(box["error"])
    reply = rig.path.path_stop()
    assert reply["mode"] == "path" and reply["start_cycle"] == 1 and reply["from_sample"] == box["sample"], reply
    assert rig.motion.run.splices == 1 and reply["resumable"] is True
