"""Finished means arrived (vsgate.streaming.loop_cycle._complete_motion): a motion ends ``finished`` only once every
joint has been within ``streaming.position_window`` of its last target for ``position_window_time``; otherwise,
``settle_timeout`` after its last sample, as a ``not_in_position`` fault naming the final error per joint. Lock-step
pacing (tests/test_servo_loop.py); a physical twin with weak motors ends in a following-error fault."""
from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

from drivers.sim.clock import Lockstep
from drivers.sim.twin import TwinOptions
from test_servo_loop import assert_quick_stop_follows
from vsgate.planner.samples import SampledTrajectory
from vsgate.profile import load_profile
from vsgate.streaming.session import DriveSession

_channels = itertools.count()


def profile_with(**streaming):
    base = load_profile("ur10")
    return dataclasses.replace(base, streaming=dataclasses.replace(base.streaming, **streaming))


def test_finished_waits_until_every_joint_is_in_position(make_loop_rig):
    window = 2e-6  # rad: the simulated drives need more than the settle cycles to get this close
    rig = make_loop_rig(profile_with(position_window=window))
    traj = rig.quintic([0.2, -0.15, 0.1, 0.3, -0.3, 0.25])
    at_finish = {}

    def on_event(e):
        if e.kind == "finished":
            at_finish["q"] = rig.arm.positions()

    rig.loop.on_event = on_event
    result = rig.run(traj)
    assert result.completed and result.to_dict()["outcome"] == "finished"
    n, settle = traj.n_samples, rig.loop.settle_cycles
    st = result.stats
    assert st.cycles > n + settle  # it waited beyond the settle cycles, holding the last target
    assert all(e <= window for e in st.final_following_error)
    target = rig.expected_counts(traj)[-1]
    q_target = np.array([d.to_rad(c) for d, c in zip(rig.profile.drives, target)])
    assert np.max(np.abs(at_finish["q"] - q_target)) <= window
    for j, node in enumerate(rig.loop.node_ids):  # every cycle after the last sample held the last target
        assert rig.latched(node)[n - 1: st.cycles] == [target[j]] * (st.cycles - n + 1)
    # the same motion with the default window finishes after the settle cycles
    again = rig.run(rig.quintic(-np.array([0.2, -0.15, 0.1, 0.3, -0.3, 0.25]), start=q_target))
    assert again.completed


def test_not_in_position_after_the_settle_timeout_is_a_fault_naming_the_final_error_per_joint(make_loop_rig, tmp_path):
    import json

    from vsgate.commands.output.progress import format_result
    from vsgate.recording.writer import RecordingStore

    timeout = 0.1  # s
    rig = make_loop_rig(profile_with(settle_timeout=timeout))
    rec = RecordingStore(tmp_path).new(rig.profile, n_samples=51, settle_cycles=rig.loop.settle_cycles)
    rig.loop.recorder = lambda m: (rig.sent.append(m), rec.on_message_received(m))
    period = rig.profile.servo_period
    start = rig.held_q()
    n = 51
    q = np.tile(start, (n, 1))
    q[:, 2] += np.linspace(0.0, 0.1, n)  # a ramp at 0.5 rad/s on the elbow: 2 mrad per cycle
    traj = SampledTrajectory(q, period)
    # drive 3 misses its last setpoint: it stays 2 mrad short of the last target
    rig.lockstep.at(n - 1, lambda: rig.drive(3).drop_frames(lambda cid, data: cid == 0x203, direction="rx"))
    rig.loop.on_event = lambda e: rig.drive(3).clear_drops() if e.kind == "fault" else None
    result = rig.run(traj)
    cause = result.cause
    assert (cause.kind, cause.node_id) == ("not_in_position", 3), cause
    timeout_cycles = math.ceil(timeout / period - 1e-9)
    assert result.stats.samples_sent == n and result.stats.cycles == n + timeout_cycles
    assert_quick_stop_follows(rig, n + timeout_cycles)
    final = result.stats.final_following_error
    window = rig.profile.streaming.position_window
    assert 1.5e-3 < final[2] < 2.5e-3 and all(e <= window for j, e in enumerate(final) if j != 2)
    assert f"not in position {timeout:g} s after the last setpoint" in cause.message
    assert f"elbow_joint {final[2]:.3g} rad OUT" in cause.message
    for name in rig.profile.joint_names:
        assert name in cause.message
    assert not result.completed and result.to_dict()["outcome"] == "fault"
    # the recording's sidecar and what `vsgate client execute` prints say so too
    side = json.loads(rec.sidecar_path.read_text()) if rec.finish(result) else None
    assert side["outcome"] == "fault" and side["result"]["cause"]["kind"] == "not_in_position"
    text = format_result({"event": "fault", "node": 3, "code": None, "message": cause.message,
                          "statistics": result.stats.to_dict()})
    assert "following error per joint (rad): peak / final" in text
    assert f"joint 3: {result.stats.peak_following_error[2]:.3e} / {final[2]:.3e}" in text


def test_weak_motors_end_in_a_following_error_fault_never_finished():
    """The twin with motors at 0.3 × the profile's torque lifts the UR10 to a stretched pose on a plan at the
    full limits: gravity wins, the shoulder sags behind its targets. The drives' own following supervision is
    off (0x6065 = 0xFFFFFFFF): the servo loop's catches it."""
    from drivers.cia402_objects import FollowingErrorWindow
    from vsgate.planner.planning import plan

    profile = load_profile("ur10")
    session = DriveSession(profile, f"virtual:test-weak-{next(_channels)}", Lockstep(0.0), sim_drives=True,
                           sim_model="twin", sim_options=TwinOptions(motor_torque_scale=0.3)).open()
    try:
        for drive in session.master.drives:
            drive.node.sdo[FollowingErrorWindow.INDEX].raw = FollowingErrorWindow.OFF
        q0 = session.master.actual_positions()
        q1 = q0 + np.array([0.5, 1.4, -1.9, 0.0, 0.0, 0.0])
        samples = plan({"profile": "ur10", "path": {"kind": "joint", "waypoints": [q0.tolist(), q1.tolist()]},
                        "grid": 300}).samples
        result = session.loop.run(SampledTrajectory(samples.q, samples.period))
    finally:
        session.close()
    assert not result.completed and result.to_dict()["outcome"] == "fault"
    cause = result.cause
    window = profile.streaming.following_error_window
    assert (cause.kind, cause.node_id, cause.code) == ("following_error", 2, None), cause
    assert "shoulder_lift_joint" in cause.message and f"exceeds the window {window:g} rad" in cause.message
    assert result.stats.peak_following_error[1] > window
