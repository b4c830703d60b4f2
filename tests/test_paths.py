"""Path objects: ``derivatives`` (several orders at once, the planner's grid rows use it) is ``path(ss, k)``."""
from __future__ import annotations

import numpy as np
import pytest

from vsgate.planner.geometry import paths
from vsgate.planner.geometry.paths import JointSplinePath
from vsgate.planner.planning import build_path, cached_profile
from vsgate.planner.spec.request import parse_request

WAYPOINTS = [[0, 0, 0, 0, 0, 0], [1, -.5, .3, .2, .1, 0], [0.2, .8, .3, -.4, .5, 1], [1.5, 0, -1, 0, 0, .3]]


def _check(path, ss, orders=(0, 1, 2)):
    got = path.derivatives(ss, orders)
    assert len(got) == len(orders)
    for k, arr in zip(orders, got):
        want = path(ss, k)
        assert arr.shape == want.shape
        np.testing.assert_allclose(arr, want, rtol=1e-13, atol=1e-13 * np.abs(want).max())


def test_a_joint_spline_at_knots_between_them_and_beyond_its_ends():
    path = JointSplinePath(WAYPOINTS)
    ss = np.linspace(-0.01, path.path_interval[1] + 0.01, 301)
    ss[[40, 150]] = path.knots[1], path.knots[2]  # a knot exactly: the piece to its right, as scipy's
    assert paths._spline_eval is not None  # the C evaluation is what is tested here
    _check(path, ss)
    _check(path, ss, (1, 3))  # other orders: scipy's evaluation


@pytest.mark.parametrize("kind", ["line", "circle"])
def test_a_cartesian_path_any_orders(kind):
    req = {"line": {"kind": "line", "start": [1.4507, 0.2558, 0.4899], "end": [-0.3334, -0.9160, -0.1551]},
           "circle": {"kind": "circle", "center": [0.9, 0.0, 0.5], "radius": 0.2, "normal": [0, 0, 1]}}[kind]
    profile = cached_profile("paper-arm")
    path = build_path(parse_request({"profile": "paper-arm", "path": req, "grid": 10}, profile), profile)
    ss = np.linspace(*path.path_interval, 257)
    _check(path, ss)
    _check(path, ss, (2, 3))
