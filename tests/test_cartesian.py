"""Cartesian line/circle paths: IK accuracy at arbitrary s, exact derivatives, toppra, and the error cases."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pinocchio as pin
import pytest

import vsgate
from vsgate.planner.geometry.cartesian import CirclePath, LinePath
from vsgate.errors import PathError
from vsgate.planner.geometry.ik import IKOptions, ToolKinematics

PAPER_LINE = ((1.4507, 0.2558, 0.4899), (-0.3334, -0.9160, -0.1551))
PAPER_CIRCLE = dict(center=(0.80, 0.10, 0.36), radius=0.08)
UR10_LINE = ((-0.6, -0.4, 0.3), (-0.6, 0.4, 0.5))


@pytest.fixture(scope="module")
def paper():
    return vsgate.load_profile("paper-arm")


@pytest.fixture(scope="module")
def paths(paper, ur10):
    return {
        "paper-line": LinePath(paper, *PAPER_LINE),
        "paper-circle": CirclePath(paper, **PAPER_CIRCLE),
        "ur10-line": LinePath(ur10, *UR10_LINE),
    }


PATH_NAMES = ["paper-line", "paper-circle", "ur10-line"]


def random_s(path, n=200, seed=1):
    """Uniform random s, none of them on an IK sample (so the interpolant is what is tested)."""
    ss = np.random.default_rng(seed).uniform(*path.path_interval, n)
    assert np.min(np.abs(ss[:, None] - path.samples_s[None, :])) > 1e-9
    return ss


@pytest.mark.parametrize("name", PATH_NAMES)
def test_forward_kinematics_matches_target_between_samples(paths, name):
    path = paths[name]
    kin = ToolKinematics(path.profile.model, path.profile.tool_frame)
    ss = np.concatenate([random_s(path), path.path_interval])
    qs = path(ss)
    pts, _, _ = path.points(ss)
    for s, q, p in zip(ss, qs, pts):
        pose = kin.pose(q)
        assert np.linalg.norm(pose.translation - p) < 1e-6, f"position error at s={s}"
        assert np.linalg.norm(pin.log3(pose.rotation.T @ path.rotation)) < 1e-6, f"orientation error at s={s}"


@pytest.mark.parametrize("name", PATH_NAMES)
def test_tool_velocity_is_the_path_tangent(paths, name):
    """J(q(s)) q'(s) = (p'(s), 0): the joint path moves the tool at unit speed along the curve, no rotation."""
    path = paths[name]
    kin = ToolKinematics(path.profile.model, path.profile.tool_frame)
    ss = random_s(path, 50, seed=2)
    _, tangents, _ = path.points(ss)
    for q, dq, t in zip(path(ss), path(ss, 1), tangents):
        twist = kin.jacobian(q) @ dq
        np.testing.assert_allclose(twist[:3], t, atol=1e-6)
        np.testing.assert_allclose(twist[3:], 0.0, atol=1e-6)


@pytest.mark.parametrize("name", PATH_NAMES)
def test_derivatives_match_finite_differences(paths, name):
    path = paths[name]
    s0, s1 = path.path_interval
    h = 1e-5
    ss = np.random.default_rng(3).uniform(s0 + 2 * h, s1 - 2 * h, 100)
    fd1 = (path(ss + h) - path(ss - h)) / (2 * h)
    fd2 = (path(ss + h, 1) - path(ss - h, 1)) / (2 * h)
    fd2_from_q = (path(ss + 1e-4) - 2 * path(ss) + path(ss - 1e-4)) / 1e-8
    d1, d2 = path(ss, 1), path(ss, 2)
    np.testing.assert_allclose(d1, fd1, atol=1e-6 * max(1.0, np.abs(d1).max()))
    np.testing.assert_allclose(d2, fd2, atol=1e-5 * max(1.0, np.abs(d2).max()))
    np.testing.assert_allclose(d2, fd2_from_q, atol=1e-3 * max(1.0, np.abs(d2).max()))


@pytest.mark.parametrize("name", PATH_NAMES)
def test_second_derivative_matches_exact_ik_rate(paths, name):
    """q'' at the samples comes from J q'' = x'' − J̇ q'; compare with finite differences of fresh IK solves."""
    path = paths[name]
    kin = ToolKinematics(path.profile.model, path.profile.tool_frame)
    k = len(path.samples_s) // 2
    s = path.samples_s[k]
    h = 1e-4

    def ik(sv):
        return kin.solve(path.target_pose(sv), path.samples_q[k]).q

    q_minus, q0, q_plus = ik(s - h), ik(s), ik(s + h)
    np.testing.assert_allclose(path.samples_q[k], q0, atol=1e-9)
    np.testing.assert_allclose(path.samples_dq[k], (q_plus - q_minus) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(path.samples_ddq[k], (q_plus - 2 * q0 + q_minus) / h ** 2, atol=1e-3)


def test_paper_paths_are_well_conditioned_and_inside_limits(paths):
    for name in ("paper-line", "paper-circle"):
        path = paths[name]
        lim = path.profile.position_limits
        q = path(np.linspace(*path.path_interval, 2001))
        assert np.all(q > lim[:, 0] + 0.2) and np.all(q < lim[:, 1] - 0.2), name
        assert path.min_singular_value > 0.3, name
        # joint 5 stays away from 0 (wrist singularity)
        assert np.min(np.abs(q[:, 4])) > 0.9, name


def test_path_geometry_and_interval(paths):
    line = paths["paper-line"]
    assert line.path_interval[0] == 0.0
    assert line.path_interval[1] == pytest.approx(np.linalg.norm(np.subtract(*PAPER_LINE)), abs=1e-12)
    p, _, _ = line.points(line.path_interval)
    np.testing.assert_allclose(p, PAPER_LINE, atol=1e-12)
    circle = paths["paper-circle"]
    assert circle.path_interval[1] == pytest.approx(2 * math.pi * 0.08, abs=1e-12)
    # basis: u = base x projected on the plane, v = n × u = base y; positive sweep is counter-clockwise about +z
    quarter = circle.path_interval[1] / 4
    p, dp, ddp = circle.points([0.0, quarter, circle.path_interval[1]])
    np.testing.assert_allclose(p[0], (0.88, 0.10, 0.36), atol=1e-12)
    np.testing.assert_allclose(p[1], (0.80, 0.18, 0.36), atol=1e-12)
    np.testing.assert_allclose(p[2], p[0], atol=1e-12)
    np.testing.assert_allclose(dp[0], (0, 1, 0), atol=1e-12)
    np.testing.assert_allclose(ddp[0], (-1 / 0.08, 0, 0), atol=1e-9)


def test_circle_basis_when_normal_is_along_x(paper):
    c = CirclePath(paper, center=(1.0, 0.1, 0.8), radius=0.05, normal=(1, 0, 0), sweep=-math.pi / 2)
    p, dp, _ = c.points([0.0, c.path_interval[1]])
    np.testing.assert_allclose(c.u, (0, 1, 0), atol=1e-12)  # base y projected
    np.testing.assert_allclose(c.v, (0, 0, 1), atol=1e-12)  # x × y
    np.testing.assert_allclose(p[0], (1.0, 0.15, 0.8), atol=1e-12)
    np.testing.assert_allclose(p[1], (1.0, 0.1, 0.75), atol=1e-12)  # clockwise quarter: -v
    np.testing.assert_allclose(dp[0], (0, 0, -1), atol=1e-12)


def test_scalar_and_vector_evaluation(paths):
    path = paths["paper-circle"]
    assert path(0.1).shape == (6,)
    assert path([0.1, 0.2], 2).shape == (2, 6)
    np.testing.assert_allclose(path(0.0), path.samples_q[0], atol=1e-12)
    np.testing.assert_allclose(path(path.path_interval[1]), path.samples_q[-1], atol=1e-12)
    with pytest.raises(PathError, match=r"s = 1\.0 m is outside the path interval"):
        path(1.0)
    with pytest.raises(PathError, match=r"s must be finite"):
        path([0.1, float("nan")])


@pytest.mark.parametrize("name", PATH_NAMES)
def test_toppra_computes_a_trajectory_within_velocity_limits(paths, name):
    import toppra
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    path = paths[name]
    prof = path.profile
    vlim = np.column_stack([-prof.velocity_limits, prof.velocity_limits])
    alim = np.column_stack([-prof.acceleration_limits, prof.acceleration_limits])
    instance = algo.TOPPRA([constraint.JointVelocityConstraint(vlim), constraint.JointAccelerationConstraint(alim)],
                           path, gridpoints=np.linspace(*path.path_interval, 201), parametrizer="ParametrizeConstAccel")
    traj = instance.compute_trajectory(0, 0)
    assert traj is not None
    duration = traj.path_interval[1]
    assert duration > 0
    ts = np.linspace(0, duration, 2000)
    qd = traj(ts, 1)
    assert np.all(np.abs(qd) <= prof.velocity_limits * (1 + 1e-3) + 1e-6)
    # the trajectory ends where the path ends
    np.testing.assert_allclose(traj(duration), path(path.path_interval[1]), atol=1e-6)
    # time-optimal: some joint rides its velocity or acceleration limit
    qdd = traj(ts, 2)
    assert max(np.max(np.abs(qd) / prof.velocity_limits), np.max(np.abs(qdd) / prof.acceleration_limits)) > 0.99


def test_unreachable_line_names_s_and_point(paper):
    with pytest.raises(PathError) as exc:
        LinePath(paper, (6.0, 0.0, 0.5), (6.0, 1.0, 0.5))
    msg = str(exc.value)
    assert "s = 0.0000 m" in msg and "(6.0000, 0.0000, 0.5000) m" in msg and "did not converge" in msg


def test_line_leaving_the_workspace_fails_at_the_boundary(paper):
    with pytest.raises(PathError) as exc:
        LinePath(paper, (1.0, 0.0, 0.5), (4.0, 0.0, 0.5))
    msg = str(exc.value)
    s = float(msg.split("s = ")[1].split(" m")[0])
    assert 0.5 < s < 1.2  # reach ends ~2 m from the base; s counts from x = 1.0
    assert "singular" in msg or "branch jump" in msg or "did not converge" in msg


def test_singular_pose_is_reported_with_s(paper):
    """Tool pointing straight down: the paper line drives the wrist through joint 5 ≈ 0 near s = 0.92 m."""
    down = (0.0, 1.0, 0.0, 0.0)
    with pytest.raises(PathError) as exc:
        LinePath(paper, *PAPER_LINE, orientation=down, seed=[0, 0.3, 0, 0, 1.27, 0])
    msg = str(exc.value)
    assert "singular pose" in msg
    s = float(msg.split("s = ")[1].split(" m")[0])
    assert 0.8 < s < 1.0


def test_joint_limit_is_reported_with_joint_and_s(paper):
    lim = paper.position_limits.copy()
    lim[2, 1] = 1.0  # joint_3 upper limit 1.0 rad; the paper line needs up to ~1.05 rad
    narrow = dataclasses.replace(paper, position_limits=lim)
    with pytest.raises(PathError) as exc:
        LinePath(narrow, *PAPER_LINE)
    msg = str(exc.value)
    assert "joint joint_3" in msg and "outside its limits" in msg and "s = " in msg


def _wrist_singular_line(paper, offset):
    """A 0.2 m line passing ``offset`` m beside a wrist singularity (joint 5 = 0), tool along the forearm."""
    kin = ToolKinematics(paper.model, paper.tool_frame)
    q_sing = np.array([0.0, 0.5, 0.5, 0.0, 0.0, 0.0])
    pose = kin.pose(q_sing)
    quat = pin.Quaternion(pose.rotation)
    side = np.cross(pose.rotation[:, 2], (0.0, 1.0, 0.0))
    p0 = pose.translation + offset * side / np.linalg.norm(side)
    return dict(start=p0 - (0, 0.1, 0), end=p0 + (0, 0.1, 0), orientation=(quat.x, quat.y, quat.z, quat.w),
                seed=q_sing + (0, 0, 0, 0.3, 0.1, 0))


def test_branch_jump_is_reported(paper):
    """With the singularity check off, passing 2 mm beside the wrist singularity flips joint 4 between samples."""
    with pytest.raises(PathError) as exc:
        LinePath(paper, **_wrist_singular_line(paper, 0.002), ik_options=IKOptions(min_singular_value=0.0))
    msg = str(exc.value)
    assert "branch jump: joint joint_4" in msg and "s = 0.1000 m" in msg


def test_near_wrist_singularity_is_reported_as_singular(paper):
    with pytest.raises(PathError, match=r"s = 0\.0000 m .*singular pose"):
        LinePath(paper, **_wrist_singular_line(paper, 0.002))


@pytest.mark.parametrize("kwargs, match", [
    (dict(start=(0, 0, float("nan")), end=(1, 0, 0)), r"start: must be finite"),
    (dict(start=(0, 0), end=(1, 0, 0)), r"start: must be 3 numbers"),
    (dict(start=(1, 0, 0.5), end=(1, 0, 0.5)), r"coincide"),
    (dict(start=(1, 0, 0.5), end=(1.1, 0, 0.5), orientation=(0, 0, 0, 2)), r"unit norm"),
    (dict(start=(1, 0, 0.5), end=(1.1, 0, 0.5), seed=(0, 0, 0)), r"seed: must be 6 numbers"),
])
def test_bad_line_arguments(paper, kwargs, match):
    with pytest.raises(PathError, match=match):
        LinePath(paper, **kwargs)


@pytest.mark.parametrize("kwargs, match", [
    (dict(radius=0.0), r"radius: must be ≥ 1e-06 m"),
    (dict(radius=0.05, normal=(0, 0, 0)), r"normal: must be a non-zero"),
    (dict(radius=0.05, sweep=0.0), r"sweep: must be non-zero"),
])
def test_bad_circle_arguments(paper, kwargs, match):
    with pytest.raises(PathError, match=match):
        CirclePath(paper, center=(0.8, 0.1, 0.36), **kwargs)
