"""A program's VS stretch by stretch between its exact stops (``vsgate.planner.programs.program_sinking``) is the
one run over the whole program: the same grid profile, the same plan (issue 20 item 4)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import vsgate
from vsgate.planner.planning import cached_profile, solve_problem
from vsgate.planner.programs.program_problem import program_problem
from vsgate.planner.programs.program_sinking import SegmentedSinking, stretches
from vsgate.planner.spec.request import parse_request
from vsgate.planner.vs.sinking import VelocitySinking

ROOT = Path(__file__).resolve().parent.parent
HOME = [0.0, -1.9, 1.9, -1.5708, -1.5708, 0.0]


def _pick_and_place(grid: int) -> dict:
    """The shipped example (6 moves: two exact stops, three blends) at ``grid`` segments per move."""
    request = json.loads((ROOT / "examples" / "ur10-pick-place.json").read_text())
    return {**request, "grid": grid}


def _stops_only() -> dict:
    """Joint and linear moves, every corner an exact stop, one move at its own velocity scale."""
    moves = [{"kind": "joint", "target": [0.4, -1.8, 1.8, -1.5708, -1.5708, 0.3]},
             {"kind": "joint", "target": [0.1, -1.7, 1.6, -1.4, -1.5708, 0.0], "limits": {"velocity_scale": 0.4}},
             {"kind": "joint", "target": HOME}]
    return {"profile": "ur10", "grid": 60, "path": {"kind": "program", "start": HOME, "moves": moves}}


def _problem(request: dict):
    profile = cached_profile(request["profile"])
    req = parse_request(request, profile)
    return req, program_problem(req, profile)


def test_stretches_split_at_interior_rest_points_only():
    assert stretches(11, np.array([4, 7])) == [(0, 4), (4, 7), (7, 10)]
    assert stretches(11, np.array([], dtype=int)) == [(0, 10)]
    assert stretches(11, np.array([0, 7, 7, 10])) == [(0, 7), (7, 10)]  # ends and repeats are no new stretch


@pytest.mark.parametrize("request_", [_pick_and_place(16), _stops_only()], ids=["pick-and-place", "stops-only"])
def test_the_stretches_give_the_grid_profile_of_the_whole_run(request_):
    req, problem = _problem(request_)
    s, rows, mid = problem.grid_rows(req.method.spacing)
    assert problem.rest_points.size >= 2
    whole = VelocitySinking(rows, s, req.method, mid_rows=mid, rest_points=problem.rest_points)
    split = problem.sinking(rows, s, req.method, mid)
    assert isinstance(split, SegmentedSinking) and len(split.parts) == problem.rest_points.size + 1
    a, b = whole.run(), split.run()
    assert b.duration() == pytest.approx(a.duration(), rel=1e-9)
    np.testing.assert_allclose(b.x, a.x, rtol=1e-9, atol=1e-12 * a.x.max())
    assert b.refine_rounds == a.refine_rounds
    assert np.all(b.x[problem.rest_points] == 0.0)
    np.testing.assert_allclose(split.mmv, whole.mmv, rtol=1e-12)
    # the planner's repair lowers caps on the whole grid: the stretches take their part of them
    cap = np.full(len(s), np.inf)
    cap[int(np.argmax(a.x))] = 0.25 * a.x.max()
    c, d = whole.run(cap), split.run(cap)
    assert d.duration() == pytest.approx(c.duration(), rel=1e-9) and c.duration() > a.duration()
    np.testing.assert_allclose(d.x, c.x, rtol=1e-9, atol=1e-12 * a.x.max())


def test_a_plan_is_the_same_stretch_by_stretch_as_in_one_run():
    request_ = _stops_only()
    req, split = _problem(request_)
    _, whole = _problem(request_)
    whole.segmented = False
    a, b = solve_problem(whole, req), solve_problem(split, req)
    assert b.report["grid_duration"] == pytest.approx(a.report["grid_duration"], rel=1e-9)
    assert b.duration == a.duration and len(b.samples) == len(a.samples)
    np.testing.assert_allclose(b.samples.q, a.samples.q, rtol=0, atol=1e-9)
    assert [m["duration"] for m in b.report["program"]["moves"]] == pytest.approx(
        [m["duration"] for m in a.report["program"]["moves"]], rel=1e-9)
    assert vsgate.plan(request_).report["grid_duration"] == pytest.approx(b.report["grid_duration"], rel=1e-12)
