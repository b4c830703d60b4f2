"""Re-timing a planned motion along its path (vsgate.planner.retiming.retime): stop at the minimum admissible s̈,
override transitions inside every limit, resume from rest, the plan-time override."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import vsgate
from vsgate.errors import RequestError
from vsgate.planner.retiming.retime import Retimer, check_factor, reference_stopping_distance
from vsgate.planner.retiming.retime_data import RetimeData

ROOT = Path(__file__).resolve().parents[1]
LINE = {"kind": "line", "start": [1.4507, 0.2558, 0.4899], "end": [-0.3334, -0.9160, -0.1551]}


@pytest.fixture(scope="module")
def line():
    plan = vsgate.plan({"profile": "paper-arm", "path": LINE, "grid": 1000})
    return plan, Retimer(RetimeData.from_plan(plan), plan.profile.model)


@pytest.fixture(scope="module")
def program():
    plan = vsgate.plan(json.loads((ROOT / "examples" / "ur10-pick-place.json").read_text()))
    return plan, Retimer(RetimeData.from_plan(plan), plan.profile.model)


def tool_points(plan, q: np.ndarray) -> np.ndarray:
    import pinocchio as pin

    model = plan.profile.model
    data = model.createData()
    frame = model.getFrameId(plan.profile.tool_frame) if hasattr(plan.profile, "tool_frame") else model.nframes - 1
    out = []
    for qk in q:
        pin.framesForwardKinematics(model, data, qk)
        out.append(data.oMf[frame].translation.copy())
    return np.array(out)


def test_check_factor_names_the_bad_value():
    assert check_factor(0) == 0.0 and check_factor(0.01) == 0.01 and check_factor(1) == 1.0
    for bad in (1.5, 0.005, -0.1, float("nan"), "fast", None):
        with pytest.raises(RequestError, match=r"override\.factor"):
            check_factor(bad)


def test_override_one_reproduces_the_planned_samples(line):
    plan, r = line
    S = plan.samples
    for k in (0, 40, len(S) // 2):
        tail = r.retime(S.s[k], S.sd[k], 1.0)
        n = len(S) - k - 1
        assert len(tail) == n
        np.testing.assert_allclose(tail.q, S.q[k + 1:], atol=1e-9)


def test_path_stop_is_within_one_percent_of_the_minimum_stopping_distance(line):
    plan, r = line
    S = plan.samples
    k = int(np.argmax(S.sd))  # full speed
    tail = r.retime(S.s[k], S.sd[k], 0.0)
    ours = tail.s[-1] - S.s[k]
    ref = reference_stopping_distance(r, S.s[k], S.sd[k])
    assert abs(ours / ref - 1.0) <= 0.01, (ours, ref)
    assert tail.sd[-1] == 0.0 and np.all(np.diff(tail.s) >= -1e-12)
    assert r.utilization(tail).max() <= 1.001


def test_path_stop_keeps_the_tool_on_the_line(line):
    plan, r = line
    S = plan.samples
    k = int(np.argmax(S.sd))
    tail = r.retime(S.s[k], S.sd[k], 0.0)
    p = tool_points(plan, tail.q)
    a, b = np.array(LINE["start"]), np.array(LINE["end"])
    d = (b - a) / np.linalg.norm(b - a)
    dev = np.linalg.norm((p - a) - np.outer((p - a) @ d, d), axis=1)
    assert dev.max() < 1e-4  # 0.1 mm


@pytest.mark.parametrize("factor", [0.01, 0.1, 0.5, 1.0])
def test_override_transitions_stay_within_every_limit_and_end_at_rest_at_the_end(program, factor):
    plan, r = program
    S = plan.samples
    worst = 0.0
    for k in range(0, len(S) - 1, 23):  # through moves, blends and the exact stops
        tail = r.retime(S.s[k], S.sd[k], factor)
        worst = max(worst, r.utilization(tail).max())
        assert tail.s[-1] == pytest.approx(r.data.s[-1]) and tail.sd[-1] == 0.0
        # no step in velocity at the splice: the first re-timed sample is one period's worth from sample k
        assert np.all(np.abs(tail.q[0] - S.q[k]) <= plan.profile.velocity_limits * S.period * 1.001 + 1e-12)
    assert worst <= 1.001


def test_override_down_then_up_is_continuous_and_slower(program):
    plan, r = program
    S = plan.samples
    k = len(S) // 4
    slow = r.retime(S.s[k], S.sd[k], 0.1)
    assert slow.duration > 3 * (S.duration - k * S.period)
    m = len(slow) // 3
    back = r.retime(slow.s[m], slow.sd[m], 1.0)
    assert r.utilization(back).max() <= 1.001
    qd_join = (back.q[0] - slow.q[m]) / S.period
    assert np.all(np.abs(qd_join - slow.qd[m]) <= plan.profile.acceleration_limits * S.period * 1.01 + 1e-9)


def test_resume_from_a_path_stop_reaches_the_end_from_rest(program):
    plan, r = program
    S = plan.samples
    k = len(S) // 3
    stop = r.retime(S.s[k], S.sd[k], 0.0)
    rest = r.resume(stop.s[-1], 1.0)
    assert rest.s[0] == stop.s[-1] and rest.sd[0] == 0.0
    np.testing.assert_allclose(rest.q[0], stop.q[-1], atol=1e-12)
    np.testing.assert_allclose(rest.q[-1], S.q[-1], atol=1e-9)
    assert r.utilization(rest).max() <= 1.0 + 1e-6
    half = r.resume(stop.s[-1], 0.5)
    assert half.duration == pytest.approx(2 * rest.duration, rel=0.02)


def test_plan_time_override_slows_the_plan_and_keeps_the_optimum_for_live_override():
    request = {"profile": "paper-arm", "path": LINE, "grid": 400}
    full = vsgate.plan(request)
    half = vsgate.plan({**request, "override": 0.5})
    assert half.duration == pytest.approx(2 * full.duration, abs=2 * full.samples.period)
    assert half.report["override"] == 0.5 and half.report["peak"] <= 1.001
    d_full, d_half = RetimeData.from_plan(full), RetimeData.from_plan(half)
    np.testing.assert_allclose(d_half.x, d_full.x, rtol=1e-2)  # both the time-optimal profile
    for bad in (0.0, 1.2, "x"):
        with pytest.raises(RequestError, match="override"):
            vsgate.plan({**request, "override": bad})
