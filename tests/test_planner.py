"""vsgate.plan end to end: request schema, samples, limits, TOPP-RA agreement, CLI."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import vsgate
from vsgate.errors import InfeasibleError, PathError, ProfileError, RequestError
from vsgate.planner.trajectory_io import read_samples

UR10_WP = [[0.0, -1.57, 1.57, 0.0, 1.57, 0.0], [1.0, -1.0, 1.0, 0.5, 1.0, 0.5], [2.0, -1.5, 0.5, -0.5, 1.5, 1.0]]
LINE = {"kind": "line", "start": [1.4507, 0.2558, 0.4899], "end": [-0.3334, -0.9160, -0.1551]}
CIRCLE = {"kind": "circle", "center": [0.80, 0.10, 0.36], "radius": 0.08}


def joint_request(**kw):
    return {"profile": "ur10", "path": {"kind": "joint", "waypoints": UR10_WP}, "grid": 300, **kw}


def toppra_duration(plan, N):
    """TOPP-RA's duration on the plan's own N-segment grid (graded or uniform: the same discretization)."""
    import toppra as ta
    import toppra.algorithm as algo
    import toppra.constraint as tc

    ta.setup_logging("WARNING")
    prof, path = plan.profile, plan.path
    scale = plan.request
    m = prof.model
    d = m.createData()
    vl = prof.velocity_limits * scale.velocity_scale
    al = prof.acceleration_limits * scale.acceleration_scale
    tl = prof.torque_limits * scale.torque_scale
    interp = tc.DiscretizationType.Interpolation
    cs = [tc.JointVelocityConstraint(np.vstack([-vl, vl]).T),
          tc.JointAccelerationConstraint(np.vstack([-al, al]).T, discretization_scheme=interp),
          tc.JointTorqueConstraint(lambda q, v, a: pin.rnea(m, d, q, v, a), np.vstack([-tl, tl]).T, np.zeros(6),
                                   discretization_scheme=interp)]
    grid = plan.grid.s if len(plan.grid.s) == N + 1 else np.linspace(*path.path_interval, N + 1)
    inst = algo.TOPPRA(cs, path, gridpoints=grid,
                       parametrizer="ParametrizeConstAccel")
    sdd, sd, _ = inst.compute_parameterization(0, 0)
    from vsgate.planner.vs.sinking import segment_durations

    return float(segment_durations(inst.gridpoints, sd ** 2).sum())


# ------------------------------------------------------------------ API and samples
def test_plan_samples_end_exactly_at_rest_on_the_last_waypoint():
    p = vsgate.plan(joint_request())
    smp = p.sample()
    assert smp.period == pytest.approx(0.004)
    np.testing.assert_allclose(np.diff(smp.t), 0.004, rtol=0, atol=1e-12)
    assert smp.t[-1] == pytest.approx(p.duration)
    np.testing.assert_allclose(smp.q[0], UR10_WP[0], atol=1e-12)
    np.testing.assert_allclose(smp.q[-1], UR10_WP[-1], atol=1e-12)
    assert np.all(smp.qd[0] == 0) and np.all(smp.qd[-1] == 0)
    # rounding to whole periods costs less than one period
    assert p.report["grid_duration"] <= p.duration < p.report["grid_duration"] + 0.004 + 1e-12
    assert set(p.report["compute_time"]) >= {"request", "path", "constraints", "vs", "to_grid_profile", "sampling", "total"}


def test_every_sample_is_within_every_limit():
    p = vsgate.plan({"profile": "paper-arm", "path": CIRCLE, "grid": 60})
    smp, prof = p.samples, p.profile
    assert np.all(np.abs(smp.qd) <= prof.velocity_limits * 1.001)
    assert np.all(np.abs(smp.qdd) <= prof.acceleration_limits * 1.001)
    tau = p.problem.torque.values(smp.q, smp.qd, smp.qdd)
    assert np.all(np.abs(tau) <= prof.torque_limits * 1.001)
    assert p.report["peak"] <= 1.001
    # and it is time-optimal: some limit is reached
    assert p.report["peak"] > 0.98


def test_resampling_at_another_period_is_checked():
    p = vsgate.plan(joint_request())
    smp = p.sample(0.001)
    assert len(smp) > len(p.samples)
    np.testing.assert_allclose(smp.q[-1], UR10_WP[-1], atol=1e-12)


def test_limit_scales_slow_the_motion():
    fast = vsgate.plan(joint_request())
    slow = vsgate.plan(joint_request(limits={"velocity_scale": 0.5, "acceleration_scale": 0.5}))
    assert slow.duration > 1.5 * fast.duration
    assert np.all(np.abs(slow.samples.qd) <= slow.profile.velocity_limits * 0.5 * 1.001)


def test_torque_limited_case_agrees_with_gravity():
    # very low torque scale: gravity alone exceeds the limit somewhere -> infeasible, naming s and joint
    with pytest.raises(InfeasibleError, match=r"s = .*joint \d"):
        vsgate.plan(joint_request(limits={"torque_scale": 0.05}))


def test_paper_variant_reproduces_the_circle_with_50_points():
    p = vsgate.plan({"profile": "paper-arm", "path": CIRCLE, "grid": 50, "method": {"variant": "paper"}})
    assert p.report["method"]["atc"] == "scan" and p.report["method"]["sinking"] == "step"
    assert p.report["iterations"] > 0
    assert p.report["peak"] <= 1.001
    exact = vsgate.plan({"profile": "paper-arm", "path": CIRCLE, "grid": 50})
    assert abs(p.duration / exact.duration - 1) < 0.1


def test_cartesian_line_on_paper_arm_matches_toppra():
    p = vsgate.plan({"profile": "paper-arm", "path": LINE, "grid": 500})
    t = toppra_duration(p, 500)
    assert abs(p.report["grid_duration"] / t - 1) < 0.005


# ------------------------------------------------------------------ property tests against TOPP-RA
@st.composite
def ur10_problem(draw):
    prof = vsgate.load_profile("ur10")
    n = draw(st.integers(2, 4))
    lo, hi = prof.position_limits[:, 0] * 0.5, prof.position_limits[:, 1] * 0.5
    wp = [[draw(st.floats(float(lo[j]), float(hi[j]))) for j in range(6)] for _ in range(n)]
    for k in range(1, n):
        if max(abs(a - b) for a, b in zip(wp[k], wp[k - 1])) < 0.05:
            wp[k][0] = wp[k - 1][0] + (0.1 if wp[k - 1][0] < 0 else -0.1)
    limits = {"velocity_scale": draw(st.floats(0.2, 1.0)), "acceleration_scale": draw(st.floats(0.2, 1.0)),
              "torque_scale": 1.0}
    return {"profile": "ur10", "path": {"kind": "joint", "waypoints": wp}, "grid": 200, "limits": limits}


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ur10_problem())
def test_random_paths_feasible_and_near_toppra(req):
    try:
        p = vsgate.plan(req)
    except PathError:
        return  # the spline between random waypoints left the position limits: refused, correctly
    assert p.report["peak"] <= 1.001
    smp = p.samples
    lim = p.profile.position_limits
    assert np.all((smp.q >= lim[:, 0]) & (smp.q <= lim[:, 1]))
    t = toppra_duration(p, req["grid"])
    assert abs(p.report["grid_duration"] / t - 1) < 0.005


# ------------------------------------------------------------------ request errors
@pytest.mark.parametrize("req,exc,match", [
    ("{not json", RequestError, "malformed JSON"),
    ('{"profile": "ur10", "path": {"kind": "joint", "waypoints": [[0,0,0,0,0,0],[1,0,0,0,0,Infinity]]}}',
     RequestError, "Infinity"),
    ({"path": {"kind": "joint", "waypoints": UR10_WP}}, RequestError, "profile"),
    ({"profile": "ur10"}, RequestError, r"^path: missing"),
    ({"profile": "ur10", "path": {"kind": "spiral"}}, RequestError, "path.kind"),
    ({"profile": "ur10", "path": {"kind": "joint", "waypoints": [UR10_WP[0]]}}, RequestError, "at least 2"),
    ({"profile": "ur10", "path": {"kind": "joint", "waypoints": [UR10_WP[0], [1, 2, 3]]}}, RequestError,
     r"path.waypoints\[1\]: must have 6"),
    ({"profile": "ur10", "path": {"kind": "joint", "waypoints": [UR10_WP[0], UR10_WP[0]]}}, RequestError,
     r"waypoints\[1\]: duplicates"),
    ({"profile": "ur10", "path": {"kind": "joint", "waypoints": [UR10_WP[0], [0, 0, 4.0, 0, 0, 0]]}}, RequestError,
     r"waypoints\[1\]\[2\].*joint 3"),
    ({"profile": "ur10", "path": {"kind": "joint", "waypoints": UR10_WP}, "grid": 1}, RequestError, "grid"),
    ({"profile": "ur10", "path": {"kind": "joint", "waypoints": UR10_WP}, "grid": 10.5}, RequestError, "grid"),
    ({"profile": "ur10", "path": {"kind": "joint", "waypoints": UR10_WP}, "limits": {"velocity_scale": 1.5}},
     RequestError, "limits.velocity_scale"),
    ({"profile": "ur10", "path": {"kind": "joint", "waypoints": UR10_WP}, "speed": 3}, RequestError, "speed"),
    ({"profile": "ur10", "path": {"kind": "joint", "waypoints": UR10_WP}, "method": {"atc": "guess"}},
     RequestError, "method.atc"),
    ({"profile": "ur10", "path": {"kind": "joint", "waypoints": UR10_WP}, "servo_period": 0}, RequestError,
     "servo_period"),
    ({"profile": "nope", "path": {"kind": "joint", "waypoints": UR10_WP}}, ProfileError, "unknown profile"),
    ({"profile": "paper-arm", "path": {"kind": "line", "start": [5, 0, 0], "end": [6, 0, 0]}}, PathError,
     r"s = 0\.0000"),
    ({"profile": "paper-arm", "path": {**CIRCLE, "radius": -1}}, RequestError, "path.radius"),
    ({"profile": "paper-arm", "path": {"kind": "line", "start": [1, 0, 0], "end": [1, 0, 0]}}, RequestError,
     "path.end"),
])
def test_bad_requests_name_what_is_wrong(req, exc, match):
    with pytest.raises(exc, match=match):
        vsgate.plan(req)


def test_waypoints_whose_spline_overshoots_the_limits_are_refused():
    # elbow close to its limit at the middle waypoint: the natural spline overshoots past π
    wp = [[0, 0, 0, 0, 0, 0], [0, 0, 3.1, 0, 0, 0], [0, 0, 3.0, 0, 0, 2.0]]
    with pytest.raises(PathError, match=r"joint 3 .* at s = "):
        vsgate.plan({"profile": "ur10", "path": {"kind": "joint", "waypoints": wp}})


# ------------------------------------------------------------------ CLI
def test_cli_plan_writes_csv_and_npz(tmp_path):
    req = tmp_path / "req.json"
    req.write_text(json.dumps(joint_request()))
    out = tmp_path / "traj"
    r = subprocess.run([sys.executable, "-m", "vsgate.cli", "plan", str(req), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("plan: ") and " s (" in r.stdout and "peak utilization" in r.stdout  # the text summary
    smp, profile = read_samples(tmp_path / "traj.npz")
    assert profile == "ur10"
    np.testing.assert_allclose(smp.q[-1], UR10_WP[-1], atol=1e-12)
    csv, _ = read_samples(tmp_path / "traj.csv")
    np.testing.assert_allclose(csv.q, smp.q, atol=1e-10)


@pytest.mark.parametrize("text,code", [("{", 2), ('{"profile": "x", "path": {"kind": "joint", "waypoints": '
                                                   '[[0,0,0,0,0,0],[1,0,0,0,0,0]]}}', 3)])
def test_cli_errors_are_one_line_without_traceback(tmp_path, text, code):
    req = tmp_path / "bad.json"
    req.write_text(text)
    r = subprocess.run([sys.executable, "-m", "vsgate.cli", "plan", str(req)], capture_output=True, text=True)
    assert r.returncode == code
    assert "Traceback" not in r.stderr
    assert r.stderr.startswith("vsgate plan: error:")


# ------------------------------------------------------------------ friction (toppra cannot express viscous)
def friction_profile(tmp_path, coulomb, viscous):
    import yaml

    src = vsgate.load_profile("ur10").source
    data = yaml.safe_load(src.read_text())
    data["urdf"] = str(src.parent / data["urdf"])
    data["name"] = "ur10-friction"
    for j in data["joints"][:3]:
        j["coulomb_friction"] = coulomb
        j["viscous_friction"] = viscous
        j["torque"] = j["torque"] * 0.5
    path = tmp_path / "ur10-friction.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_viscous_and_coulomb_friction_are_respected(tmp_path):
    prof = friction_profile(tmp_path, coulomb=15.0, viscous=60.0)
    req = {"profile": prof, "path": {"kind": "joint", "waypoints": UR10_WP}, "grid": 400}
    with_f = vsgate.plan(req)
    without = vsgate.plan({**req, "friction": False})
    smp = with_f.samples
    torque = with_f.problem.torque
    assert torque.has_viscous
    tau = torque.values(smp.q, smp.qd, smp.qdd)  # includes F_c sign(q̇) + F_v q̇
    assert np.all(np.abs(tau) <= with_f.profile.torque_limits * 1.001)
    assert max(with_f.report["peak_utilization"]["torque"][:3]) > 0.97  # a friction-loaded joint binds
    assert with_f.duration > without.duration
    # the frictionless plan would overload the joints once friction is counted
    smp0 = without.samples
    tau0 = torque.values(smp0.q, smp0.qd, smp0.qdd)
    assert np.max(np.abs(tau0) / with_f.profile.torque_limits) > 1.001


# ------------------------------------------------------------------ regressions from review
def test_a_profile_that_would_stop_mid_path_is_a_clear_error(tmp_path):
    # heavy viscous friction on a 3-segment grid with the paper's collocation: the sinking drives an
    # interior point to rest; that must be an error naming s, not a traceback or an endless trajectory
    import yaml

    src = vsgate.load_profile("ur10").source
    data = yaml.safe_load(src.read_text())
    data["urdf"] = str(src.parent / data["urdf"])
    for j in data["joints"]:
        j["viscous_friction"] = 250.0
    prof = tmp_path / "visc.yaml"
    prof.write_text(yaml.safe_dump(data))
    wp = [[0.7593023466698443, -2.771571125375618, 2.2583630660427296, -0.8306229953449933, -2.1161629496781837,
           0.790896478828252],
          [0.74439093604867, -2.8629655646595786, 2.3149911346743544, -2.568400632826343, -1.564072068892671,
           -0.12666589564869457],
          [-0.5934943277708704, -2.250114710848788, 2.5124306620540873, -1.9378958251910197, -2.2727228329328883,
           0.3970239806366216]]
    req = {"profile": str(prof), "path": {"kind": "joint", "waypoints": wp}, "grid": 3}
    assert vsgate.plan(req).report["peak"] <= 1.001  # the default method copes
    for method in ({"discretization": "collocation", "pmv": "paper"}, {"variant": "paper"}):
        with pytest.raises(InfeasibleError, match=r"comes to rest inside the path at s = .*more grid segments"):
            vsgate.plan({**req, "method": method})


def test_gravity_beyond_the_torque_limit_between_grid_points_is_named():
    req = {"profile": "ur10", "grid": 2, "limits": {"torque_scale": 0.303},
           "path": {"kind": "joint", "waypoints": [[0, -math.pi / 4, 0, 0, 0, 0], [0, 3 * math.pi / 4, 0, 0, 0, 0]]}}
    with pytest.raises(InfeasibleError, match=r"at rest already violates the torque limit of joint 2"):
        vsgate.plan(req)
