"""Robot programs (path kind "program"): validation, exact stops, per-move limits, Cartesian moves, report."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import vsgate
from vsgate.errors import PathError, RequestError
from vsgate.planner.geometry.cartesian import quaternion_to_rotation
from vsgate.planner.geometry.ik import ToolKinematics
from vsgate.planner.spec.request import parse_request

ROOT = Path(__file__).resolve().parent.parent
HOME = [0.0, -1.9, 1.9, -1.5708, -1.5708, 0.0]
A = [0.5, -1.5, 1.5, -1.5708, -1.5708, 0.0]
B = [1.0, -1.9, 1.9, -1.5708, -1.5708, 0.3]


def program(moves, grid=200, **kw):
    return {"profile": "ur10", "grid": grid, "path": {"kind": "program", "start": HOME, "moves": moves}, **kw}


@pytest.fixture(scope="module")
def home_point(kin):
    return kin.pose(np.array(HOME)).translation.copy()


# ------------------------------------------------------------------ validation
BAD = [
    ({"kind": "spline", "target": A}, r"path\.moves\[1\]\.kind: must be one of joint, linear, circular"),
    ({"kind": "joint"}, r"path\.moves\[1\]\.target: missing"),
    ({"kind": "joint", "target": A, "waypoints": [B]}, r"path\.moves\[1\]\.target: missing.*not both"),
    ({"kind": "linear"}, r"path\.moves\[1\]\.target: missing"),
    ({"kind": "linear", "target": [0.1, float("nan"), 0.2]}, r"path\.moves\[1\]\.target\[1\]: must be finite"),
    ({"kind": "joint", "target": [0, 0, 9.0, 0, 0, 0]}, r"path\.moves\[1\]\.target\[2\]: 9 rad outside joint 3"),
    ({"kind": "joint", "waypoints": [A, [0, 0, 0, 0, 0, 7.0]]},
     r"path\.moves\[1\]\.waypoints\[1\]\[5\]: 7 rad outside joint 6"),
    ({"kind": "joint", "target": B, "blend": -0.1}, r"path\.moves\[1\]\.blend: must be 0 \(an exact stop\) or at least 1e-06 rad"),
    ({"kind": "joint", "target": B, "speed": 1}, r"path\.moves\[1\]\.speed: unknown field"),
    ({"kind": "joint", "target": B, "limits": {"velocity_scale": 1.5}},
     r"path\.moves\[1\]\.limits\.velocity_scale: must be in \(0, 1\]"),
    ({"kind": "circular", "via": [0, 0, 0]}, r"path\.moves\[1\]\.end: missing"),
    ({"kind": "circular", "center": [0, 0, 0]}, r"path\.moves\[1\]\.sweep: missing"),
    ({"kind": "circular", "via": [0, 0, 0], "end": [1, 0, 0], "sweep": 1.0}, r"path\.moves\[1\]\.sweep: not with"),
    ({"kind": "linear", "target": [0, 0, 0], "orientation": [0, 0, 0, 2]}, r"path\.moves\[1\]\.orientation: .*unit"),
    ("joint", r"path\.moves\[1\]: must be an object"),
]


@pytest.mark.parametrize("move, match", BAD)
def test_malformed_moves_name_the_move_and_the_field(ur10, move, match):
    req = program([{"kind": "joint", "target": A, "blend": 0.1}, move])
    with pytest.raises(RequestError, match=match):
        parse_request(req, ur10)
    with pytest.raises(RequestError, match=match):
        vsgate.plan(req)


@pytest.mark.parametrize("path, match", [
    ({"kind": "program", "moves": [{"kind": "joint", "target": A}]}, r"path\.start: missing"),
    ({"kind": "program", "start": HOME, "moves": []}, r"path\.moves: must be a non-empty list"),
    ({"kind": "program", "start": HOME, "moves": [{"kind": "joint", "target": A, "blend": 0.1}]},
     r"path\.moves\[0\]\.blend: the last move ends the program at rest"),
    ({"kind": "program", "start": HOME[:5], "moves": [{"kind": "joint", "target": A}]},
     r"path\.start: must have 6 numbers"),
    ({"kind": "program", "start": HOME, "moves": [{"kind": "joint", "target": A}], "grid": 3},
     r"path\.grid: unknown field"),
])
def test_malformed_programs(ur10, path, match):
    with pytest.raises(RequestError, match=match):
        parse_request({"profile": "ur10", "path": path}, ur10)


def test_nan_in_json_text_is_refused():
    text = json.dumps(program([{"kind": "joint", "target": A}])).replace("0.5", "NaN", 1)
    with pytest.raises(RequestError, match="NaN is not a number JSON allows"):
        vsgate.plan(text)


@pytest.mark.parametrize("moves, match", [
    ([{"kind": "joint", "target": HOME}], r"path\.moves\[0\]\.target: a zero-length move"),
    ([{"kind": "joint", "target": A}, {"kind": "joint", "waypoints": [B, B]}],
     r"path\.moves\[1\]\.waypoints\[1\]: a zero-length move"),
    ([{"kind": "linear", "target": "HOME_POINT"}], r"path\.moves\[0\]\.target: a zero-length move"),
    ([{"kind": "linear", "target": [-2.0, -0.16, 0.61]}], r"path\.moves\[0\] \(linear\): .*IK did not converge"),
    ([{"kind": "circular", "via": "HOME_POINT+x", "end": "HOME_POINT+2x"}],
     r"path\.moves\[0\]\.via: start, via and end are collinear"),
    ([{"kind": "circular", "center": [0.0, 0.0, 0.0], "sweep": 1.0}], r"path\.moves\[0\]\.center: .* off the arc's plane"),
    ([{"kind": "joint", "target": A, "blend": 2.0}, {"kind": "joint", "target": B}],
     r"path\.moves\[0\]\.blend: 2 rad is larger than the room on move 0; the largest radius that fits is 0\.75"),
])
def test_bad_geometry_names_the_move_and_plans_nothing(home_point, moves, match):
    subst = {"HOME_POINT": home_point.tolist(), "HOME_POINT+x": (home_point + [-0.1, 0, 0]).tolist(),
             "HOME_POINT+2x": (home_point + [-0.2, 0, 0]).tolist()}
    moves = [{k: subst.get(v, v) if isinstance(v, str) else v for k, v in m.items()} for m in moves]
    with pytest.raises(PathError, match=match):
        vsgate.plan(program(moves))


def test_programs_refuse_jerk_limited_profiles(ur10):
    from vsgate.planner.programs.program_problem import program_problem

    import dataclasses

    prof = dataclasses.replace(ur10, jerk_limits=np.full(6, 100.0))
    req = parse_request(program([{"kind": "joint", "target": A}]), ur10)
    with pytest.raises(RequestError, match="path.kind: programs are planned second order"):
        program_problem(req, prof)


# ------------------------------------------------------------------ joint moves and exact stops
def test_joint_program_stops_exactly_between_moves_and_matches_the_moves_planned_alone():
    p = vsgate.plan(program([{"kind": "joint", "target": A}, {"kind": "joint", "target": B}], grid=400))
    stop = p.report["program"]["stops"][0]
    i = int(np.searchsorted(p.grid.s, stop))
    assert p.grid.s[i] == pytest.approx(stop, abs=1e-12)
    assert p.grid.x[i] == 0.0 and p.grid.x[i - 1] > 0 and p.grid.x[i + 1] > 0
    alone = [vsgate.plan({"profile": "ur10", "grid": 400, "path": {"kind": "joint", "waypoints": w}})
             for w in ([HOME, A], [A, B])]
    assert p.report["grid_duration"] == pytest.approx(sum(a.report["grid_duration"] for a in alone), rel=1e-6)
    moves = p.report["program"]["moves"]
    assert [m["end"] for m in moves] == ["stop", "end"]
    assert sum(m["duration"] for m in moves) == pytest.approx(p.duration, abs=1e-9)
    smp = p.sample()
    np.testing.assert_allclose(smp.q[-1], B, atol=1e-9)
    k = int(np.argmin(np.abs(smp.t - moves[0]["t_end"])))
    np.testing.assert_allclose(smp.q[k], A, atol=2e-3)  # within one servo period of the stop
    assert p.report["peak"] <= 1.0 + 1e-6


def test_per_move_limits_apply_on_their_own_move():
    fast = vsgate.plan(program([{"kind": "joint", "target": A}, {"kind": "joint", "target": B}]))
    slow = vsgate.plan(program([{"kind": "joint", "target": A},
                                {"kind": "joint", "target": B, "limits": {"velocity_scale": 0.3}}]))
    f, s = fast.report["program"]["moves"], slow.report["program"]["moves"]
    assert s[0]["duration"] == pytest.approx(f[0]["duration"], abs=0.0041)
    assert s[1]["duration"] > 1.5 * f[1]["duration"]
    smp = slow.sample()
    on_second = smp.s > slow.report["program"]["stops"][0]
    vel = np.abs(smp.qd[on_second]) / slow.profile.velocity_limits
    assert vel.max() <= 0.3 * (1 + 1e-6)
    assert vel.max() > 0.29  # the scaled limit binds
    assert slow.report["peak"] <= 1.0 + 1e-6  # utilization is of the move's own scaled limits


def test_request_level_limits_are_the_default_of_every_move():
    req = program([{"kind": "joint", "target": A}, {"kind": "joint", "target": B, "limits": {"velocity_scale": 0.8}}],
                  limits={"velocity_scale": 0.5})
    moves = parse_request(req).path["moves"]
    assert moves[0]["limits"]["velocity_scale"] == 0.5 and moves[1]["limits"]["velocity_scale"] == 0.8
    assert moves[1]["limits"]["acceleration_scale"] == 1.0


# ------------------------------------------------------------------ Cartesian moves
def test_linear_move_with_orientation_slerps_to_it(kin, home_point):
    target = (home_point + [-0.2, 0.1, -0.1]).tolist()
    quat = [1.0, 0.0, 0.0, 0.0]
    p = vsgate.plan(program([{"kind": "linear", "target": target, "orientation": quat}]))
    smp = p.sample()
    end = kin.pose(smp.q[-1])
    np.testing.assert_allclose(end.translation, target, atol=1e-7)
    assert np.linalg.norm(pin.log3(end.rotation.T @ quaternion_to_rotation(quat))) < 1e-6
    r0 = kin.pose(np.array(HOME)).rotation
    angles = [np.linalg.norm(pin.log3(r0.T @ kin.pose(q).rotation)) for q in smp.q[::10]]
    assert np.all(np.diff(angles) >= -1e-6)  # turns monotonically from start to end orientation
    # and the tool point stays on the line while it turns
    d = (np.array(target) - home_point) / np.linalg.norm(np.array(target) - home_point)
    for q in smp.q[::25]:
        rel = kin.pose(q).translation - home_point
        assert np.linalg.norm(rel - (rel @ d) * d) < 1e-6


def test_circular_move_passes_through_its_via_point(kin, home_point):
    via = (home_point + [-0.15, 0.15, 0.0]).tolist()
    end = (home_point + [0.0, 0.3, 0.0]).tolist()
    p = vsgate.plan(program([{"kind": "circular", "via": via, "end": end}]))
    pts = np.array([kin.pose(q).translation for q in p.sample().q])
    assert np.linalg.norm(pts - via, axis=1).min() < 0.004  # within one period's travel of the via point
    np.testing.assert_allclose(pts[-1], end, atol=1e-7)
    centre = home_point + [0.0, 0.15, 0.0]
    np.testing.assert_allclose(np.linalg.norm(pts - centre, axis=1), 0.15, atol=1e-6)


def test_circular_centre_form_starts_where_the_previous_move_ends(kin, home_point):
    centre = (home_point + [0.0, 0.1, 0.0]).tolist()
    p = vsgate.plan(program([{"kind": "circular", "center": centre, "sweep": math.pi / 2},
                             {"kind": "joint", "target": HOME}]))
    smp = p.sample()
    pts = np.array([kin.pose(q).translation for q in smp.q])
    on_arc = smp.s <= p.report["program"]["stops"][0]
    np.testing.assert_allclose(np.linalg.norm(pts[on_arc] - centre, axis=1), 0.1, atol=1e-6)
    np.testing.assert_allclose(smp.q[-1], HOME, atol=1e-9)
    assert [m["kind"] for m in p.report["program"]["moves"]] == ["circular", "joint"]


# ------------------------------------------------------------------ CLI and examples
@pytest.mark.parametrize("name", ["ur10-pick-place.json", "ur10-program-joint.json"])
def test_example_programs_plan_from_the_cli(name):
    proc = subprocess.run([sys.executable, "-m", "vsgate.cli", "plan", str(ROOT / "examples" / name), "--json"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["path_kind"] == "program"
    assert report["peak"] <= 1.0 + 1e-6
    assert len(report["program"]["moves"]) == len(json.loads((ROOT / "examples" / name).read_text())["path"]["moves"])


def test_cli_names_the_move_on_bad_input(tmp_path):
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(program([{"kind": "joint", "target": A}, {"kind": "hop"}])))
    proc = subprocess.run([sys.executable, "-m", "vsgate.cli", "plan", str(f)], capture_output=True, text=True,
                          timeout=60, cwd=ROOT)
    assert proc.returncode == 2
    assert "path.moves[1].kind: must be one of" in proc.stderr and "Traceback" not in proc.stderr


def test_the_gateway_plan_path_takes_programs_unchanged():
    """The gateway's planner workers call ``planner_pool.plan_request``: a program goes through as it is."""
    from vsgate.gateway.planning.planner_pool import plan_request

    res = plan_request(program([{"kind": "joint", "target": A, "blend": 0.1}, {"kind": "joint", "target": B}]))
    assert res.report["path_kind"] == "program" and len(res.report["program"]["blends"]) == 1
    json.dumps(res.report)  # the reply carries the report as JSON
    np.testing.assert_allclose(res.samples.q[-1], B, atol=1e-9)


def test_exact_stops_make_the_program_the_moves_end_to_end(home_point):
    """At a stop the arriving and the leaving segment each see their own move's limits (the stop row):
    with every corner a stop, each move takes exactly as long as planned alone from its start."""
    moves = [{"kind": "linear", "target": (home_point + [-0.15, 0.0, 0.0]).tolist()},
             {"kind": "joint", "target": A},
             {"kind": "linear", "target": "next", "limits": {"acceleration_scale": 0.5}},
             {"kind": "joint", "target": HOME}]
    p0 = vsgate.plan(program(moves[:2], grid=50))
    a_point = ToolKinematics(p0.profile.model, p0.profile.tool_frame).pose(np.array(A)).translation
    moves[2]["target"] = (a_point + [0.0, 0.0, -0.1]).tolist()
    p = vsgate.plan(program(moves, grid=50))
    from vsgate.planner.trajectory import TimedProfile

    timed = TimedProfile(p.grid.s, p.grid.x)
    spans = p.report["program"]["moves"]
    for k, (m, span) in enumerate(zip(moves, spans)):
        start = p.path(np.array([span["s_start"]]))[0].tolist()
        alone = vsgate.plan({"profile": "ur10", "grid": 50,
                             "path": {"kind": "program", "start": start, "moves": [m]}})
        t = np.interp([span["s_start"], span["s_end"]], timed.s, timed.t)
        assert t[1] - t[0] == pytest.approx(alone.report["grid_duration"], rel=1e-9), k
    assert p.report["repair_rounds"] == 0
