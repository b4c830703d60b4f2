"""vsgate.planner.third_order.jerk (+ jerk_rows, jerk_trajectory): jerk-limited profiles on top of velocity sinking."""
from __future__ import annotations

import numpy as np
import pytest
import yaml
from hypothesis import given, settings, strategies as st

import vsgate
from vsgate.planner.vs import sinking as vs
from vsgate.planner.constraint.constraints import JointAccelerationConstraint, JointVelocityConstraint
from vsgate.planner.third_order.jerk import JerkOptions, ThirdOrder
from vsgate.planner.third_order.jerk_trajectory import JerkTimedProfile
from vsgate.planner.geometry.paths import JointSplinePath
from vsgate.planner.trajectory import resample
from vsgate.profile import PROFILES_DIR
from vs_cases import rows_for


METHODS = ("reduced", "lp")
#: closed-form tolerance per method: the reduced LP's s̈ is piecewise linear on a sub-grid
TOLERANCE = {"reduced": 1.025, "lp": 1.02}


def jerk_limited(path, N, vmax, amax, jerk, method="reduced"):
    """(second-order GridProfile, JerkProfile) with velocity/acceleration rows at grid points and midpoints."""
    s = np.linspace(*path.path_interval, N + 1)
    rows, mid = rows_for(path, s, vmax, amax), rows_for(path, 0.5 * (s[1:] + s[:-1]), vmax, amax)
    grid = vs.VelocitySinking(rows, s, vs.VsOptions(), mid_rows=mid).run()
    kinematic = [JointVelocityConstraint(vmax), JointAccelerationConstraint(amax)]
    third = ThirdOrder(path, s, rows, mid, np.asarray(jerk, float), JerkOptions(method=method), kinematic=kinematic)
    return grid, third.solve(grid.x)


def sampled_peaks(path, profile, period, vmax, amax, jerk) -> dict:
    """Peak |value| / limit at samples every ``period`` s; jerk by finite differences of the sampled q̈."""
    smp = resample(profile.timed, path, period)
    fd = np.abs(np.diff(smp.qdd, axis=0)) / period
    return {"velocity": np.max(np.abs(smp.qd) / vmax), "acceleration": np.max(np.abs(smp.qdd) / amax),
            "jerk": np.max(fd / jerk), "first_qdd": np.max(np.abs(smp.qdd[0])), "last_qdd": np.max(np.abs(smp.qdd[-1]))}


# ------------------------------------------------------------------ closed forms, one joint
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("L,V,A,J", [(10.0, 1.0, 1.0, 10.0), (10.0, 1.0, 2.0, 50.0), (4.0, 2.0, 1.5, 3.0)])
def test_one_joint_rest_to_rest_time_is_the_s_curve(L, V, A, J, method):
    # the time-optimal jerk-limited motion reaching V and A: T = L/V + V/A + A/J (valid when V ≥ A²/J
    # and L ≥ V·(V/A + A/J), true for all three cases)
    assert V >= A * A / J and L >= V * (V / A + A / J)
    exact = L / V + V / A + A / J
    grid, prof = jerk_limited(JointSplinePath([[0.0], [L]]), 1000, [V], [A], [J], method)
    assert exact * (1 - 1e-9) <= prof.duration() <= exact * TOLERANCE[method]
    assert grid.duration() == pytest.approx(L / V + V / A, rel=1e-6)  # the second-order bound
    peaks = sampled_peaks(JointSplinePath([[0.0], [L]]), prof, 1e-3, V, A, J)
    assert max(peaks["velocity"], peaks["acceleration"], peaks["jerk"]) <= 1.001
    assert peaks["first_qdd"] < 1e-9 and peaks["last_qdd"] < 1e-9  # at rest with zero acceleration


@pytest.mark.parametrize("method", METHODS)
def test_one_joint_time_when_the_acceleration_limit_is_not_reached(method):
    # A never reached (A ≥ √(V·J)): T = L/V + 2√(V/J) for L ≥ 2V√(V/J)
    L, V, A, J = 5.0, 1.0, 10.0, 4.0
    exact = L / V + 2.0 * np.sqrt(V / J)
    _, prof = jerk_limited(JointSplinePath([[0.0], [L]]), 1000, [V], [A], [J], method)
    assert exact * (1 - 1e-9) <= prof.duration() <= exact * TOLERANCE[method]


def test_timing_is_continuous_in_acceleration():
    _, prof = jerk_limited(JointSplinePath([[0.0], [10.0]]), 200, [1.0], [1.0], [10.0])
    t = np.linspace(0, prof.duration(), 20001)
    s, sd, sdd = prof.timed.at(t)
    assert np.all(np.diff(s) >= -1e-15)
    dt = t[1] - t[0]
    assert np.max(np.abs(np.diff(sdd))) / dt <= 10.0 * 1.001  # path jerk = joint jerk on this path
    np.testing.assert_allclose(np.diff(s) / dt, 0.5 * (sd[1:] + sd[:-1]), atol=1e-6)  # ṡ is the derivative of s
    assert s[-1] == pytest.approx(10.0) and sd[-1] == 0.0


def test_scaled_timing_scales_jerk_by_lambda_cubed():
    _, prof = jerk_limited(JointSplinePath([[0.0], [10.0]]), 200, [1.0], [1.0], [10.0])
    slow = prof.timed.scaled(0.5)
    assert slow.duration == pytest.approx(2.0 * prof.duration(), rel=1e-9)
    t = np.linspace(0, prof.duration(), 501)
    np.testing.assert_allclose(slow.at(2.0 * t)[2], 0.25 * prof.timed.at(t)[2], atol=1e-9)


def test_profile_needs_motion_at_both_ends():
    with pytest.raises(ValueError, match="≥ 3 segments"):
        JerkTimedProfile(np.linspace(0, 1, 4), np.zeros(4), np.zeros(4))


@pytest.mark.parametrize("method", METHODS)
def test_an_upper_bound_that_stops_inside_the_path_is_a_planner_error(method):
    # x_upper = 0 at an interior grid point (e.g. caps of repair rounds driven to zero): no jerk-limited
    # profile passes a stop with s̈ continuous and ṡ > 0 inside; InfeasibleError, not a ValueError or a crash
    from vsgate.errors import InfeasibleError

    path, N = JointSplinePath([[0.0], [10.0]]), 200
    s = np.linspace(*path.path_interval, N + 1)
    rows, mid = rows_for(path, s, [1.0], [1.0]), rows_for(path, 0.5 * (s[1:] + s[:-1]), [1.0], [1.0])
    x_upper = vs.VelocitySinking(rows, s, vs.VsOptions(), mid_rows=mid).run().x.copy()
    x_upper[N // 2] = 0.0
    third = ThirdOrder(path, s, rows, mid, np.array([10.0]), JerkOptions(method=method),
                       kinematic=[JointVelocityConstraint([1.0]), JointAccelerationConstraint([1.0])])
    with np.errstate(all="ignore"), pytest.raises(InfeasibleError, match="jerk-limited profile"):
        third.solve(x_upper)


# ------------------------------------------------------------------ properties over random paths and limits
@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.sampled_from([10.0, 50.0]), method=st.sampled_from(METHODS))
def test_random_paths_are_feasible_and_never_beat_second_order(seed, k, method):
    rng = np.random.default_rng(seed)
    path = JointSplinePath(rng.uniform(-1.5, 1.5, size=(rng.integers(2, 5), 3)))
    vmax, amax = rng.uniform(0.5, 2.0, 3), rng.uniform(1.0, 5.0, 3)
    grid, prof = jerk_limited(path, 300, vmax, amax, k * amax, method)
    assert prof.duration() >= grid.duration() * (1 - 1e-9)
    peaks = sampled_peaks(path, prof, 1e-3, vmax, amax, k * amax)
    assert max(peaks["velocity"], peaks["acceleration"]) <= 1.001, peaks
    # the stage holds the jerk rows at five points of each segment; between them its raw output may exceed by a
    # hair (1.03 % seen: seed 371, k = 10, reduced, the same before and after the LP solver changed), which the
    # planner's sample check then repairs (vsgate.plan hands out <= 1.001, below)
    assert peaks["jerk"] <= 1.02, peaks


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("k", [10.0, 50.0])
def test_within_tolerance_of_copp_topp3(k, method):
    copp = pytest.importorskip("copp_py")
    path = JointSplinePath([[0.0, 0.0, 0.0], [1.0, -0.5, 0.3], [0.2, 0.8, 0.3], [1.5, 0.0, -1.0]])
    vmax, amax = np.array([1.0, 1.5, 2.0]), np.array([3.0, 2.0, 4.0])
    N = 1000
    s = np.linspace(*path.path_interval, N + 1)
    robot = copp.Robot(3)  # point-mass dynamics (τ = q̈); only the kinematic limits are used
    robot.append_s(s)
    robot.set_q(path(s, 0), path(s, 1), path(s, 2), 0, dddq=path(s, 3))
    robot.add_velocity_limits(vmax, -vmax, start_idx_s=0)
    robot.add_acceleration_limits(amax, -amax, start_idx_s=0)
    robot.add_jerk_limits(k * amax, -k * amax, start_idx_s=0)
    a2 = copp.solver.topp2_ra.solve(copp.solver.topp2_ra.Problem(robot.constraints, idx_s_interval=(0, N),
                                                                  a_boundary=(0.0, 0.0)))
    p3 = copp.solver.topp3_lp.Problem(robot.constraints, a2, idx_s_start=0, a_boundary=(0.0, 0.0),
                                      b_boundary=(0.0, 0.0), num_stationary_max=1)
    t_copp, _ = copp.interpolation.s_to_t_topp3(s, copp.solver.topp3_lp.solve(p3))
    grid, prof = jerk_limited(path, N, vmax, amax, k * amax, method)
    assert grid.duration() * (1 - 1e-9) <= prof.duration() <= t_copp * 1.01


# ------------------------------------------------------------------ through vsgate.plan
@pytest.fixture(scope="module")
def jerk_profile(tmp_path_factory):
    data = yaml.safe_load((PROFILES_DIR / "ur10.yaml").read_text())
    data["urdf"] = str(PROFILES_DIR / "ur10.urdf")
    for j in data["joints"]:
        j["jerk"] = 10.0 * j["acceleration"]
    path = tmp_path_factory.mktemp("profiles") / "ur10-jerk.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_plan_with_jerk_limits_is_feasible_at_every_sample(jerk_profile):
    wp = [[0, -1.57, 1.57, 0, 1.57, 0], [1, -1, 1, 0.5, 1, 0.5]]
    req = {"profile": jerk_profile, "path": {"kind": "joint", "waypoints": wp}, "grid": 300, "servo_period": 0.001}
    p = vsgate.plan(req)
    # on the same (uniform) grid: without jerk limits the default spacing would grade it
    second = vsgate.plan({**req, "profile": "ur10", "method": {"spacing": "uniform"}})
    assert p.report["third_order"]["second_order_duration"] == pytest.approx(second.report["grid_duration"], rel=1e-9)
    assert p.duration >= second.duration
    assert p.report["peak"] <= 1.001 and max(p.report["peak_utilization"]["jerk"]) <= 1.001
    assert np.abs(p.samples.qdd[[0, -1]]).max() < 1e-9
    half = vsgate.plan({**req, "limits": {"jerk_scale": 0.5}})
    assert half.duration > p.duration
    assert second.report["third_order"] is None and "jerk" not in second.report["peak_utilization"]
