"""Robot profiles: the shipped ur10 / paper-arm values, validation errors naming the key, drive mapping."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

import vsgate
from vsgate.errors import ProfileError
from vsgate.profile import PROFILES_DIR, DriveMapping, available_profiles, load_profile

INT32 = (-(2 ** 31), 2 ** 31 - 1)


@pytest.fixture(scope="module")
def paper():
    return vsgate.load_profile("paper-arm")


# ----------------------------------------------------------------------------- shipped profiles

def test_both_profiles_are_available():
    assert {"ur10", "paper-arm"} <= set(available_profiles())


@pytest.mark.parametrize("name", ["ur10", "paper-arm"])
def test_common_sections(name):
    p = load_profile(name)
    assert p.name == name and p.dof == 6
    assert p.servo_period == 0.004
    assert (p.bus.interface, p.bus.channel, p.bus.bitrate) == ("virtual", "vsgate", 1_000_000)
    model = p.model
    assert tuple(model.names[i] for i in range(1, model.njoints)) == p.joint_names
    assert model.existFrame("tool0") and p.tool_frame == "tool0"
    assert [d.node_id for d in p.drives] == [1, 2, 3, 4, 5, 6]
    assert np.all(p.position_limits[:, 0] <= p.home) and np.all(p.home <= p.position_limits[:, 1])
    assert abs(np.linalg.norm(p.tool_orientation) - 1) < 1e-12
    # every joint's full range fits 0x607A's int32
    for lim, drive in zip(p.position_limits, p.drives):
        counts = drive.to_counts(lim)
        assert INT32[0] <= counts.min() and counts.max() <= INT32[1]
    # YAML limits agree with the URDF's
    np.testing.assert_allclose(model.lowerPositionLimit, p.position_limits[:, 0], atol=1e-6)
    np.testing.assert_allclose(model.upperPositionLimit, p.position_limits[:, 1], atol=1e-6)
    np.testing.assert_allclose(model.velocityLimit, p.velocity_limits, atol=1e-4)
    np.testing.assert_allclose(model.effortLimit, p.torque_limits)


def test_ur10_values(ur10):
    assert ur10.joint_names == ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
                                "wrist_2_joint", "wrist_3_joint")
    deg = math.pi / 180
    np.testing.assert_allclose(ur10.velocity_limits, [120 * deg, 120 * deg] + [180 * deg] * 4, rtol=1e-12)
    np.testing.assert_allclose(ur10.torque_limits, [330, 330, 150, 56, 56, 56])
    np.testing.assert_allclose(ur10.acceleration_limits, [12, 8, 20, 25, 25, 25])
    np.testing.assert_allclose(ur10.position_limits[2], [-math.pi, math.pi])
    for j in (0, 1, 3, 4, 5):
        np.testing.assert_allclose(ur10.position_limits[j], [-2 * math.pi, 2 * math.pi])


def test_ur10_kinematics_match_ur_dh(ur10):
    """At q = 0 the UR DH chain puts the flange at (a2 + a3, -(d4 + d6), d1 - d5)."""
    model, data = ur10.model, ur10.model.createData()
    fid = model.getFrameId("tool0")
    pin.framesForwardKinematics(model, data, np.zeros(6))
    np.testing.assert_allclose(data.oMf[fid].translation,
                               (-0.612 - 0.5723, -(0.163941 + 0.0922), 0.1273 - 0.1157), atol=1e-9)
    # upright (q2 = q4 = -π/2): arm straight up, flange at height d1 - a2 - a3 + d5
    q = np.array([0, -math.pi / 2, 0, -math.pi / 2, 0, 0])
    pin.framesForwardKinematics(model, data, q)
    np.testing.assert_allclose(data.oMf[fid].translation, (0, -(0.163941 + 0.0922), 0.1273 + 0.612 + 0.5723 + 0.1157),
                               atol=1e-9)


def test_ur10_masses_are_urs(ur10):
    masses = [ur10.model.inertias[i].mass for i in range(1, 7)]
    np.testing.assert_allclose(masses, [7.1, 12.7, 4.27, 2.0, 2.0, 0.365])
    # centre of mass of the upper arm: UR gives (0.38, 0, 0.158) m in DH frame 2
    model, data = ur10.model, ur10.model.createData()
    q = np.array([0.3, -0.7, 0.4, 0.1, 0.2, 0.3])
    pin.forwardKinematics(model, data, q)
    com_world = data.oMi[2].act(model.inertias[2].lever)
    dh_frame2 = data.oMi[3]  # joint 3 frame = DH frame 2 rotated by q3 about its z
    dh_frame2 = dh_frame2 * pin.SE3(pin.utils.rotate("z", -q[2]), np.zeros(3))
    np.testing.assert_allclose(dh_frame2.actInv(com_world), (0.38, 0.0, 0.158), atol=1e-9)


def test_paper_arm_values(paper):
    assert paper.joint_names == tuple(f"joint_{i}" for i in range(1, 7))
    np.testing.assert_allclose(paper.acceleration_limits[:3], [36.7544, 27.4534, 32.3333])
    np.testing.assert_allclose(paper.acceleration_limits[3:], [45, 45, 60])
    np.testing.assert_allclose(paper.torque_limits, [400] * 6)
    deg = math.pi / 180
    np.testing.assert_allclose(paper.velocity_limits, np.array([175, 175, 175, 250, 250, 360]) * deg, rtol=1e-12)
    np.testing.assert_allclose(np.rad2deg(paper.position_limits),
                               [[-180, 180], [-90, 150], [-180, 75], [-400, 400], [-125, 120], [-400, 400]])


def test_paper_arm_kinematics_are_irb4600_60_205(paper):
    model, data = paper.model, paper.model.createData()
    pin.framesForwardKinematics(model, data, np.zeros(6))
    pose = data.oMf[model.getFrameId("tool0")]
    # flange at x = 0.175 + 0.96 + 0.135, z = 0.495 + 0.9 + 0.175; tool z points along base x
    np.testing.assert_allclose(pose.translation, (1.27, 0.0, 1.57), atol=1e-9)
    np.testing.assert_allclose(pose.rotation[:, 2], (1, 0, 0), atol=1e-9)


def test_paper_arm_gravity_leaves_torque_headroom(paper):
    """Estimated inertias: the static load of joint 2 stays well under 400 N·m even fully stretched forward."""
    model, data = paper.model, paper.model.createData()
    stretched = np.array([0, math.pi / 2, -math.pi / 2, 0, 0, 0])
    g = pin.computeGeneralizedGravity(model, data, stretched)
    assert 200 < abs(g[1]) < 0.85 * 400


# ----------------------------------------------------------------------------- invalid profiles

def _ur10_data() -> dict:
    data = yaml.safe_load((PROFILES_DIR / "ur10.yaml").read_text())
    data["urdf"] = str(PROFILES_DIR / "ur10.urdf")
    return data


def _write(tmp_path: Path, data: dict, name="bad.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def _del(key):
    def mutate(d):
        del d[key]
    return mutate


def _joint(i, key, value):
    def mutate(d):
        d["joints"][i][key] = value
    return mutate


def _drive(i, key, value):
    def mutate(d):
        d["joints"][i]["drive"][key] = value
    return mutate


def _set(key, value):
    def mutate(d):
        d[key] = value
    return mutate


def _del_joint_key(i, key):
    def mutate(d):
        del d["joints"][i][key]
    return mutate


BAD_CASES = {
    "missing servo_period": (_del("servo_period"), "bad.yaml: servo_period: missing"),
    "missing joint torque": (_del_joint_key(2, "torque"), "joints[2].torque: missing"),
    "negative velocity": (_joint(1, "velocity", -2.0), "joints[1].velocity: must be > 0"),
    "zero acceleration": (_joint(0, "acceleration", 0), "joints[0].acceleration: must be > 0"),
    "NaN torque": (_joint(0, "torque", float("nan")), "joints[0].torque: must be a finite number"),
    "duplicate node id": (_drive(3, "node_id", 2), "joints[3].drive.node_id: node id 2 used twice"),
    "gateway node id": (_drive(5, "node_id", 127), "joints[5].drive.node_id: node id 127 is reserved for the gateway"),
    "node id 0": (_drive(0, "node_id", 0), "joints[0].drive.node_id: must be in [1, 127]"),
    "bad direction": (_drive(0, "direction", 2), "joints[0].drive.direction: must be 1 or -1"),
    "int32 overflow": (_drive(1, "counts_per_rev", 2 ** 25), "joints[1].drive: position range"),
    "bad urdf path": (_set("urdf", "does-not-exist.urdf"), "urdf: file not found"),
    "joint name mismatch": (_joint(4, "name", "wrist_two_joint"), "do not match the URDF"),
    "home outside limits": (_set("home", [0, -1.9, 3.5, -1.57, -1.57, 0]), "home[2]: 3.5 outside joint elbow_joint"),
    "home wrong length": (_set("home", [0, 0, 0]), "home: must be a list of 6 numbers"),
    "unknown key": (_set("payload", 10), "payload: unknown key"),
    "non-unit quaternion": (_set("tool_orientation", [0, 0, 0, 2]), "tool_orientation: quaternion must have unit norm"),
    "limits wider than URDF": (_joint(2, "position", [-4.0, 4.0]), "joints[2].position: [-4.0, 4.0] rad exceeds the URDF"),
    "inverted limits": (_joint(0, "position", [1.0, -1.0]), "joints[0].position: lower 1.0 must be < upper -1.0"),
    "bad tool frame": (_set("tool_frame", "flange"), "tool_frame: frame 'flange' not in ur10.urdf"),
    "negative jerk": (_joint(3, "jerk", -5.0), "joints[3].jerk: must be > 0"),
    "infinite jerk": (_joint(3, "jerk", float("inf")), "joints[3].jerk: must be a finite number"),
    "heartbeat timeout": (lambda d: d["streaming"].update(heartbeat_timeout=0.05),
                          "streaming.heartbeat_timeout: must exceed streaming.heartbeat_period"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_invalid_profile_names_the_key(tmp_path, case):
    mutate, expected = BAD_CASES[case]
    data = _ur10_data()
    mutate(data)
    with pytest.raises(ProfileError) as exc:
        load_profile(_write(tmp_path, data))
    assert expected in str(exc.value)


def test_valid_copy_loads(tmp_path):
    """The mutations above are the only thing wrong: the unmodified copy loads."""
    p = load_profile(_write(tmp_path, _ur10_data(), "ok.yaml"))
    assert p.name == "ur10" and p.dof == 6


def test_jerk_limits_are_optional_per_joint(tmp_path):
    assert load_profile(_write(tmp_path, _ur10_data(), "ok.yaml")).jerk_limits is None  # as shipped: second order
    data = _ur10_data()
    data["joints"][1]["jerk"] = 40.0
    p = load_profile(_write(tmp_path, data, "jerk.yaml"))
    assert p.jerk_limits[1] == 40.0 and np.isinf(np.delete(p.jerk_limits, 1)).all()


def test_invalid_urdf_is_a_profile_error(tmp_path):
    (tmp_path / "broken.urdf").write_text("<robot name='x'><link name='a'></robot>")
    data = _ur10_data()
    data["urdf"] = "broken.urdf"
    with pytest.raises(ProfileError, match=r"urdf: broken.urdf is not a valid URDF"):
        load_profile(_write(tmp_path, data))


def test_unknown_profile_lists_available():
    with pytest.raises(ProfileError, match=r"unknown profile 'nope'; available: .*paper-arm.*ur10"):
        load_profile("nope")


def test_not_yaml(tmp_path):
    path = tmp_path / "x.yaml"
    path.write_text("joints: [unclosed")
    with pytest.raises(ProfileError, match=r"x.yaml: not valid YAML"):
        load_profile(path)


# ----------------------------------------------------------------------------- drive mapping

def test_drive_mapping_known_values():
    d = DriveMapping(node_id=1, counts_per_rev=131072, gear_ratio=100.0, direction=1, zero_offset=500)
    assert int(d.to_counts(2 * math.pi)) == 13_107_200 + 500
    assert int(d.to_counts(0.0)) == 500
    assert float(d.to_rad(500)) == 0.0
    flipped = DriveMapping(node_id=1, counts_per_rev=131072, gear_ratio=100.0, direction=-1, zero_offset=500)
    assert int(flipped.to_counts(2 * math.pi)) == -13_107_200 + 500
    assert float(flipped.to_rad(-13_107_200 + 500)) == pytest.approx(2 * math.pi, abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(q=st.floats(-7.0, 7.0), cpr=st.sampled_from([2 ** 17, 2 ** 19]), gear=st.floats(50.0, 160.0),
       direction=st.sampled_from([1, -1]), offset=st.integers(-10 ** 6, 10 ** 6))
def test_drive_mapping_round_trip(q, cpr, gear, direction, offset):
    d = DriveMapping(node_id=3, counts_per_rev=cpr, gear_ratio=gear, direction=direction, zero_offset=offset)
    counts = d.to_counts(q)
    assert counts.dtype == np.int64
    # rounding to the nearest count: back within half a count
    assert abs(float(d.to_rad(counts)) - q) <= 0.5 / abs(d.counts_per_rad) + 1e-15
    # direction: a positive joint step moves the counts in `direction`
    step = 1e-3
    assert np.sign(int(d.to_counts(q + step)) - int(counts)) == direction


@pytest.mark.parametrize("name", ["ur10", "paper-arm"])
def test_profile_drive_round_trip_over_the_range(name):
    p = load_profile(name)
    for lim, d in zip(p.position_limits, p.drives):
        q = np.linspace(lim[0], lim[1], 101)
        np.testing.assert_allclose(d.to_rad(d.to_counts(q)), q, atol=0.5 / abs(d.counts_per_rad) + 1e-12)
