"""Grid spacing (``vsgate.planner.vs.spacing``): the points themselves, and what graded ends buy a plan."""
from __future__ import annotations

import numpy as np
import pytest

import vsgate
from vsgate.errors import RequestError
from vsgate.planner.spec.request import parse_request
from vsgate.planner.vs.spacing import LEVELS, RATIO, grid_points, with_midpoints
from vsgate.profile import load_profile

# a long UR10 joint path cruising at the velocity limits for most of it (the planner benchmark's random 3)
WAYPOINTS = [[1.22, -1.29, -0.4, -0.05, -0.3, 1.77], [0.78, -0.84, -2.5, 2.96, 0.19, -1.74],
             [-0.0, -4.09, 2.03, 4.92, -4.44, -1.43], [2.31, -1.87, 0.34, -0.84, 2.76, 4.61],
             [3.9, 1.22, -1.71, 4.49, -4.79, -2.03]]


def test_uniform_is_linspace_and_graded_keeps_the_ends_and_the_count():
    np.testing.assert_array_equal(grid_points(0.0, 3.0, 100, "uniform"), np.linspace(0.0, 3.0, 101))
    s = grid_points(0.0, 3.0, 100, "graded")
    assert len(s) == 101 and s[0] == 0.0 and s[-1] == 3.0 and np.all(np.diff(s) > 0)
    h = np.diff(s)
    np.testing.assert_allclose(h[1:LEVELS + 1] / h[:LEVELS], RATIO, rtol=1e-9)  # geometric up to the middle
    np.testing.assert_allclose(h[LEVELS:-LEVELS], h[50], rtol=1e-9)            # uniform middle
    np.testing.assert_allclose(h[::-1], h, rtol=1e-9)                          # both ends alike
    assert h[0] < h[50] / 25


def test_only_rest_ends_are_graded_and_short_grids_grade_less():
    h = np.diff(grid_points(1.0, 2.0, 100, "graded", (False, True)))
    np.testing.assert_allclose(h[:80], h[0], rtol=1e-9)
    assert h[-1] < h[0] / 25
    np.testing.assert_array_equal(grid_points(0.0, 1.0, 3, "graded"), np.linspace(0.0, 1.0, 4))
    h8 = np.diff(grid_points(0.0, 1.0, 8, "graded"))
    assert h8[0] < h8[3] and len(h8) == 8
    with pytest.raises(ValueError, match="grid spacing: one of auto, graded, uniform, got 'log'"):
        grid_points(0.0, 1.0, 10, "log")


def test_midpoints_lie_halfway_on_any_grid():
    s = grid_points(0.0, 2.0, 40, "graded")
    s2 = with_midpoints(s, "graded")
    np.testing.assert_array_equal(s2[::2], s)
    np.testing.assert_allclose(s2[1::2], 0.5 * (s[:-1] + s[1:]))


def _plan(spacing: str, grid: int = 100):
    return vsgate.plan({"profile": "ur10", "grid": grid, "friction": False, "method": {"spacing": spacing},
                        "path": {"kind": "joint", "waypoints": WAYPOINTS}})


def test_graded_ends_make_a_coarse_plan_shorter_and_keep_every_sample_within_its_limits():
    uniform, graded, fine = _plan("uniform"), _plan("graded"), _plan("uniform", 2000)
    assert graded.report["method"]["spacing"] == "graded" and uniform.report["method"]["spacing"] == "uniform"
    t_u, t_g, t_f = (p.report["grid_duration"] for p in (uniform, graded, fine))
    # the fine plan is (nearly) the optimum: grading recovers most of what the coarse uniform grid loses
    assert t_f <= t_g < t_u
    assert (t_g - t_f) < 0.5 * (t_u - t_f)
    for p in (uniform, graded):
        assert p.report["peak"] <= 1.001 and p.report["repair_rounds"] == 0


def test_spacing_is_a_request_field_named_in_errors():
    ur10 = load_profile("ur10")
    req = {"profile": "ur10", "path": {"kind": "joint", "waypoints": WAYPOINTS}}
    assert parse_request(dict(req, method={"variant": "paper"}), ur10).method.spacing == "uniform"
    assert parse_request(dict(req, method={"spacing": "uniform"}), ur10).to_dict()["method"]["spacing"] == "uniform"
    assert parse_request(req, ur10).method.spacing == "auto"
    assert vsgate.plan(dict(req, grid=100)).report["method"]["spacing"] == "graded"  # auto, second order
    with pytest.raises(RequestError, match=r"method\.spacing: must be one of auto, graded, uniform, got 'chebyshev'"):
        parse_request(dict(req, method={"spacing": "chebyshev"}), ur10)


def test_a_program_is_graded_at_its_exact_stops_and_ends_only():
    start = [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
    a, b = [0.5, -1.5, 1.5, -1.5708, -1.5708, 0.0], [1.0, -1.9, 1.9, -1.5708, -1.5708, 0.3]
    p = vsgate.plan({"profile": "ur10", "grid": 100, "method": {"spacing": "graded"},
                     "path": {"kind": "program", "start": start,
                              "moves": [{"kind": "joint", "target": a}, {"kind": "joint", "target": b}]}})
    s, stop = p.grid.s, p.report["program"]["stops"][0]
    i = int(np.argmin(np.abs(s - stop)))
    h = np.diff(s)
    assert s[i] == pytest.approx(stop, abs=1e-12) and p.grid.x[i] == 0.0
    first, second = h[i // 2], h[i + (len(h) - i) // 2]  # each move's uniform middle
    assert h[0] < first / 25 and h[i - 1] < first / 25 and h[i] < second / 25 and h[-1] < second / 25
    assert p.report["peak"] <= 1.001
