"""Execute / stop / state / events through the gateway, on the profile's simulated CiA 402 drives
(python-can virtual bus, real canopen stack) and real Zenoh sessions on loopback."""
from __future__ import annotations

import secrets
import time

import numpy as np
import pytest

from gateway_helpers import profile, rig  # noqa: F401 - the ur10 gateway fixtures
from gateway_helpers import actual_q, joint_request, wait_end
from vsgate.gateway.client import Client, GatewayError
from vsgate.gateway.config import loopback_endpoint
from vsgate.gateway.motion_control.loop_motion import open_drive_side


def request_from(q0, q1, **extra) -> dict:
    return joint_request(q0, q1, scale=1.0, **extra)


def test_execute_reaches_the_final_waypoint_and_publishes_statistics(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    target = q0 + np.array([0.4, 0.2, -0.3, 0.3, -0.2, 0.5])
    plan = client.plan(request_from(q0, target))
    seen: list[dict] = []
    with client.subscribe("events") as events:
        end = client.execute_and_wait(plan_id=plan["plan_id"], on_progress=seen.append)
        started = [e for e in events.drain() if e["event"] == "started"]
    assert end["event"] == "finished"
    assert end["execution_id"] == end["accepted"]["execution_id"]
    stats = end["statistics"]
    samples = gw.plans.get(plan["plan_id"]).result.servo_samples
    assert stats["samples_sent"] == stats["n_samples"] == len(samples.t)
    assert stats["send_errors"] == 0
    assert max(stats["peak_following_error"]) < profile.streaming.following_error_window
    assert len(started) == 1 and started[0]["execution_id"] == end["execution_id"]
    # every drive at the final waypoint: in the streamer's final feedback and in the simulated drives
    tol = 2e-3  # rad; the simulated servo loop converges exponentially during the settle cycles
    np.testing.assert_allclose(stats["final_positions"], target, atol=tol)
    np.testing.assert_allclose(motion.sim_arm.positions(), target, atol=tol)
    np.testing.assert_allclose(actual_q(client), target, atol=tol)
    progress = [s["execution"]["progress"] for s in seen if s.get("execution")]
    assert progress and progress == sorted(progress)
    # the in-process simulated drives' lag during this execution (issue #19: a motion run while the simulator
    # fell behind real time says so); every drive counted every SYNC it processed
    sim = end["simulator"]
    assert sim["syncs"] + sim["stale_syncs_dropped"] >= 6 * stats["samples_sent"]
    assert sim["lagged"] == bool(sim["late_syncs"] or sim["stale_syncs_dropped"])


def test_far_start_is_refused_with_an_offer_then_approached(rig):
    gw, client, motion = rig
    q0 = actual_q(client)
    a = q0 + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    b = a + np.array([0.0, 0.2, -0.2, 0.0, 0.0, 0.0])
    plan = client.plan(request_from(a, b))
    before = [len(d.latched_targets) for d in motion.sim_arm.drives]
    with pytest.raises(GatewayError) as info:
        client.execute(plan_id=plan["plan_id"])
    assert info.value.code == "refused"
    assert info.value.body["approach_available"] is True
    assert info.value.body["distance"] == pytest.approx(0.3, abs=1e-3)
    # nothing of the motion was sent: the loop went on holding every drive where it stood
    for j, (d, n) in enumerate(zip(motion.sim_arm.drives, before)):
        assert set(list(d.latched_targets)[n:]) <= {motion.loop.held[j]}
    assert not motion.loop.busy
    end = client.execute_and_wait(plan_id=plan["plan_id"], approach=True)
    assert end["event"] == "finished"
    approach = end["accepted"]["approach"]
    assert approach["distance"] == pytest.approx(0.3, abs=1e-3) and approach["duration"] > 0
    np.testing.assert_allclose(actual_q(client), b, atol=2e-3)


def test_execute_while_executing_is_refused_and_stop_ends_it(rig):
    gw, client, motion = rig
    q0 = actual_q(client)
    far = q0 + np.array([1.5, -0.4, 0.4, 1.0, 1.0, 1.5])
    slow = request_from(q0, far, limits={"velocity_scale": 0.1, "acceleration_scale": 0.1})
    plan = client.plan(slow)
    assert plan["duration"] > 5.0
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"])
        with pytest.raises(GatewayError, match="another motion is running") as info:
            client.execute(plan_id=plan["plan_id"])
        assert info.value.code == "refused"
        with pytest.raises(GatewayError, match="another motion is running"):
            client.execute(request=slow)
        reply = client.stop("quick")
        assert reply["stopped"] is True and reply["was_running"] is True and reply["mode"] == "quick"
        assert reply["execution_id"] == accepted["execution_id"]
        end = wait_end(events, accepted["execution_id"])
    assert end["event"] == "stopped"
    assert end["unconfirmed_nodes"] == []
    assert sorted(end["stopped_nodes"]) == sorted(d.node_id for d in gw.profile.drives)
    assert end["statistics"]["samples_sent"] < end["statistics"]["n_samples"]
    states = {d["state"] for d in client.next_state(5.0)["drives"]}
    assert states <= {"quick_stop_active", "switch_on_disabled"}
    # not enabled any more: refused, nothing sent
    with pytest.raises(GatewayError, match="not enabled"):
        client.execute(request=request_from(actual_q(client), q0 - 0.1))
    enabled = client.enable()
    assert enabled["enabled"] is True
    here = actual_q(client)
    end = client.execute_and_wait(request=request_from(here, here + np.array([-0.2, 0.1, 0.0, 0.0, 0.0, 0.0])))
    assert end["event"] == "finished"


def test_stop_while_idle_is_a_defined_no_op(rig):
    gw, client, motion = rig
    q_before = actual_q(client)
    reply = client.stop("quick")
    assert reply == {"stopped": True, "mode": "quick", "was_running": False, "execution_id": None,
                     "message": "nothing was moving"}
    reply = client.stop()  # along the path (the client's default): also a no-op that says so
    assert reply["stopped"] is True and reply["was_running"] is False and reply["message"] == "nothing is moving"
    state = client.next_state(5.0)
    assert state["enabled"] is True and state["execution"] is None
    np.testing.assert_allclose(state["q"], q_before, atol=1e-6)


def test_a_client_that_disappears_mid_execution_does_not_stop_the_gateway(rig, profile):
    gw, watcher, motion = rig
    q0 = actual_q(watcher)
    target = q0 + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0])
    port = int(str(gw._zenoh_config.get_json("listen/endpoints")).rsplit(":", 1)[1].rstrip('"]'))
    with watcher.subscribe("events") as events:
        leaver = Client("ur10", connect=[loopback_endpoint(port)], timeout=30)
        accepted = leaver.execute(request=request_from(q0, target, limits={"velocity_scale": 0.3}))
        leaver.close()  # gone, mid-execution
        end = wait_end(events, accepted["execution_id"])
    assert end["event"] == "finished"
    np.testing.assert_allclose(end["statistics"]["final_positions"], target, atol=2e-3)
    assert watcher.plan(request_from(target, q0))["duration"] > 0  # still serving


def test_a_drive_fault_mid_execution_is_reported_and_blocks_execution(rig):
    gw, client, motion = rig
    q0 = actual_q(client)
    far = q0 + np.array([1.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    plan = client.plan(request_from(q0, far, limits={"velocity_scale": 0.1, "acceleration_scale": 0.1}))
    faulty = motion.sim_arm.drives[2]
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"])
        deadline = time.monotonic() + 10
        while client.next_state(5.0)["execution"] is None and time.monotonic() < deadline:
            pass
        faulty.inject_fault(0x5000)
        end = wait_end(events, accepted["execution_id"])
    assert end["event"] == "fault"
    assert end["node"] == faulty.node_id
    assert end["code"] == 0x5000
    assert "statistics" in end
    with pytest.raises(GatewayError, match="fault|not enabled"):
        client.execute(request=request_from(actual_q(client), q0 - 0.1))
    assert client.enable()["enabled"] is True


def test_a_fault_while_idle_is_reported_once_and_cleared_by_enable(rig):
    gw, client, motion = rig
    drive = motion.sim_arm.drives[4]
    with client.subscribe("events") as events:
        drive.inject_fault(0x7300)
        deadline = time.monotonic() + 10
        faults = []
        while not faults and time.monotonic() < deadline:
            faults = [e for e in events.drain() if e["event"] == "fault"]
            time.sleep(0.05)
        time.sleep(0.5)  # a few more supervisor polls: still only one report (not a timing assertion)
        faults += [e for e in events.drain() if e["event"] == "fault"]
    assert len(faults) == 1
    assert faults[0]["node"] == drive.node_id and faults[0]["code"] == 0x7300
    assert "execution_id" not in faults[0]
    state = client.next_state(5.0)
    assert state["enabled"] is False and str(drive.node_id) in state["fault"]
    q = actual_q(client)
    with pytest.raises(GatewayError, match="drives in fault"):
        client.execute(request=request_from(q, q + 0.1))
    assert client.enable()["enabled"] is True
    assert client.execute_and_wait(request=request_from(q, q + 0.1))["event"] == "finished"


def test_a_plan_at_another_servo_period_is_streamed_at_the_drives_period(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    target = q0 + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.2])
    plan = client.plan(request_from(q0, target, servo_period=0.008), return_samples=True)
    assert plan["samples"]["period"] == 0.008
    end = client.execute_and_wait(plan_id=plan["plan_id"])
    assert end["event"] == "finished"
    assert end["statistics"]["period"] == profile.servo_period
    servo = gw.plans.get(plan["plan_id"]).result.servo_samples
    assert servo.period == profile.servo_period and end["statistics"]["n_samples"] == len(servo.t)
    np.testing.assert_allclose(end["statistics"]["final_positions"], target, atol=2e-3)


def test_every_execution_is_recorded_and_the_recording_is_what_the_drives_latched(profile, tmp_path,
                                                                                   make_gateway_rig):
    from vsgate.recording.reader import read_recording
    from vsgate.recording.writer import RecordingStore

    with make_gateway_rig(profile, recordings=RecordingStore(tmp_path, keep=5)) as (gw, client, motion):
        q0 = actual_q(client)
        end = client.execute_and_wait(request=request_from(q0, q0 + np.array([0.3, -0.2, 0.2, 0.1, 0.2, -0.3])))
        assert end["event"] == "finished"
        rec = read_recording(end["recording"], profile)
        first = motion._run.first_sync  # the loop held the arm before and after: the motion's own SYNCs
        latched = [[e.counts for e in d.latch_log if first <= e.sync_count < first + rec.cycles.n_cycles]
                   for d in motion.sim_arm.drives]
    n = end["statistics"]["samples_sent"]
    assert rec.trajectory.n_samples == n and rec.sidecar["complete"]
    # frame for frame: the targets in the log are the targets every drive latched, in order
    for j, drive_targets in enumerate(latched):
        assert len(drive_targets) == rec.cycles.n_cycles >= n
        np.testing.assert_array_equal(rec.cycles.targets[:, j], drive_targets)


def test_a_stop_during_a_slow_start_is_not_lost(profile):
    """The operator stops while the drive side is still preparing the run (SDO round trips on a slow
    bus): stop() must wait for the start and quick-stop the run, not answer "stopped" and let it go."""
    import threading

    import vsgate

    motion = open_drive_side(profile, f"virtual:gw-race-{secrets.token_hex(4)}", sim_drives=True)
    try:
        motion.enable()  # the drive side starts configured, not enabled
        q0 = np.asarray(motion.session.master.actual_positions())
        samples = vsgate.plan({"profile": "ur10", "grid": 200,
                               "path": {"kind": "joint", "waypoints": [q0.tolist(), (q0 + 0.3).tolist()]}}).samples
        from vsgate.streaming import servo_loop

        prepare = servo_loop.prepare_motion
        preparing = threading.Event()

        def slow_prepare(*args):
            preparing.set()
            time.sleep(0.2)
            return prepare(*args)

        servo_loop.prepare_motion = slow_prepare
        starter = threading.Thread(target=motion.start, args=("exec-race", samples))
        starter.start()
        assert preparing.wait(10)
        assert motion.stop(10.0)
        starter.join(10)
        result = motion._run.wait(30)
        assert result is not None and not result.completed
        assert result.cause is not None and result.cause.kind == "stop_requested"
        assert result.stats.samples_sent < len(samples.t) // 2
    finally:
        servo_loop.prepare_motion = prepare
        motion.close()


def test_a_drive_that_stops_answering_while_idle_is_a_fault_and_blocks_execute(rig):
    gw, client, motion = rig
    drive = motion.sim_arm.drives[2]
    q = actual_q(client)
    with client.subscribe("events") as events:
        drive.go_silent()
        deadline = time.monotonic() + 20
        faults = []
        while not faults and time.monotonic() < deadline:
            faults = [e for e in events.drain() if e["event"] == "fault"]
            time.sleep(0.05)
    assert faults and faults[0]["kind"] == "feedback_lost" and faults[0]["node"] == drive.node_id
    assert "execution_id" not in faults[0]
    state = client.next_state(5.0)
    assert state["enabled"] is False
    # the state says which drive is silent, and does not show its last (stale) statusword as if it answered
    assert state["silent_nodes"] == [drive.node_id]
    assert {d["node_id"]: d["state"] for d in state["drives"]}[drive.node_id] == "no_answer"
    assert state["cause"]["kind"] == "feedback_lost" and state["cause"]["node"] == drive.node_id
    with pytest.raises(GatewayError):
        client.execute(request=request_from(q, q + 0.1))
    drive.go_silent(False)
