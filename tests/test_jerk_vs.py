"""vsgate.planner.third_order.jerk_vs: third-order velocity sinking (the C kernel _jerkvs), against closed forms and the LP."""
from __future__ import annotations

import numpy as np
import pytest
import yaml

import vsgate
from vsgate.errors import RequestError
from vsgate.planner.third_order import jerk_vs
from vsgate.planner.vs import sinking as vs
from vsgate.planner.constraint.constraints import JointAccelerationConstraint, JointVelocityConstraint
from vsgate.planner.third_order.jerk import JerkOptions, ThirdOrder
from vsgate.planner.third_order.jerk_vs import JerkSinking
from vsgate.planner.geometry.paths import JointSplinePath
from vsgate.profile import PROFILES_DIR
from test_jerk import sampled_peaks
from vs_cases import rows_for

pytestmark = pytest.mark.skipif(not jerk_vs.AVAILABLE, reason="the _jerkvs kernel is not built (setup.py build_ext)")


def stage(path, N, vmax, amax):
    """(s, rows, mid rows, kinematic constraints, second-order GridProfile) of velocity/acceleration limits."""
    s = np.linspace(*path.path_interval, N + 1)
    rows, mid = rows_for(path, s, vmax, amax), rows_for(path, 0.5 * (s[1:] + s[:-1]), vmax, amax)
    grid = vs.VelocitySinking(rows, s, vs.VsOptions(), mid_rows=mid).run()
    return s, rows, mid, [JointVelocityConstraint(vmax), JointAccelerationConstraint(amax)], grid


def sink(path, N, vmax, amax, jerk):
    s, rows, mid, kinematic, grid = stage(path, N, vmax, amax)
    third = JerkSinking(path, s, rows, mid, np.asarray(jerk, float), kinematic=kinematic)
    prof = third.solve(grid.x)
    assert third.method == "vs", third.method  # the kernel's own answer, not the LP it falls back to
    return grid, prof


# ------------------------------------------------------------------ closed forms, one joint
@pytest.mark.parametrize("L,V,A,J", [(10.0, 1.0, 1.0, 10.0), (10.0, 1.0, 2.0, 50.0), (4.0, 2.0, 1.5, 3.0)])
def test_one_joint_rest_to_rest_time_is_the_s_curve(L, V, A, J):
    # T = L/V + V/A + A/J: the time-optimal jerk-limited motion reaching V and A (V ≥ A²/J, L ≥ V·(V/A + A/J));
    # within the whole-grid LP's tolerance of it (tests/test_jerk.py: the grid's end ramps and the rows' margin)
    exact = L / V + V / A + A / J
    path = JointSplinePath([[0.0], [L]])
    grid, prof = sink(path, 1000, [V], [A], [J])
    assert exact * (1 - 1e-9) <= prof.duration() <= exact * 1.02
    peaks = sampled_peaks(path, prof, 1e-3, V, A, J)
    assert max(peaks["velocity"], peaks["acceleration"], peaks["jerk"]) <= 1.001
    assert peaks["first_qdd"] < 1e-9 and peaks["last_qdd"] < 1e-9


def test_the_profile_stays_below_the_second_order_one_and_its_timing_is_continuous():
    path = JointSplinePath([[0.0], [10.0]])
    grid, prof = sink(path, 400, [1.0], [1.0], [10.0])
    assert np.all(prof.x <= grid.x * (1 + 1e-12))
    assert prof.duration() >= grid.duration()
    t = np.linspace(0, prof.duration(), 20001)
    s, sd, sdd = prof.timed.at(t)
    assert np.all(np.diff(s) >= -1e-15) and s[-1] == pytest.approx(10.0) and sd[-1] == 0.0
    assert np.max(np.abs(np.diff(sdd))) / (t[1] - t[0]) <= 10.0 * 1.001  # path jerk = joint jerk on this path


@pytest.mark.parametrize("seed,k", [(1, 10.0), (3, 10.0), (2, 50.0), (5, 50.0)])
def test_random_paths_are_feasible_and_close_to_the_whole_grid_lp(seed, k):
    rng = np.random.default_rng(seed)
    path = JointSplinePath(rng.uniform(-1.5, 1.5, size=(rng.integers(2, 5), 3)))
    vmax, amax = rng.uniform(0.5, 2.0, 3), rng.uniform(1.0, 5.0, 3)
    N = 300
    s, rows, mid, kinematic, grid = stage(path, N, vmax, amax)
    third = JerkSinking(path, s, rows, mid, k * amax, kinematic=kinematic)
    prof = third.solve(grid.x)
    assert third.method == "vs"
    lp = ThirdOrder(path, s, rows, mid, k * amax, JerkOptions(method="lp"), kinematic=kinematic).solve(grid.x)
    assert grid.duration() * (1 - 1e-9) <= prof.duration() <= lp.duration() * 1.01
    peaks = sampled_peaks(path, prof, 1e-3, vmax, amax, k * amax)
    assert max(peaks["velocity"], peaks["acceleration"]) <= 1.001, peaks
    assert peaks["jerk"] <= 1.02, peaks  # between the five points of a segment; vsgate.plan's sample check repairs


# ------------------------------------------------------------------ through vsgate.plan
@pytest.fixture(scope="module")
def jerk_profile(tmp_path_factory):
    data = yaml.safe_load((PROFILES_DIR / "ur10.yaml").read_text())
    data["urdf"] = str(PROFILES_DIR / "ur10.urdf")
    data["name"] = "ur10-jerk-vs"
    for j in data["joints"]:
        j["jerk"] = 10.0 * j["acceleration"]
    path = tmp_path_factory.mktemp("profiles") / "ur10-jerk-vs.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_plans_are_vs_by_default_and_hold_every_limit_at_every_sample(jerk_profile):
    wp = [[0, -1.57, 1.57, 0, 1.57, 0], [1, -1, 1, 0.5, 1, 0.5]]
    req = {"profile": jerk_profile, "path": {"kind": "joint", "waypoints": wp}, "grid": 300, "servo_period": 0.001}
    p = vsgate.plan(req)
    assert p.report["third_order"]["method"] == "vs"
    # every 1 ms sample of every limit, jerk by finite differences (the planner's own sample check)
    assert p.report["peak"] <= 1.001 and max(p.report["peak_utilization"]["jerk"]) <= 1.001
    assert p.report["grid_duration"] >= p.report["third_order"]["second_order_duration"]
    assert np.abs(p.samples.qdd[[0, -1]]).max() < 1e-9
    lp = vsgate.plan({**req, "method": {"jerk": "lp"}})
    assert p.report["grid_duration"] <= lp.report["grid_duration"] * 1.01


@pytest.mark.parametrize("grid", [3, 4, 10])
def test_the_smallest_grids_plan(jerk_profile, grid):
    wp = [[0, -1.57, 1.57, 0, 1.57, 0], [0.5, -1.57, 1.57, 0, 1.57, 0]]
    p = vsgate.plan({"profile": jerk_profile, "path": {"kind": "joint", "waypoints": wp}, "grid": grid})
    assert p.report["peak"] <= 1.001


def test_grid_2_on_a_jerk_profile_is_a_request_error_naming_the_limit(jerk_profile):
    wp = [[0, -1.57, 1.57, 0, 1.57, 0], [0.5, -1.57, 1.57, 0, 1.57, 0]]
    with pytest.raises(RequestError, match="at least 3 segments") as err:
        vsgate.plan({"profile": jerk_profile, "path": {"kind": "joint", "waypoints": wp}, "grid": 2})
    assert err.value.exit_code == 2


# ------------------------------------------------------------------ tiny moves (issue #20: every grid second order plans)
@pytest.mark.parametrize("move", [1e-7, 1e-8])
@pytest.mark.parametrize("grid", [10, 100, 1000, 10000])
def test_tiny_jerk_limited_moves_plan_at_every_grid_within_every_limit(jerk_profile, move, grid):
    # solved in a rescaled path parameter (jerk_scale), and by the LP where the move never reaches the
    # second-order bound (below_the_bound): before, 1000 and 10000 segments ended in "the profile stops between
    # s = 1e-10 and s = 2e-10; use more grid segments"
    wp = [[0, -1.57, 1.57, 0, 1.57, 0], [move, -1.57, 1.57, 0, 1.57, 0]]
    p = vsgate.plan({"profile": jerk_profile, "path": {"kind": "joint", "waypoints": wp}, "grid": grid})
    assert p.report["peak"] <= 1.001 and max(p.report["peak_utilization"]["jerk"]) <= 1.001
    assert np.abs(p.samples.qdd[[0, -1]]).max() < 1e-9
    assert np.abs(p.samples.q[-1] - wp[-1]).max() == 0.0
    # never faster than the time-optimal one-joint motion: four phases of ±J (V and A are out of reach)
    jerk = yaml.safe_load(open(jerk_profile).read())["joints"][0]["jerk"]
    exact = 4.0 * (move / (2.0 * jerk)) ** (1.0 / 3.0)
    assert exact * (1 - 1e-9) <= p.report["grid_duration"] <= 1.15 * exact, (p.report["grid_duration"], exact)
    assert p.report["third_order"]["method"].startswith("reduced (vs: a move too short")


def test_a_move_too_short_for_the_bound_is_told_from_one_that_reaches_it():
    s = np.linspace(0.0, 1.0, 101)
    dq = np.ones((100, 1))
    x_upper = np.minimum(np.minimum(2.0 * s, 2.0 * (1.0 - s)), 0.25)  # V = 0.5, A = 1 on a unit move
    assert not jerk_vs.below_the_bound(s, dq, np.array([10.0]), x_upper)
    assert jerk_vs.below_the_bound(s, dq, np.array([0.01]), x_upper)  # peak ṡ² ≈ 0.017: jerk alone shapes it


def test_the_rescaled_parameter_is_exact_for_a_power_of_two_and_keeps_the_rows():
    from vsgate.planner.third_order.jerk_scale import ScaledPath, scale_of, scaled_rows

    path = JointSplinePath([[0.0, 0.0], [3e-7, 1e-7], [5e-7, -2e-7]])
    s = np.linspace(*path.path_interval, 11)
    c = scale_of(s)
    assert c == 2.0 ** np.round(np.log2(s[-1])) and scale_of(np.linspace(0.0, 1.0, 5)) == 1.0
    sp = ScaledPath(path, s[0], c)
    sigma = (s - s[0]) / c
    for k in (0, 1, 2, 3):
        assert np.array_equal(sp(sigma, k), path(s, k) * c ** k)  # a power of two: exact
    # a row's value is the same in both parameters: a·s̈ + b·ṡ² + e·ṡ with σ̇ = ṡ/c, σ̈ = s̈/c
    rows = rows_for(path, s, [1.0, 1.0], [2.0, 2.0])
    r = scaled_rows(rows, c)
    sd, sdd = 1e-4, 3e-2
    v_s = rows.a * sdd + rows.b * sd ** 2 + rows.e * sd
    v_sigma = r.a * (sdd / c) + r.b * (sd / c) ** 2 + r.e * (sd / c)
    assert np.allclose(v_s, v_sigma, rtol=1e-12, atol=0.0)
