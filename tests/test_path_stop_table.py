"""A path stop handed over by the servo loop itself from the stop table, in every phase (approach, main, resume,
program, during an override), or a quick stop in that same cycle: the real servo loop, LoopMotion and
PathControl on simulated CiA 402 drives (python-can virtual bus, canopen), paced by the lock-step clock.

Each stop is asked for from a lock-step hook, i.e. in the loop thread between two cycles, with the loop
standing still: what is asserted is the sequence (the reply's ``start_cycle``, which sample the stop starts
from, what was spliced, which SYNC carried the first re-timed setpoint or the quick stop), never a duration.
The stop table is filled before each motion is handed over (the feeder's pace against the loop's is the
benchmark's business, tools/bench_path_stop.py)."""
from __future__ import annotations

import json
import secrets
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import vsgate
from drivers.cia402_objects import Cia402State, Statusword
from drivers.sim.clock import Lockstep
from vsgate.gateway.motion_control.loop_motion import LoopMotion
from vsgate.gateway.motion_control.path_control import Leg, PathControl, join_samples
from vsgate.planner.planning import cached_profile
from vsgate.planner.retiming.retime import Retimer
from vsgate.planner.retiming.retime_data import RetimeData
from vsgate.profile import load_profile
from vsgate.streaming.checks import to_counts
from vsgate.streaming.session import DriveSession

PROGRAM = Path(__file__).resolve().parents[1] / "examples" / "ur10-pick-place.json"


class StopRig:
    def __init__(self):
        self.profile = load_profile("ur10")
        self.lockstep = Lockstep(1000.0)
        self.session = DriveSession(self.profile, f"virtual:test-stop-table-{secrets.token_hex(4)}", self.lockstep,
                                    sim_drives=True, sdo_timeout=1.0).open()
        self.motion = LoopMotion(self.session)
        self.path = PathControl(self.profile, self.motion, processes=0)
        self.motion.enable()
        self.loop = self.session.loop

    def close(self):
        self.path.close()
        self.motion.close()

    def q(self) -> np.ndarray:
        return np.array([d.to_rad(c) for d, c in zip(self.profile.drives, self.loop.held)])

    def execute(self, exec_id: str, requests: list[dict] | None = None, legs: list[Leg] | None = None,
                samples=None, factor: float = 1.0):
        """Stage (the whole stop table filled), hand over, begin; the run."""
        if legs is None:
            legs = [Leg(r, vsgate.plan(r).sample(self.profile.servo_period)) for r in requests]
            samples = join_samples([lg.samples for lg in legs])
        assert self.path.stage(exec_id, legs, factor, samples, wait=60.0)  # generous: a loaded host
        table = self.path._staged.table
        table.window = samples.n_samples
        while table._fill_once(table.nominal, -1):
            pass
        assert table.covered(0) == samples.n_samples and not table.errors
        self.motion.start(exec_id, samples)
        self.path.begin(exec_id, legs, factor)
        return legs

    def at_cycle(self, k: int, fn) -> None:
        """``fn`` in the loop thread once k cycles of the next motion have gone out (before the next cycle)."""
        self.lockstep.at(self.loop.motion_cycles - self.lockstep._motion_base + k, fn)

    def stop_at(self, k: int, exec_id: str, before=None) -> dict:
        """A path stop of ``exec_id`` asked for after cycle k of the next motion (call before it is handed
        over); what the loop had sent then."""
        box: dict = {}

        def ask():
            wait_for(lambda: self.path._tracked is not None and self.path._tracked.execution_id == exec_id)
            run = self.loop.motion
            if before is not None:
                before(run)
            box.update(sample=run.sample, sync=self.loop.syncs_sent, splices=run.splices,
                       asked=self.path.request_stop())

        self.at_cycle(k, ask)
        return box

    def reply(self, box: dict) -> dict:
        """The path stop's reply, once the hook has asked for it."""
        wait_for(lambda: "asked" in box)
        return self.path.path_stop()


@pytest.fixture
def stop_rig():
    rig = StopRig()
    try:
        yield rig
    finally:
        rig.close()


def joint(q0, q1, scale: float = 0.5) -> dict:
    return {"profile": "ur10", "path": {"kind": "joint", "waypoints": [list(map(float, q0)), list(map(float, q1))]},
            "grid": 200, "limits": {"velocity_scale": scale, "acceleration_scale": scale}}


def wait_for(pred, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.001)


def latched_syncs(rig) -> list[int]:
    return [e.sync_count for e in rig.session.arm.drives[0].latch_log]


def assert_handed_over(rig, box: dict, reply: dict, request: dict) -> None:
    """The stop started from the sample sent last before the request (start_cycle 1), its samples are the
    stop along the path from that sample's state, and the SYNC right after the request latched the first."""
    assert box["asked"] is True
    assert reply["mode"] == "path" and reply["stopped"] is True, reply
    assert reply["start_cycle"] == 1 and reply["from_sample"] == max(box["sample"], 0), (reply, box)
    run = rig.motion.run
    k = reply["from_sample"]
    base = run.prepared.trajectory
    data = RetimeData.from_plan(vsgate.plan(request))
    ref = Retimer(data, cached_profile("ur10").model).retime(float(base.s[k]), float(base.sd[k]), 0.0)
    np.testing.assert_array_equal(run.prepared.counts[k + 1:], to_counts(ref, rig.profile))
    assert reply["s_stop"] == pytest.approx(float(ref.s[-1]), abs=1e-12)
    first = box["sync"] + 1  # the SYNC of the cycle after the request
    log = {e.sync_count: e.counts for e in rig.session.arm.drives[0].latch_log}
    assert log[first] == run.prepared.counts[k + 1, 0]


def test_a_path_stop_in_a_long_motion_goes_out_in_the_next_cycle_from_the_table(stop_rig):
    rig = stop_rig
    q0 = rig.q()
    request = joint(q0, q0 + np.array([1.2, -0.5, 0.6, 0.8, -0.7, 1.0]))
    box = rig.stop_at(150, "exec-main")
    rig.execute("exec-main", [request])
    reply = rig.reply(box)
    assert_handed_over(rig, box, reply, request)
    assert reply["leg"] == 0 and reply["resumable"] is True and reply["s_request"] == reply["s_start"]


def test_a_path_stop_during_the_approach_and_in_the_plan_behind_it(stop_rig):
    rig = stop_rig
    q0 = rig.q()
    qa = q0 + np.array([0.6, -0.3, 0.4, 0.4, -0.3, 0.5])
    approach, main = joint(q0, qa), joint(qa, qa + np.array([0.4, 0.2, -0.3, 0.3, 0.2, -0.2]))
    box = rig.stop_at(40, "exec-approach")
    rig.execute("exec-approach", [approach, main])
    reply = rig.reply(box)
    assert reply["leg"] == 0
    assert_handed_over(rig, box, reply, approach)
    # resume: the rest of the approach and the plan, a new execution; stopped in the plan leg
    point, samples, resumed = rig.path.resume_samples()
    box = rig.stop_at(resumed[0].length + resumed[1].length // 2, "exec-resumed")
    rig.execute("exec-resumed", legs=resumed, samples=samples)
    reply = rig.reply(box)
    assert reply["leg"] == 1
    assert_handed_over(rig, box, reply, main)


def test_a_path_stop_of_a_resumed_motion_goes_out_in_the_next_cycle(stop_rig):
    rig = stop_rig
    q0 = rig.q()
    request = joint(q0, q0 + np.array([-0.9, 0.4, -0.5, -0.6, 0.5, -0.7]))
    box = rig.stop_at(60, "exec-first")
    rig.execute("exec-first", [request])
    first = rig.reply(box)
    assert first["start_cycle"] == 1
    point, samples, legs = rig.path.resume_samples()
    box = rig.stop_at(40, "exec-resume")
    rig.execute("exec-resume", legs=legs, samples=samples)
    reply = rig.reply(box)
    assert reply["mode"] == "path" and reply["start_cycle"] == 1 and reply["from_sample"] == box["sample"]
    assert reply["s_start"] > first["s_stop"] and reply["resumable"] is True


@pytest.mark.parametrize("t_stop", [0.3, 1.2, 2.4], ids=["first-move", "arc", "last-move"])
def test_a_path_stop_in_a_blended_program_goes_out_in_the_next_cycle(stop_rig, t_stop):
    rig = stop_rig
    request = json.loads(PROGRAM.read_text())
    box = rig.stop_at(int(round(t_stop / rig.profile.servo_period)), "exec-program")
    rig.execute("exec-program", [request])
    reply = rig.reply(box)
    assert_handed_over(rig, box, reply, request)


def test_a_path_stop_during_an_override_goes_out_in_the_next_cycle(stop_rig):
    rig = stop_rig
    q0 = rig.q()
    request = joint(q0, q0 + np.array([1.0, -0.5, 0.5, 0.7, -0.6, 0.8]))
    answers: dict = {}

    def hold_until_spliced():  # the loop waits (between two cycles) until the override's part is handed over
        run = rig.loop.motion
        wait_for(lambda: run.splice_request is not None or "override" in answers)

    def table_ready(run):  # the loop stands still until the stops of the re-timed samples are there
        wait_for(lambda: rig.path._tracked.table.covered(run.sample, run.prepared) >= 20)

    rig.at_cycle(60, hold_until_spliced)  # the first part
    rig.at_cycle(61, hold_until_spliced)  # the rest behind it
    box = rig.stop_at(62, "exec-override", before=table_ready)
    rig.execute("exec-override", [request])
    thread = threading.Thread(target=lambda: answers.setdefault("override", rig.path.override(0.3)))
    wait_for(lambda: rig.loop.motion is not None and rig.loop.motion.sample >= 40)
    thread.start()
    thread.join(30)
    override = answers["override"]
    assert override["factor"] == 0.3 and override["start_cycle"] >= 1 and "rest_from_sample" in override, override
    run = rig.motion.run
    reply = rig.reply(box)
    assert box["asked"] and box["splices"] == 2
    assert reply["mode"] == "path" and reply["start_cycle"] == 1 and reply["from_sample"] == box["sample"], \
        reply.get("message")
    counts = run.prepared.counts
    entry_first = {e.sync_count: e.counts for e in rig.session.arm.drives[0].latch_log}[box["sync"] + 1]
    assert entry_first == counts[reply["from_sample"] + 1, 0]


def test_no_stop_at_hand_for_the_sample_means_a_quick_stop_in_that_same_cycle(stop_rig):
    rig = stop_rig
    q0 = rig.q()
    def forget(run):  # the feeder stopped and this sample's stop gone: nothing at hand for it
        table = rig.path._tracked.table
        table.close()
        table.entries.pop(run.sample, None)

    box = rig.stop_at(80, "exec-quick", before=forget)
    rig.execute("exec-quick", [joint(q0, q0 + np.array([0.8, -0.4, 0.5, 0.5, -0.4, 0.6]))])
    reply = rig.reply(box)
    assert reply["mode"] == "quick" and f"no stop along the path at hand for sample {box['sample']}" in reply["message"]
    # the quick stop went out in the cycle after the request: no motion setpoint latched after the request's cycle
    assert max(latched_syncs(rig)) == box["sync"]
    states = {Statusword.state(d.statusword) for d in rig.session.arm.drives}
    assert states <= {Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED}
    assert rig.path.resumable is None


def test_a_path_stop_after_the_last_sample_is_answered_at_the_end(stop_rig):
    rig = stop_rig
    q0 = rig.q()
    request = joint(q0, q0 + np.array([0.1, 0.1, -0.1, 0.1, 0.1, -0.1]))
    n = vsgate.plan(request).sample(rig.profile.servo_period).n_samples
    box = rig.stop_at(n, "exec-end")  # the last sample has gone out: the motion is settling
    rig.execute("exec-end", [request])
    reply = rig.reply(box)
    assert box["asked"] is True
    assert reply["mode"] == "path" and reply["message"] == "the motion was at its end" and reply["resumable"] is False
