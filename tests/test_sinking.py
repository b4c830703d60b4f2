"""vsgate.planner.vs.sinking: the algorithm object on hand-solvable cases; maximality, sinking, refinement."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vsgate.planner.vs import sinking as vs
from vsgate.planner.constraint.constraints import JointAccelerationConstraint, JointVelocityConstraint, PathPoints, Rows
from vsgate.planner.geometry.paths import JointSplinePath
from vs_cases import multi_joint_rows, rows_for


# ------------------------------------------------------------------ hand-solvable cases
L, V, A = 10.0, 1.0, 1.0


def one_joint_line():
    return JointSplinePath([[0.0], [L]])


@pytest.mark.parametrize("discretization", ["interpolation", "collocation"])
def test_bang_bang_with_cruise_is_exact(discretization):
    path = one_joint_line()
    s = np.linspace(0, L, 1001)
    g = vs.solve(rows_for(path, s, [V], [A]), s, vs.VsOptions(discretization=discretization))
    assert g.duration() == pytest.approx(L / V + V / A, rel=1e-12)


def test_acceleration_only_is_bang_bang():
    path = one_joint_line()
    s = np.linspace(0, L, 1000 + 1)
    g = vs.solve(rows_for(path, s, [1e6], [A]), s, vs.VsOptions())
    assert g.duration() == pytest.approx(2.0 * math.sqrt(L / A), rel=1e-12)


@pytest.mark.parametrize("N", [10, 100, 1000])
def test_velocity_only_has_one_segment_ramps(N):
    # with no acceleration limit the rest-to-rest ends cost one segment each: T = L/V·(1 + 2/N)
    path = one_joint_line()
    s = np.linspace(0, L, N + 1)
    g = vs.solve(rows_for(path, s, [V], [1e12]), s, vs.VsOptions())
    assert g.duration() == pytest.approx(L / V * (1 + 2 / N), rel=1e-9)


def test_paper_variant_converges_on_the_same_case():
    path = one_joint_line()
    s = np.linspace(0, L, 51)
    g = vs.solve(rows_for(path, s, [V], [A]), s, vs.VsOptions.paper())
    # the scan quantises ṡ, the step sinking lowers by whole steps: slower, but close
    assert L / V + V / A <= g.duration() < (L / V + V / A) * 1.02


# ------------------------------------------------------------------ stages
def test_result_satisfies_every_segment_inequality_and_is_maximal():
    path, s, rows = multi_joint_rows()
    alg = vs.VelocitySinking(rows, s, vs.VsOptions())
    g = alg.run()
    sr = alg.seg_rows
    seg = np.arange(len(s) - 1)
    assert not sr.violation(seg, g.x).any()
    assert np.all(g.x <= g.mmv ** 2 * (1 + 1e-12))
    # maximal: raising any single interior point by 1e-6 breaks a constraint or the cap
    rng = np.random.default_rng(0)
    for i in rng.choice(np.arange(1, len(s) - 1), 30, replace=False):
        x = g.x.copy()
        x[i] *= 1 + 1e-6
        broken = sr.violation(np.array([i - 1, i]), x).any() or x[i] > (g.mmv[i] ** 2) * (1 + 1e-9)
        assert broken, f"point {i} could be raised"


def test_sinking_counts_iterations_and_lowers_pmv():
    # a PMV that is too fast somewhere: start from the MMV alone and let sinking do all the work
    path, s, rows = multi_joint_rows(200)
    alg = vs.VelocitySinking(rows, s, vs.VsOptions())
    cap = np.minimum(alg.mmv, alg.seg_rows.caps)
    start = cap.copy()
    start[0] = start[-1] = 0.0
    x, iterations, sunk = alg.backend.sink(alg.seg_rows, start, vs.VsOptions().max_iterations)
    assert iterations > 0 and sunk > 0
    # the same greatest solution as PMV + sinking under the same caps
    np.testing.assert_allclose(x, alg._run(cap, False).x, rtol=1e-9, atol=1e-12)


def test_joint_at_rest_and_reversal_points_are_handled():
    # joint 2 never moves (q'_2 = 0 everywhere), joint 1 reverses (q'_1 = 0 inside)
    path = JointSplinePath([[0.0, 0.3], [1.0, 0.3], [0.0, 0.3]])
    s = np.linspace(*path.path_interval, 501)
    g = vs.solve(rows_for(path, s, [1.0, 1.0], [2.0, 2.0]), s, vs.VsOptions())
    assert np.isfinite(g.duration())
    # passing through the reversal: the velocity there is limited by |q''| ṡ² ≤ a, not zero
    i = int(np.argmin(np.abs(path(s, 1)[:, 0])))
    assert g.x[i] > 0


def test_refining_the_coupled_caps_never_loses_and_helps_on_coarse_grids():
    # a coarse grid over a long spline: the caps that replace ṡ²-dominated rows bind everywhere
    path = JointSplinePath([[0.0, 0.0], [2.0, -1.0], [0.5, 1.5], [3.0, 0.0]])
    s = np.linspace(*path.path_interval, 21)
    pts_mid = PathPoints.of(path, 0.5 * (s[1:] + s[:-1]))
    rows = rows_for(path, s, [1.0, 1.2], [2.0, 3.0])
    mid = Rows.stack([JointVelocityConstraint([1.0, 1.2]).rows(pts_mid), JointAccelerationConstraint([2.0, 3.0]).rows(pts_mid)])
    plain = vs.VelocitySinking(rows, s, vs.VsOptions(refine_rounds=0), mid_rows=mid).run()
    refined = vs.VelocitySinking(rows, s, vs.VsOptions(), mid_rows=mid).run()
    assert refined.refine_rounds > 0
    assert refined.duration() < plain.duration()
    alg = vs.VelocitySinking(rows, s, vs.VsOptions(), mid_rows=mid)
    assert not alg.seg_rows.violation(np.arange(len(s) - 1), refined.x).any()
    seg, W, p2, q2, p1, q1 = alg.seg_rows._coupled  # the coupled rows themselves hold too
    x = refined.x
    assert np.all(p2 * x[seg] + q2 * x[seg + 1] + p1 * np.sqrt(x[seg]) + q1 * np.sqrt(x[seg + 1]) <= W * (1 + 1e-9) + 1e-12)
