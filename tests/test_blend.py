"""Corner blends of robot programs: G2 at the joins, inside the radius, shorter cycles, room errors."""
from __future__ import annotations

import numpy as np
import pytest

import vsgate
from vsgate.errors import PathError
from vsgate.planner.geometry.blend import QuinticHermite, distance_cut

HOME = [0.0, -1.9, 1.9, -1.5708, -1.5708, 0.0]
A = [0.8, -1.6, 1.6, -1.5708, -1.5708, 0.4]
B = [1.2, -1.9, 1.9, -1.2, -1.5708, 0.8]


@pytest.fixture(scope="module")
def p0(kin):
    return kin.pose(np.array(HOME)).translation.copy()


def square(p0, blend):
    """Up 0.2 m, across 0.3 m, down 0.2 m: two right-angle corners, blended with ``blend`` (m)."""
    pts = [p0 + [0, 0, -0.2], p0 + [-0.3, 0, -0.2], p0 + [-0.3, 0, 0]]
    return {"profile": "ur10", "grid": 300, "path": {"kind": "program", "start": HOME, "moves": [
        {"kind": "linear", "target": pts[0].tolist(), "blend": blend},
        {"kind": "linear", "target": pts[1].tolist(), "blend": blend},
        {"kind": "linear", "target": pts[2].tolist()}]}}, [p0 + [0, 0, -0.2], p0 + [-0.3, 0, -0.2]]


def test_quintic_matches_value_and_derivatives_at_both_ends():
    y0, d0, a0 = np.array([0.0, 1.0]), np.array([1.0, 0.0]), np.array([0.0, 2.0])
    y1, d1, a1 = np.array([1.0, 2.0]), np.array([0.0, 1.0]), np.array([-3.0, 0.0])
    q = QuinticHermite(y0, d0, a0, y1, d1, a1, 1.7)
    for u, want in ((0.0, (y0, d0, a0)), (1.7, (y1, d1, a1))):
        for order, w in enumerate(want):
            np.testing.assert_allclose(q.eval([u], order)[0], w, atol=1e-12)


def test_distance_cut_finds_the_radius_nearest_the_corner():
    line = lambda ss: np.outer(ss, [1.0, 0.0])  # noqa: E731
    assert distance_cut(line, [0.0, 0.0], 0.0, 2.0, 0.5) == pytest.approx(0.5, abs=1e-12)
    assert distance_cut(line, [2.0, 0.0], 2.0, 0.0, 0.25) == pytest.approx(1.75, abs=1e-12)
    assert distance_cut(line, [0.0, 0.0], 0.0, 2.0, 3.0) is None


def _assert_c2_at_joins(path, tol=(1e-9, 1e-8, 1e-5)):
    joins = 0
    for a, b in zip(path.pieces[:-1], path.pieces[1:]):
        if any(abs(b.start - s) < 1e-12 for s in path.stops):
            continue
        for order, t in enumerate(tol):
            gap = np.abs(a.path(a.length, order) - b.path(0.0, order)).max()
            assert gap < t * max(1.0, np.abs(b.path(0.0, order)).max()), (a.kind, b.kind, order, gap)
        joins += 1
    return joins


def test_cartesian_blends_are_g2_inside_their_radius_and_keep_moving(kin, p0):
    req, corners = square(p0, 0.05)
    p = vsgate.plan(req)
    assert _assert_c2_at_joins(p.path) == 4  # move → blend → move → blend → move
    blends = p.report["program"]["blends"]
    assert [b["after_move"] for b in blends] == [0, 1] and not p.report["program"]["stops"]
    smp = p.sample()
    pts = np.array([kin.pose(q).translation for q in smp.q])
    for b, c in zip(blends, corners):
        inside = (smp.s >= b["s_start"]) & (smp.s <= b["s_end"])
        assert inside.sum() > 5
        d = np.linalg.norm(pts[inside] - c, axis=1)
        assert d.max() <= 0.05 + 1e-6 and d.min() > 0.005  # rounds the corner, never through it
        assert smp.sd[inside].min() > 0.1 * smp.sd.max()  # no stop at the corner
        assert b["t_end"] > b["t_start"]
        start, end = (kin.pose(p.path(np.array([s]))[0]).translation for s in (b["s_start"], b["s_end"]))
        assert np.linalg.norm(start - c) == pytest.approx(0.05, abs=1e-6)
        assert np.linalg.norm(end - c) == pytest.approx(0.05, abs=1e-6)
    assert p.report["peak"] <= 1.0 + 1e-6


def test_blending_shortens_the_cycle_against_exact_stops(p0):
    blended, _ = square(p0, 0.05)
    stopped, _ = square(p0, 0.0)
    tb, ts = vsgate.plan(blended).duration, vsgate.plan(stopped).duration
    assert tb < 0.9 * ts


def test_joint_blends_are_c2_inside_their_radius():
    req = {"profile": "ur10", "grid": 300, "path": {"kind": "program", "start": HOME, "moves": [
        {"kind": "joint", "target": A, "blend": 0.2}, {"kind": "joint", "target": B}]}}
    p = vsgate.plan(req)
    assert _assert_c2_at_joins(p.path) == 2
    b = p.report["program"]["blends"][0]
    ss = np.linspace(b["s_start"], b["s_end"], 50)
    assert np.linalg.norm(p.path(ss) - np.array(A), axis=1).max() <= 0.2 + 1e-9
    stopped = dict(req, path=dict(req["path"], moves=[{"kind": "joint", "target": A}, {"kind": "joint", "target": B}]))
    assert p.duration < vsgate.plan(stopped).duration


def test_a_corner_between_a_joint_and_a_cartesian_move_is_an_exact_stop(p0):
    req = {"profile": "ur10", "grid": 200, "path": {"kind": "program", "start": HOME, "moves": [
        {"kind": "linear", "target": (p0 + [0, 0, -0.1]).tolist(), "blend": 0.05},
        {"kind": "joint", "target": HOME}]}}
    p = vsgate.plan(req)
    assert p.report["program"]["blends"] == []
    assert [m["end"] for m in p.report["program"]["moves"]] == ["stop", "end"]
    i = int(np.searchsorted(p.grid.s, p.report["program"]["stops"][0]))
    assert p.grid.x[i] == 0.0


def test_a_blend_larger_than_the_room_names_the_move_and_the_largest_radius(p0):
    req, _ = square(p0, 0.05)
    req["path"]["moves"][0]["blend"] = 0.25  # move 0 is 0.2 m long
    with pytest.raises(PathError, match=r"path\.moves\[0\]\.blend: 0\.25 m is larger than the room on move 0; "
                                        r"the largest radius that fits is 0\.2 m"):
        vsgate.plan(req)
    req, _ = square(p0, 0.18)  # fits on move 0 and on move 1's start, but then not at move 1's end
    with pytest.raises(PathError, match=r"path\.moves\[1\]\.blend: 0\.18 m is larger than the room on move 1 after "
                                        r"the blend at its start; the largest radius that fits is 0\.12"):
        vsgate.plan(req)
    req, _ = square(p0, 0.05)
    req["path"]["moves"][1]["target"] = (p0 + [-0.03, 0, -0.2]).tolist()  # move 1 only 0.03 m long
    req["path"]["moves"][1]["blend"] = 0.0
    with pytest.raises(PathError, match=r"path\.moves\[0\]\.blend: 0\.05 m is larger than the room: move 1 never "
                                        r"gets that far from the corner; the largest radius that fits is 0\.03 m"):
        vsgate.plan(req)


def test_blends_that_meet_leave_nothing_of_the_move_between(p0):
    req, _ = square(p0, 0.15)  # move 1 is 0.3 m: both blends take 0.15 m of it
    p = vsgate.plan(req)
    assert [pc.kind for pc in p.path.pieces] == ["move", "blend", "blend", "move"]
    assert _assert_c2_at_joins(p.path) == 3


def test_a_blend_into_a_move_that_turns_the_tool_is_g2(kin, p0):
    """The slerp runs between the blend zones, so the tool does not turn inside a blend."""
    req, _ = square(p0, 0.05)
    req["path"]["moves"][1]["orientation"] = [1.0, 0.0, 0.0, 0.0]
    p = vsgate.plan(req)
    assert _assert_c2_at_joins(p.path) == 4
    for piece in p.path.pieces:
        if piece.kind == "blend":
            rots = [kin.pose(piece.path(np.array([s]))[0]).rotation for s in np.linspace(0, piece.length, 5)]
            assert max(np.abs(r - rots[0]).max() for r in rots) < 1e-6
    assert p.report["peak"] <= 1.0 + 1e-6
