"""Unit tests of the velocity sinking stages, and exact values on hand-solvable cases."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vsgate.planner import kernel as _kernel
from vsgate.planner import sinking as vs
from vsgate.planner.constraints import JointAccelerationConstraint, JointVelocityConstraint, PathPoints, Rows
from vsgate.errors import InfeasibleError
from vsgate.planner.paths import JointSplinePath


def rows_for(path, s, vmax=None, amax=None):
    pts = PathPoints.of(path, s)
    parts = []
    if vmax is not None:
        parts.append(JointVelocityConstraint(vmax).rows(pts))
    if amax is not None:
        parts.append(JointAccelerationConstraint(amax).rows(pts))
    return Rows.stack(parts)


# ------------------------------------------------------------------ closed-form bound
@pytest.mark.parametrize("rho,gamma,delta", [(2.0, 0.5, 0.0), (2.0, 0.5, 0.3), (2.0, 0.5, -0.3), (1.0, -0.2, 1.5),
                                             (3.0, 0.0, 0.7)])
def test_max_x_is_the_first_root(rho, gamma, delta):
    x = float(vs.max_x(rho, gamma, delta))
    y = math.sqrt(x)
    h = lambda y: rho - delta * y - gamma * y * y  # noqa: E731
    assert abs(h(y)) < 1e-9
    ys = np.linspace(0, y, 200)
    assert np.all(h(ys) >= -1e-9)


def test_max_x_unbounded_cases():
    assert np.isinf(vs.max_x(1.0, -1.0, 0.0))  # convex, never crosses zero
    assert np.isinf(vs.max_x(1.0, 0.0, -1.0))
    assert vs.max_x(0.0, 1.0, 0.0) == 0.0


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
def multi_joint_rows(N=400):
    path = JointSplinePath([[0.0, 0.0, 0.0], [1.0, -0.5, 0.3], [0.2, 0.8, 0.3], [1.5, 0.0, -1.0]])
    s = np.linspace(*path.path_interval, N + 1)
    return path, s, rows_for(path, s, [1.0, 1.5, 2.0], [3.0, 2.0, 4.0])


def test_exact_atc_opens_and_closes_the_acceleration_interval():
    path, s, rows = multi_joint_rows()
    avc, atc = vs.avc_atc_exact(rows)
    dq, ddq = path(s, 1), path(s, 2)
    amax = np.array([3.0, 2.0, 4.0])

    def interval(i, x):
        lo, hi = -np.inf, np.inf
        for j in range(3):
            a, b = dq[i, j], ddq[i, j]
            if abs(a) < 1e-12:
                continue
            bounds = sorted([(-amax[j] - b * x) / a, (amax[j] - b * x) / a])
            lo, hi = max(lo, bounds[0]), min(hi, bounds[1])
        return lo, hi

    for i in range(0, len(s), 37):
        if not np.isfinite(atc[i]):
            continue
        lo, hi = interval(i, atc[i] * (1 - 1e-6))
        assert lo <= hi
        lo, hi = interval(i, atc[i] * (1 + 1e-6))
        assert lo > hi
    # AVC from the velocity rows: ṡ ≤ v_j / |q'_j|
    expected = np.min((np.array([1.0, 1.5, 2.0]) / np.maximum(np.abs(dq), 1e-300)) ** 2, axis=1)
    np.testing.assert_allclose(avc, expected, rtol=1e-12)


def test_scan_atc_is_below_and_near_exact():
    path, s, rows = multi_joint_rows(100)
    avc, atc = vs.avc_atc_exact(rows)
    scan = vs.atc_scan(rows, np.sqrt(avc), 2000)
    finite = np.isfinite(atc) & (atc < avc)
    assert np.all(scan[finite] <= atc[finite] * (1 + 1e-12))
    # resolution of the scan: one level of sqrt(avc)/1999 in ṡ
    assert np.all(np.sqrt(atc[finite]) - np.sqrt(scan[finite]) <= np.sqrt(avc[finite]) / 1999 + 1e-12)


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


@pytest.mark.skipif(not _kernel.AVAILABLE, reason="C kernel not built")
@pytest.mark.parametrize("disc", ["interpolation", "collocation"])
def test_c_kernel_matches_python_reference(disc):
    path, s, rows = multi_joint_rows(300)
    a = vs.solve(rows, s, vs.VsOptions(discretization=disc, backend="python"))
    b = vs.solve(rows, s, vs.VsOptions(discretization=disc, backend="c"))
    np.testing.assert_allclose(a.x, b.x, rtol=1e-12, atol=1e-15)
    assert a.iterations == b.iterations
    pa, ta = vs.avc_atc_exact(rows, "python")
    pb, tb = vs.avc_atc_exact(rows, "c")
    np.testing.assert_allclose(pa, pb, rtol=1e-12)
    np.testing.assert_allclose(ta, tb, rtol=1e-12)


def test_sinking_counts_iterations_and_lowers_pmv():
    # a PMV that is too fast somewhere: start from the MMV alone and let sinking do all the work
    path, s, rows = multi_joint_rows(200)
    alg = vs.VelocitySinking(rows, s, vs.VsOptions())
    cap = np.minimum(alg.mmv, alg.seg_rows.caps)
    start = cap.copy()
    start[0] = start[-1] = 0.0
    x, iterations, sunk = vs.sink(alg.seg_rows, start, vs.VsOptions())
    assert iterations > 0 and sunk > 0
    # the same greatest solution as PMV + sinking under the same caps
    np.testing.assert_allclose(x, alg._run(cap, False).x, rtol=1e-9, atol=1e-12)


def test_static_infeasibility_names_s_and_joint():
    path, s, rows = multi_joint_rows(50)
    hi = rows.hi.copy()
    hi[20, 4] = -0.5  # acceleration row of joint 2 cannot hold rest at s[20]
    bad = Rows(rows.a, rows.b, rows.e, rows.lo, hi, rows.limit, rows.joint)
    with pytest.raises(InfeasibleError, match=rf"s = {s[20]:.6g}.*joint 2"):
        vs.solve(bad, s, vs.VsOptions())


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


@pytest.mark.skipif(not _kernel.AVAILABLE, reason="C kernel not built")
@pytest.mark.parametrize("disc", ["interpolation", "collocation"])
@pytest.mark.parametrize("with_mid", [True, False])
def test_c_segment_build_matches_python_reference(disc, with_mid):
    # rows with viscous terms and sign changes of q' so that coupled and slack inequalities occur
    path = JointSplinePath([[0.0, 0.0], [2.0, -1.0], [0.5, 1.5], [3.0, 0.0]])
    s = np.linspace(*path.path_interval, 61)
    rows = rows_for(path, s, [1.0, 1.2], [2.0, 3.0])
    rows = Rows(rows.a, rows.b, np.where(rows.a != 0, 0.05 * rows.a, 0.0), rows.lo, rows.hi, rows.limit, rows.joint)
    mid = None
    if with_mid:
        m = rows_for(path, 0.5 * (s[1:] + s[:-1]), [1.0, 1.2], [2.0, 3.0])
        mid = Rows(m.a, m.b, np.where(m.a != 0, 0.05 * m.a, 0.0), m.lo, m.hi, m.limit, m.joint)
    mmv = np.minimum(*vs.avc_atc_exact(rows))
    c = vs.SegmentRows.build(rows, s, disc, mid, mmv, backend="c")
    py = vs.SegmentRows.build(rows, s, disc, mid, mmv, backend="python")
    for name in ("p2", "p1", "q2", "q1", "W", "caps"):
        np.testing.assert_allclose(getattr(c, name), getattr(py, name), rtol=1e-13, atol=0, err_msg=name)
    np.testing.assert_array_equal(c.upper, py.upper)
    np.testing.assert_array_equal(c.row, py.row)
    assert c.viscous and py.viscous
    assert c.has_coupled == py.has_coupled
    for a, b in zip(c._coupled, py._coupled):
        np.testing.assert_allclose(a, b, rtol=1e-13)
