"""Stops along the path on the stop grid (vsgate.planner.retiming.retime_data.stop_grid): from states across
blended programs and single moves, slow ones next to exact stops included, the stopping distance is within
1 % of an independent minimum (a fine integration of the constraints' own rows,
``reference_stopping_distance``; for a straight joint move also the acceleration-only closed form below
it), the batch (stop_batch) and the single stop (Retimer) give the same stop, and every sample of it is
within every limit (1.001) and on the path."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import vsgate
from vsgate.commands.demo import demo_requests
from vsgate.planner.retiming.retime import Retimer, reference_stopping_distance
from vsgate.planner.retiming.retime_data import STOP_MAX_SPLIT, RetimeData, stop_counts, stop_grid
from vsgate.planner.retiming.stop_batch import stop_profiles, stop_tails
from vsgate.profile import load_profile

ROOT = Path(__file__).resolve().parents[1]
GRID = 100  # per move: coarse plan segments, where a constant s̈ per segment cost most


def _program(name: str) -> dict:
    if name == "pick-place":
        return {**json.loads((ROOT / "examples" / "ur10-pick-place.json").read_text()), "grid": GRID}
    if name == "program-joint":
        return {**json.loads((ROOT / "examples" / "ur10-program-joint.json").read_text()), "grid": GRID}
    (_, request), = demo_requests(load_profile(name), GRID)  # the demo's own program on that profile
    return request


def _retimer(request: dict):
    plan = vsgate.plan(request)
    return plan, Retimer(RetimeData.from_plan(plan), plan.profile.model)


@pytest.fixture(scope="module", params=["pick-place", "program-joint", "paper-arm"])
def program(request):
    return _retimer(_program(request.param))


def _instants(plan, r: Retimer, n: int = 10) -> np.ndarray:
    """Sample indices spread over the motion, plus slow ones just before and after each exact stop."""
    S = plan.samples
    ks = set(np.linspace(1, len(S) - 2, n).astype(int).tolist())
    moving = S.sd > 1e-6
    for s_stop in r.data.s[r.data.rest_points]:
        k = int(np.searchsorted(S.s, s_stop))
        for j in (k - 6, k - 3, k + 3, k + 6):
            if 0 < j < len(S) - 1 and moving[j]:
                ks.add(j)
    return np.array(sorted(ks))


def _excess(r: Retimer, s0: float, sd0: float, s_end: float) -> float:
    ref = reference_stopping_distance(r, s0, sd0, substeps=10)  # midpoint rule: converged to 1e-6 there
    return (s_end - s0) / ref - 1.0


def test_stops_in_blended_programs_are_within_one_percent_of_the_minimum(program):
    plan, r = program
    S = plan.samples
    ks = _instants(plan, r)
    batch = stop_profiles(r, S.s[ks], S.sd[ks])
    worst = []
    for k, (s, x) in zip(ks, batch):
        one_s, one_x = r.profile(S.s[k], S.sd[k], 0.0)
        np.testing.assert_allclose(one_s, s, rtol=0, atol=1e-12)  # the batch is the single stop
        np.testing.assert_allclose(one_x, x, rtol=1e-9, atol=1e-12)
        worst.append(_excess(r, S.s[k], S.sd[k], s[-1]))
    worst = np.array(worst)
    # never shorter than the minimum (to the reference's own integration error), at most 1 % longer
    assert worst.min() >= -2e-3 and worst.max() <= 0.01, (worst.min(), worst.max(), ks[np.argmax(worst)])


def test_stop_samples_stay_within_every_limit_and_on_the_path(program):
    plan, r = program
    S = plan.samples
    ks = _instants(plan, r)
    tails = stop_tails(r, S.s[ks], S.sd[ks])
    for k, tail in zip(ks, tails):
        assert not isinstance(tail, str), tail
        assert r.utilization(tail).max() <= 1.001
        assert tail.sd[-1] == 0.0 and np.all(tail.sd >= 0.0)
        assert np.all(np.diff(np.concatenate([[S.s[k]], tail.s])) >= -1e-12)
        np.testing.assert_allclose(tail.q, plan.path(tail.s, 0), atol=1e-12)  # on the path itself
        one = r.retime(S.s[k], S.sd[k], 0.0)
        assert len(one) == len(tail)
        np.testing.assert_allclose(one.q, tail.q, atol=1e-9)


@pytest.fixture(scope="module")
def joint_move():
    request = {"profile": "ur10", "grid": GRID, "path": {"kind": "joint", "waypoints": [
        [0.0, -1.9, 1.9, -1.5708, -1.5708, 0.0], [1.2, -1.2, 1.0, -0.8, -1.0, 1.5]]}}
    return _retimer(request)


def test_single_move_stops_are_within_one_percent_and_above_the_acceleration_bound(joint_move):
    plan, r = joint_move
    S = plan.samples
    ks = np.linspace(1, len(S) - 2, 12).astype(int)
    batch = stop_profiles(r, S.s[ks], S.sd[ks])
    # a straight joint move: q' constant, q'' = 0, so the acceleration rows alone allow s̈ ≥ −min_j A_j/|q'_j|
    dq = np.abs(plan.path(np.array([S.s[1]]), 1)[0])
    with np.errstate(divide="ignore"):
        decel = float(np.min(plan.profile.acceleration_limits / dq))
    for k, (s, x) in zip(ks, batch):
        ours = s[-1] - S.s[k]
        assert ours >= S.sd[k] ** 2 / (2.0 * decel) * (1 - 1e-9)
        assert -2e-3 <= _excess(r, S.s[k], S.sd[k], s[-1]) <= 0.01
        np.testing.assert_allclose(s, r.profile(S.s[k], S.sd[k], 0.0)[0], rtol=0, atol=1e-12)


def test_the_stop_grid_keeps_the_plan_grid_its_rows_rest_points_and_factors(program):
    plan, r = program
    d = r.data
    counts = stop_counts(d)
    assert counts.min() >= 1 and counts.max() <= STOP_MAX_SPLIT and counts.max() > 1
    fine = stop_grid(d, counts)
    first = np.concatenate([[0], np.cumsum(counts)])
    np.testing.assert_array_equal(fine.s[first], d.s)
    assert np.all(np.diff(fine.s) > 0)
    for name in ("a", "b", "e", "lo", "hi"):
        np.testing.assert_array_equal(getattr(fine.rows, name)[first], getattr(d.rows, name))
    np.testing.assert_array_equal(fine.s[fine.rest_points], d.s[d.rest_points])
    for kind, f in d.factors.items():
        np.testing.assert_array_equal(fine.factors[kind], np.repeat(f, counts))
    assert r.stopper.stopper is r.stopper and r.stopper.data.s.shape == fine.s.shape
