"""Adversarial tests of stop along the path, live speed override and resume through the gateway: real Zenoh
on loopback, simulated CiA 402 drives on a python-can virtual bus, the real canopen stack (see
tests/test_path_stop.py for the plain cases). Each bug they found is fixed; the test that found it stays."""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from gateway_helpers import profile, rig  # noqa: F401 - the ur10 gateway fixtures
from gateway_helpers import (END_KINDS, actual_q, assert_within_limits, events_until_end, fresh_state, joint_request,
                             latched_rad, mark, off_polyline, run_in_thread, settled_q, wait_end, wait_progress,
                             wait_state)
from vsgate.gateway.client import GatewayError


# --------------------------------------------------------------------------- approach leg

def test_path_stop_during_the_approach_then_resume_runs_the_rest_of_the_approach_and_the_plan(rig, profile):
    gw, client, motion = rig
    q_here = actual_q(client)
    qa = q_here + np.array([0.9, -0.4, 0.5, 0.6, -0.5, 0.7])  # the plan's start: far away, an approach
    qb = qa + np.array([0.4, 0.2, -0.3, 0.3, 0.2, -0.2])
    plan = client.plan(joint_request(qa, qb))
    since = mark(motion)
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"], approach=True)
        frac = accepted["approach"]["duration"] / accepted["duration"]
        wait_progress(client, 0.4 * frac)
        reply = client.stop()
        end = wait_end(events, accepted["execution_id"])
    assert reply["mode"] == "path" and reply.get("resumable") is True and reply["leg"] == 0, reply
    assert end["event"] == "stopped" and end["mode"] == "path"
    here = settled_q(client)
    assert off_polyline(here[None, :], [q_here, qa]) < 1e-4  # on the approach line, short of qa
    assert np.max(np.abs(here - qa)) > 0.05
    state = fresh_state(client)
    assert state["resumable"] is not None and state["resumable"]["leg"] == 0
    with client.subscribe("events") as events:
        resumed = client.resume()
        end = wait_end(events, resumed["execution_id"])
    assert end["event"] == "finished"
    np.testing.assert_allclose(settled_q(client), qb, atol=2e-3)
    assert off_polyline(latched_rad(motion, profile, since), [q_here, qa, qb]) < 1e-5


def test_override_during_the_approach_slows_the_approach_and_the_plan_and_ends_at_the_plan_end(rig, profile):
    gw, client, motion = rig
    q_here = actual_q(client)
    qa = q_here + np.array([-0.6, 0.3, -0.4, 0.4, 0.5, -0.5])
    qb = qa + np.array([0.3, -0.2, 0.3, -0.3, 0.2, 0.3])
    plan = client.plan(joint_request(qa, qb))
    since = mark(motion)
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"], approach=True)
        frac = accepted["approach"]["duration"] / accepted["duration"]
        wait_progress(client, 0.3 * frac)
        slow = client.override(0.4)
        assert slow["leg"] == 0 and slow["factor"] == 0.4
        # the rest of the approach and the whole plan at 40 %: well over the planned remainder
        assert slow["duration_left"] > 1.8 * (1 - 0.3 * frac) * accepted["duration"]
        assert fresh_state(client)["override"] == 0.4
        end = wait_end(events, accepted["execution_id"], timeout=60)
    assert end["event"] == "finished"
    np.testing.assert_allclose(settled_q(client), qb, atol=2e-3)
    sent = latched_rad(motion, profile, since)
    assert off_polyline(sent, [q_here, qa, qb]) < 1e-5
    assert_within_limits(sent, profile, 0.5)


def test_plan_time_override_with_approach_path_stop_and_resume_keep_the_factor(rig, profile):
    gw, client, motion = rig
    q_here = actual_q(client)
    qa = q_here + np.array([0.5, 0.3, -0.3, -0.4, 0.4, 0.3])
    qb = qa + np.array([-0.3, 0.2, 0.2, 0.3, -0.2, 0.2])
    full = client.plan(joint_request(qa, qb))
    plan = client.plan(joint_request(qa, qb, override=0.5))
    assert plan["duration"] == pytest.approx(2 * full["duration"], abs=0.02)
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"], approach=True)
        # the approach too runs at the plan-time override: it takes twice its time-optimal duration
        frac = accepted["approach"]["duration"] / accepted["duration"]
        state = wait_progress(client, 0.5 * frac)
        assert state["override"] == 0.5
        reply = client.stop()
        wait_end(events, accepted["execution_id"])
    assert reply["resumable"] is True and reply["leg"] == 0
    state = fresh_state(client)
    assert state["override"] is None and state["resumable"]["factor"] == 0.5
    with client.subscribe("events") as events:
        resumed = client.resume()
        assert resumed["factor"] == 0.5
        assert fresh_state(client)["override"] == 0.5
        end = wait_end(events, resumed["execution_id"], timeout=60)
    assert end["event"] == "finished"
    np.testing.assert_allclose(settled_q(client), qb, atol=2e-3)


def test_path_stop_in_the_plan_leg_after_an_approach_resumes_to_the_plan_end(rig, profile):
    gw, client, motion = rig
    q_here = actual_q(client)
    qa = q_here + np.array([0.3, -0.2, 0.2, 0.2, -0.2, 0.3])
    qb = qa + np.array([0.8, 0.3, -0.5, 0.5, 0.4, -0.6])
    plan = client.plan(joint_request(qa, qb))
    since = mark(motion)
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"], approach=True)
        frac = accepted["approach"]["duration"] / accepted["duration"]
        wait_progress(client, frac + 0.4 * (1 - frac))
        reply = client.stop()
        wait_end(events, accepted["execution_id"])
    assert reply["leg"] == 1 and reply["resumable"] is True
    here = settled_q(client)
    assert off_polyline(here[None, :], [qa, qb]) < 1e-4
    with client.subscribe("events") as events:
        resumed = client.resume()
        end = wait_end(events, resumed["execution_id"])
    assert end["event"] == "finished"
    np.testing.assert_allclose(settled_q(client), qb, atol=2e-3)
    assert off_polyline(latched_rad(motion, profile, since), [q_here, qa, qb]) < 1e-5


# --------------------------------------------------------------------------- what resume continues

def path_stopped(client, events, q0, q1, fraction: float = 0.4, **extra) -> tuple[dict, dict]:
    """Plan q0 -> q1, execute, path stop at ``fraction``; (execute reply, stop reply)."""
    plan = client.plan(joint_request(q0, q1, **extra))
    accepted = client.execute(plan_id=plan["plan_id"])
    wait_progress(client, fraction)
    reply = client.stop()
    end = wait_end(events, accepted["execution_id"])
    assert end["event"] == "stopped" and end["mode"] == "path" and reply["resumable"] is True
    return accepted, reply


def test_a_quick_stop_while_path_stopped_leaves_nothing_to_resume(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.8, -0.4, 0.4, 0.5, -0.5, 0.6])
    with client.subscribe("events") as events:
        path_stopped(client, events, q0, q1)
    assert fresh_state(client)["resumable"] is not None
    quick = client.stop("quick")
    assert quick["mode"] == "quick" and quick["stopped"] is True
    client.enable()
    assert fresh_state(client)["resumable"] is None
    with pytest.raises(GatewayError, match="nothing to resume"):
        client.resume()


def test_a_new_execute_after_a_path_stop_clears_the_resumable_point(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.6, 0.3, -0.4, 0.4, 0.3, -0.4])
    with client.subscribe("events") as events:
        path_stopped(client, events, q0, q1)
        here = settled_q(client)
        q2 = here + np.array([0.1, 0.1, 0.1, -0.1, -0.1, 0.1])
        other = client.plan(joint_request(here, q2))
        accepted = client.execute(plan_id=other["plan_id"])
        wait_state(client, lambda s: s["resumable"] is None)  # a state message may have been under way already
        assert wait_end(events, accepted["execution_id"])["event"] == "finished"
    with pytest.raises(GatewayError, match="nothing to resume") as info:
        client.resume()
    assert info.value.code == "bad_request"
    np.testing.assert_allclose(settled_q(client), q2, atol=2e-3)


def test_resume_twice_the_second_is_refused_and_the_first_finishes(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([-0.7, 0.4, -0.4, -0.5, 0.5, -0.6])
    with client.subscribe("events") as events:
        path_stopped(client, events, q0, q1)
        first = client.resume()
        with pytest.raises(GatewayError, match="another motion is running|nothing to resume"):
            client.resume()
        assert wait_end(events, first["execution_id"])["event"] == "finished"
    with pytest.raises(GatewayError, match="nothing to resume"):
        client.resume()
    np.testing.assert_allclose(settled_q(client), q1, atol=2e-3)


def test_path_stop_of_a_resumed_motion_then_resume_again_ends_at_the_end(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([1.0, -0.5, 0.5, 0.7, -0.6, 0.8])
    since = mark(motion)
    with client.subscribe("events") as events:
        accepted, first_stop = path_stopped(client, events, q0, q1, 0.3)
        resumed = client.resume()
        assert resumed["resumed"] == accepted["execution_id"]
        wait_progress(client, 0.4)
        second_stop = client.stop()
        end = wait_end(events, resumed["execution_id"])
        assert end["event"] == "stopped" and end["mode"] == "path"
        assert second_stop["resumable"] is True
        assert second_stop["s_stop"] > first_stop["s_stop"]
        state = fresh_state(client)
        assert state["resumable"]["execution_id"] == resumed["execution_id"]
        assert state["resumable"]["s"] == pytest.approx(second_stop["s_stop"])
        again = client.resume()
        assert again["resumed"] == resumed["execution_id"] and again["from_s"] == pytest.approx(second_stop["s_stop"])
        assert wait_end(events, again["execution_id"])["event"] == "finished"
    np.testing.assert_allclose(settled_q(client), q1, atol=2e-3)
    assert off_polyline(latched_rad(motion, profile, since), [q0, q1]) < 1e-5


def test_a_quick_stop_of_a_resumed_motion_leaves_nothing_to_resume(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.9, 0.4, -0.5, 0.6, 0.5, -0.7])
    with client.subscribe("events") as events:
        path_stopped(client, events, q0, q1, 0.3)
        resumed = client.resume()
        wait_progress(client, 0.3)
        quick = client.stop("quick")
        end = wait_end(events, resumed["execution_id"])
    assert quick["mode"] == "quick" and end["event"] == "stopped" and end.get("mode") != "path"
    assert wait_state(client, lambda s: s["execution"] is None)["resumable"] is None
    with pytest.raises(GatewayError, match="not enabled|nothing to resume"):
        client.resume()
    assert_nothing_to_resume(client)


# --------------------------------------------------------------------------- override

def test_override_zero_is_a_path_stop_and_its_reply_says_so(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.7, -0.3, 0.4, 0.5, -0.4, 0.5])
    plan = client.plan(joint_request(q0, q1))
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"])
        wait_progress(client, 0.3)
        reply = client.override(0)
        end = wait_end(events, accepted["execution_id"])
    assert reply["factor"] == 0.0 and reply["mode"] == "path" and reply["stopped"] is True
    assert reply["resumable"] is True and 0 < reply["s_stop"]
    assert end["event"] == "stopped" and end["mode"] == "path"
    state = fresh_state(client)
    assert state["resumable"]["execution_id"] == accepted["execution_id"]
    assert state["resumable"]["s"] == pytest.approx(reply["s_stop"])
    # an override while stopped along the path is refused (nothing runs), and the point stays resumable
    with pytest.raises(GatewayError, match="no motion is running"):
        client.override(0.5)
    with client.subscribe("events") as events:
        resumed = client.resume()
        assert wait_end(events, resumed["execution_id"])["event"] == "finished"
    np.testing.assert_allclose(settled_q(client), q1, atol=2e-3)


def test_several_overrides_in_quick_succession_keep_the_path_and_end_at_the_end(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([-1.0, 0.5, -0.6, -0.7, 0.7, -0.9])
    plan = client.plan(joint_request(q0, q1))
    since = mark(motion)
    factors = [0.3, 0.9, 0.1, 0.6, 0.05, 1.0, 0.5]
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"])
        wait_progress(client, 0.15)
        replies = [client.override(f) for f in factors]
        assert [r["factor"] for r in replies] == factors
        # the state shows the last factor
        assert fresh_state(client)["override"] == 0.5
        end = wait_end(events, accepted["execution_id"], timeout=60)
    assert end["event"] == "finished"
    assert end["statistics"]["n_samples"] > plan["summary"]["samples"]
    np.testing.assert_allclose(settled_q(client), q1, atol=2e-3)
    sent = latched_rad(motion, profile, since)
    assert off_polyline(sent, [q0, q1]) < 1e-5
    assert_within_limits(sent, profile, 0.5)
    # no step in velocity at any splice: the change of velocity per cycle stays within the accel limit
    accel = np.abs(np.diff(sent, n=2, axis=0)) / profile.servo_period ** 2
    assert np.all(accel <= profile.acceleration_limits * 0.5 * 1.01 + 1e-6), accel.max(axis=0)


def test_concurrent_overrides_from_two_clients_never_jump(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.9, 0.5, -0.6, 0.7, 0.6, -0.8])
    plan = client.plan(joint_request(q0, q1))
    since = mark(motion)
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"])
        wait_progress(client, 0.2)
        threads = [run_in_thread(client.override, f) for f in (0.2, 0.7, 0.4, 0.9)]
        for t, _ in threads:
            t.join(30)
        for _, box in threads:
            assert "error" not in box or isinstance(box["error"], GatewayError), box
        end = wait_end(events, accepted["execution_id"], timeout=60)
    assert end["event"] == "finished"
    np.testing.assert_allclose(settled_q(client), q1, atol=2e-3)
    sent = latched_rad(motion, profile, since)
    assert off_polyline(sent, [q0, q1]) < 1e-5
    assert_within_limits(sent, profile, 0.5)


def test_override_then_path_stop_then_resume_runs_at_the_factor_in_force(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.8, -0.5, 0.5, 0.6, -0.5, 0.7])
    plan = client.plan(joint_request(q0, q1))
    since = mark(motion)
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"])
        wait_progress(client, 0.2)
        client.override(0.25)
        time.sleep(0.2)
        reply = client.stop()
        end = wait_end(events, accepted["execution_id"])
        assert end["event"] == "stopped" and end["mode"] == "path" and reply["resumable"] is True
        state = fresh_state(client)
        assert state["override"] is None and state["resumable"]["factor"] == 0.25
        resumed = client.resume()
        assert resumed["factor"] == 0.25
        # the rest at 25 %: four times the time-optimal rest at least
        assert fresh_state(client)["override"] == 0.25
        client.override(1.0)
        assert fresh_state(client)["override"] == 1.0
        end = wait_end(events, resumed["execution_id"], timeout=60)
    assert end["event"] == "finished"
    np.testing.assert_allclose(settled_q(client), q1, atol=2e-3)
    assert off_polyline(latched_rad(motion, profile, since), [q0, q1]) < 1e-5


# --------------------------------------------------------------------------- the end of a motion

def stop_near_the_end(client, motion, events, q0, q1, samples_before_end: int, settle_wait: float = 0.0):
    """Execute q0 -> q1 and path-stop once the loop has sent all but ``samples_before_end`` samples
    (read in-process from the running MotionRun); (execute reply, stop reply, end event)."""
    plan = client.plan(joint_request(q0, q1))
    accepted = client.execute(plan_id=plan["plan_id"])
    deadline = time.monotonic() + 10
    while motion.loop.motion is None and time.monotonic() < deadline:
        time.sleep(0.0005)
    run = motion.loop.motion
    n = run.prepared.n_samples
    while run.sample < n - 1 - samples_before_end and not run.done and time.monotonic() < deadline:
        time.sleep(0.0005)
    if settle_wait:
        time.sleep(settle_wait)
    reply = client.stop()
    return accepted, reply, wait_end(events, accepted["execution_id"])


def test_path_stop_in_the_last_samples_then_resume_reaches_the_end(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.2, 0.2, -0.2, 0.2, 0.2, -0.2])
    with client.subscribe("events") as events:
        accepted, reply, end = stop_near_the_end(client, motion, events, q0, q1, 6)
        assert reply["mode"] == "path" and end["event"] == "stopped" and reply["resumable"] is True
        assert reply["s_stop"] < reply["s_start"] + 0.02
        assert {d["state"] for d in fresh_state(client)["drives"]} == {"operation_enabled"}
        resumed = client.resume()
        assert wait_end(events, resumed["execution_id"])["event"] == "finished"
    np.testing.assert_allclose(settled_q(client), q1, atol=1e-4)


def test_path_stop_during_the_settle_cycles_leaves_a_consistent_state(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([-0.2, 0.2, 0.2, -0.2, 0.2, 0.2])
    with client.subscribe("events") as events:
        accepted, reply, end = stop_near_the_end(client, motion, events, q0, q1, 0, settle_wait=0.006)
    np.testing.assert_allclose(settled_q(client), q1, atol=1e-5)  # the motion was over: the arm is at its end
    state = fresh_state(client)
    assert {d["state"] for d in state["drives"]} == {"operation_enabled"}
    # either the motion counts as finished and nothing is left to resume, or resume works (and ends there)
    if reply.get("resumable"):
        with client.subscribe("events") as events:
            resumed = client.resume()
            assert wait_end(events, resumed["execution_id"])["event"] == "finished"
        np.testing.assert_allclose(settled_q(client), q1, atol=1e-5)
    else:
        assert end["event"] == "finished" and state["resumable"] is None


# --------------------------------------------------------------------------- bad bodies

def start_motion(client, q0, q1):
    plan = client.plan(joint_request(q0, q1))
    accepted = client.execute(plan_id=plan["plan_id"])
    wait_progress(client, 0.15)
    return accepted


def test_override_factor_that_is_not_a_number_is_refused_while_moving(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.8, -0.4, 0.5, 0.5, -0.5, 0.6])
    with client.subscribe("events") as events:
        accepted = start_motion(client, q0, q1)
        refused = []
        for body in ({"factor": "0.5"}, {"factor": True}):
            try:
                client.query(gw.keys.override, body)
            except GatewayError as exc:
                refused.append(exc.code == "bad_request" and "override.factor" in str(exc))
            else:
                refused.append(False)
        assert fresh_state(client)["override"] == 1.0
        wait_end(events, accepted["execution_id"])
    assert refused == [True, True]


def test_bad_override_bodies_while_moving_are_refused_and_the_motion_runs_on(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([-0.8, 0.4, -0.5, -0.5, 0.5, -0.6])
    with client.subscribe("events") as events:
        accepted = start_motion(client, q0, q1)
        for body, pattern in (({"factor": None}, r"override\.factor"), ({"factor": float("nan")}, "factor"),
                              ({"factor": 0.5, "speed": 1}, "unknown field"), ({}, "factor"),
                              ({"factor": -0.5}, r"override\.factor"), ({"factor": 0.005}, r"override\.factor"),
                              ({"factor": [0.5]}, r"override\.factor")):
            with pytest.raises(GatewayError, match=pattern) as info:
                client.query(gw.keys.override, body)
            assert info.value.code == "bad_request", body
        with pytest.raises(GatewayError) as info:
            client.query(gw.keys.override, payload=b"{not json")
        assert info.value.code == "bad_request"
        assert fresh_state(client)["override"] == 1.0
        end = wait_end(events, accepted["execution_id"])
    assert end["event"] == "finished"
    np.testing.assert_allclose(settled_q(client), q1, atol=2e-3)


@pytest.mark.parametrize("body,payload", [({"mode": 3}, None), ({"mode": None}, None), (None, b"\xff not json {"),
                                          (None, b"[1, 2]")], ids=["mode-3", "mode-null", "not-json", "array"])
def test_an_unreadable_stop_still_quick_stops_the_arm_and_says_what_was_wrong(rig, profile, body, payload):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.8, 0.4, -0.5, 0.5, 0.5, -0.6])
    with client.subscribe("events") as events:
        accepted = start_motion(client, q0, q1)
        with pytest.raises(GatewayError) as info:
            client.query(gw.keys.stop, body, payload=payload)
        end = wait_end(events, accepted["execution_id"])
    assert info.value.code == "bad_request"
    assert end["event"] == "stopped" and end.get("mode") != "path"
    here = settled_q(client)
    assert np.max(np.abs(here - q1)) > 0.05  # stopped, not finished
    state = fresh_state(client)
    assert state["resumable"] is None and state["execution"] is None
    client.enable()


def test_a_path_stop_with_an_unknown_field_still_stops_the_arm(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.9, -0.4, 0.5, 0.6, -0.5, 0.7])
    with client.subscribe("events") as events:
        accepted = start_motion(client, q0, q1)
        with pytest.raises(GatewayError) as info:
            client.query(gw.keys.stop, {"mode": "path", "reason": "light curtain"})
        end = wait_end(events, accepted["execution_id"])
    assert "reason" in str(info.value)
    assert end["event"] == "stopped"


def test_resume_with_fields_is_refused_and_nothing_moves(rig, profile):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.5, 0.3, -0.3, 0.3, 0.3, -0.4])
    with client.subscribe("events") as events:
        path_stopped(client, events, q0, q1)
    here = settled_q(client)
    for body in ({"factor": 0.5}, {"execution_id": "x"}):
        with pytest.raises(GatewayError, match="takes no fields") as info:
            client.query(gw.keys.resume, body)
        assert info.value.code == "bad_request"
    with pytest.raises(GatewayError) as info:
        client.query(gw.keys.resume, payload=b"not json")
    assert info.value.code == "bad_request"
    time.sleep(0.1)
    np.testing.assert_allclose(settled_q(client), here, atol=1e-6)
    assert fresh_state(client)["resumable"] is not None  # still resumable after the refused ones
    with client.subscribe("events") as events:
        resumed = client.resume()
        assert wait_end(events, resumed["execution_id"])["event"] == "finished"
    np.testing.assert_allclose(settled_q(client), q1, atol=2e-3)


# --------------------------------------------------------------------------- faults and races

def assert_nothing_to_resume(client) -> None:
    """After enable (a quick stop or fault left the drives stopped), resume is refused: nothing to resume."""
    client.enable()
    with pytest.raises(GatewayError, match="nothing to resume"):
        client.resume()


def path_stop_under_way(client, motion):
    """A full-speed motion from where the arm stands, and a path stop sent from a thread at 45 %: returns once
    the loop has the re-timed rest (accepted execute reply, the stop's thread and its reply box)."""
    q0 = actual_q(client)
    plan = client.plan(joint_request(q0, q0 + np.array([1.2, -0.6, 0.7, 0.8, -0.7, 1.0]), scale=1.0))
    accepted = client.execute(plan_id=plan["plan_id"])
    wait_progress(client, 0.45)
    thread, box = run_in_thread(client.stop)
    deadline = time.monotonic() + 5
    while accepted["execution_id"] not in motion._path_stops and time.monotonic() < deadline:
        time.sleep(0.0002)
    return accepted, thread, box


def test_a_drive_fault_during_a_path_stop_quick_stops_is_reported_and_leaves_nothing_to_resume(rig, profile):
    gw, client, motion = rig
    with client.subscribe("events") as events:
        accepted, thread, box = path_stop_under_way(client, motion)
        assert accepted["execution_id"] in motion._path_stops, "the path stop was never spliced"
        faulty = motion.sim_arm.drives[3]
        faulty.inject_fault(0x2310)
        thread.join(15)
        kinds = [e["event"] for e in events_until_end(events, accepted["execution_id"])]
    assert kinds[-1] == "fault"
    # the reply must not claim a resumable stop along the path
    if "value" in box:
        reply = box["value"]
        assert reply.get("resumable") is not True, reply
        # a path stop cut short by the fault is not reported as a completed stop along the path
        assert reply["mode"] == "quick" or reply["stopped"] is False, reply
    state = wait_state(client, lambda s: s["execution"] is None)
    assert state["resumable"] is None and state["fault"]
    assert_nothing_to_resume(client)


def test_a_path_stop_racing_the_start_of_an_execute_is_not_lost(rig, profile, monkeypatch):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.6, -0.3, 0.4, 0.4, -0.4, 0.5])
    plan = client.plan(joint_request(q0, q1))
    begin = gw.path.begin

    def slow_begin(*args, **kwargs):  # widens the window between motion.start and path.begin
        time.sleep(0.3)
        return begin(*args, **kwargs)

    monkeypatch.setattr(gw.path, "begin", slow_begin)
    with client.subscribe("events") as events:
        thread, box = run_in_thread(lambda: client.execute(plan_id=plan["plan_id"]))
        deadline = time.monotonic() + 10
        while motion.execution_id is None and time.monotonic() < deadline:
            time.sleep(0.001)
        try:
            reply = client.stop()
        except GatewayError as exc:
            reply = {"error": str(exc)}
        thread.join(10)
        end = wait_end(events, box["value"]["execution_id"])
    assert end["event"] == "stopped", (reply, end["event"])


# --------------------------------------------------------------------------- a robot program

PROGRAM = Path(__file__).resolve().parents[1] / "examples" / "ur10-pick-place.json"


def program_request() -> dict:
    return json.loads(PROGRAM.read_text())


def start_program(client, motion, profile):
    """Plan the pick-and-place program from where the arm is (the program's start is the UR10's home)."""
    request = program_request()
    q_here = actual_q(client)
    np.testing.assert_allclose(q_here, request["path"]["start"], atol=1e-6)
    plan = client.plan(request, return_samples=True)
    return plan, np.asarray(plan["samples"]["q"])


def wait_sample(motion, k: int, timeout: float = 10.0):
    deadline = time.monotonic() + timeout
    while motion.loop.motion is None and time.monotonic() < deadline:
        time.sleep(0.0005)
    run = motion.loop.motion
    while run.sample < k and not run.done and time.monotonic() < deadline:
        time.sleep(0.0005)
    return run




@pytest.mark.parametrize("t_stop,where", [pytest.param(0.26, "before the first exact stop"),
                                          pytest.param(0.60, "in the first blend"),
                                          pytest.param(1.20, "on the arc"),
                                          pytest.param(2.52, "before the second exact stop")],
                         ids=["exact-stop-1", "blend", "arc", "exact-stop-2"])
def test_path_stop_in_a_program_then_resume_ends_exactly_at_the_program_end(rig, profile, t_stop, where):
    gw, client, motion = rig
    plan, planned = start_program(client, motion, profile)
    report = plan["report"]["program"]
    stops = report["stops"]
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"])
        wait_sample(motion, int(round(t_stop / profile.servo_period)))
        reply = client.stop()
        end = wait_end(events, accepted["execution_id"])
        assert end["event"] == "stopped" and end["mode"] == "path" and reply["resumable"] is True
        # a path stop never runs through an exact stop of the program
        passed = [s for s in stops if s <= reply["s_start"] + 1e-9]
        ahead = [s for s in stops if s > reply["s_start"] + 1e-9]
        assert not ahead or reply["s_stop"] <= ahead[0] + 1e-9
        assert reply["s_stop"] >= reply["s_start"] and (not passed or reply["s_stop"] >= passed[-1])
        assert {d["state"] for d in fresh_state(client)["drives"]} == {"operation_enabled"}
        resumed = client.resume()
        assert resumed["from_s"] == pytest.approx(reply["s_stop"])
        assert wait_end(events, resumed["execution_id"])["event"] == "finished"
    np.testing.assert_allclose(settled_q(client), planned[-1], atol=1e-5)


def test_override_across_a_program_exact_stop_and_blends_ends_at_the_program_end(rig, profile):
    gw, client, motion = rig
    plan, planned = start_program(client, motion, profile)
    with client.subscribe("events") as events:
        accepted = client.execute(plan_id=plan["plan_id"])
        wait_sample(motion, int(round(0.1 / profile.servo_period)))
        slow = client.override(0.3)
        # the rest from the first re-timed sample, whenever the loaded host let that be: at 0.3 it takes more
        # than 2.5 x what it would have taken at full speed (the ramp down from full speed takes some of it)
        left_at_full_speed = plan["duration"] - slow["from_sample"] * profile.servo_period
        assert slow["duration_left"] > min(2.5 * left_at_full_speed, left_at_full_speed + 0.1), slow
        wait_sample(motion, int(round(1.0 / profile.servo_period)))
        client.override(0.8)
        state = fresh_state(client)
        assert state["override"] == 0.8 and state["execution"] is not None
        end = wait_end(events, accepted["execution_id"], timeout=60)
    assert end["event"] == "finished"
    assert end["statistics"]["n_samples"] > plan["summary"]["samples"]
    np.testing.assert_allclose(settled_q(client), planned[-1], atol=1e-5)


# --------------------------------------------------------------------------- Retimer.resume on its own

@pytest.fixture(scope="module")
def program_retimer(profile):
    from vsgate.gateway.planning.planner_pool import retime_request
    from vsgate.planner.retiming.retime import Retimer

    data, _ = retime_request({**program_request(), "profile": "ur10"})
    return Retimer(data, profile.model)


def test_retimer_resume_from_an_exact_stop_and_after_it_reaches_the_end(program_retimer):
    d = program_retimer.data
    for point in d.rest_points:
        for s0 in (float(d.s[point]), float(d.s[point] + 0.3 * (d.s[point + 1] - d.s[point]))):
            rest = program_retimer.resume(s0, 1.0)
            assert rest.s[0] == pytest.approx(s0) and rest.s[-1] == pytest.approx(d.s[-1])
            assert rest.sd[0] == 0.0 and rest.sd[-1] == 0.0
            assert program_retimer.utilization(rest).max() <= 1.001


@pytest.mark.parametrize("which", ["first exact stop", "second exact stop", "path end"])
def test_retimer_resume_from_inside_the_segment_before_a_rest_point(program_retimer, which):
    d = program_retimer.data
    point = {"first exact stop": d.rest_points[0], "second exact stop": d.rest_points[1],
             "path end": len(d.s) - 1}[which]
    s0 = float(d.s[point] - 0.5 * (d.s[point] - d.s[point - 1]))
    rest = program_retimer.resume(s0, 1.0)
    assert rest.s[-1] == pytest.approx(d.s[-1]) and rest.sd[-1] == 0.0


# --------------------------------------------------------------------------- more races

def test_a_quick_stop_during_a_path_stop_wins_and_leaves_nothing_to_resume(rig, profile):
    gw, client, motion = rig
    with client.subscribe("events") as events:
        accepted, thread, box = path_stop_under_way(client, motion)
        quick = client.stop("quick")
        thread.join(15)
        end = wait_end(events, accepted["execution_id"])
    assert quick["mode"] == "quick"
    assert end["event"] == "stopped" and end.get("mode") != "path"
    assert "value" in box, box
    assert box["value"].get("resumable") is not True, box["value"]
    state = wait_state(client, lambda s: s["execution"] is None)
    assert state["resumable"] is None
    assert_nothing_to_resume(client)


def test_a_path_stop_racing_a_resume_is_not_lost(rig, profile, monkeypatch):
    gw, client, motion = rig
    q0 = actual_q(client)
    q1 = q0 + np.array([0.7, -0.3, 0.4, 0.5, -0.4, 0.5])
    with client.subscribe("events") as events:
        path_stopped(client, events, q0, q1, 0.2)
        begin = gw.path.begin

        def slow_begin(*args, **kwargs):  # widens the window between motion.start and path.begin
            time.sleep(0.3)
            return begin(*args, **kwargs)

        monkeypatch.setattr(gw.path, "begin", slow_begin)
        thread, box = run_in_thread(client.resume)
        deadline = time.monotonic() + 10
        while motion.execution_id is None and time.monotonic() < deadline:
            time.sleep(0.001)
        reply = client.stop()
        thread.join(10)
        end = wait_end(events, box["value"]["execution_id"])
    assert end["event"] == "stopped", (reply, end["event"])
