"""``method.jerk`` in the request: the jerk stage's method chosen per request, through ``vsgate.plan``."""
from __future__ import annotations

import pytest
import yaml

import vsgate
from vsgate.errors import RequestError
from vsgate.planner.spec.request import parse_request
from vsgate.planner.spec.schema import request_schema
from vsgate.profile import PROFILES_DIR, load_profile

WAYPOINTS = [[0.0, -1.6, 1.4, -1.4, -1.57, 0.0], [0.5, -1.3, 1.1, -1.2, -1.3, 0.4]]


@pytest.fixture(scope="module")
def jerk_profile(tmp_path_factory):
    """The UR10 with a jerk limit of 20 × its acceleration limit on every joint, as a profile file."""
    data = yaml.safe_load((PROFILES_DIR / "ur10.yaml").read_text())
    data["urdf"] = str(PROFILES_DIR / "ur10.urdf")
    data["name"] = "ur10-jerk-method"
    for joint in data["joints"]:
        joint["jerk"] = 20.0 * float(joint["acceleration"])
    path = tmp_path_factory.mktemp("profiles") / "ur10-jerk.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def _request(profile: str, **method) -> dict:
    return {"profile": profile, "grid": 200, "path": {"kind": "joint", "waypoints": WAYPOINTS}, "method": method}


def test_the_request_chooses_the_jerk_stage_and_both_plans_hold_every_limit(jerk_profile):
    reduced = vsgate.plan(_request(jerk_profile, jerk="reduced"))
    lp = vsgate.plan(_request(jerk_profile, jerk="lp"))
    assert reduced.report["third_order"]["method"] == "reduced"
    assert lp.report["third_order"]["method"] == "lp"
    # "auto" spacing is uniform with jerk limits (the jerk stage grades its own sub-grid)
    assert reduced.report["method"]["spacing"] == lp.report["method"]["spacing"] == "uniform"
    for p in (reduced, lp):
        assert "jerk" in p.report["peak_utilization"]
        assert p.report["peak"] <= 1.001
        assert p.report["grid_duration"] >= p.report["third_order"]["second_order_duration"]
    # two methods, two solutions of the same problem: close, but not the same arithmetic
    assert lp.report["grid_duration"] == pytest.approx(reduced.report["grid_duration"], rel=0.02)
    assert lp.report["grid_duration"] != reduced.report["grid_duration"]


def test_an_unknown_jerk_method_is_refused_by_name():
    ur10 = load_profile("ur10")
    with pytest.raises(RequestError, match=r"method\.jerk: must be one of vs, reduced, lp, got 'socp'"):
        parse_request(_request("ur10", jerk="socp"), ur10)


def test_the_jerk_method_round_trips_and_is_in_the_schema():
    ur10 = load_profile("ur10")
    req = parse_request(_request("ur10", jerk="lp"), ur10)
    assert req.method.jerk == "lp" and req.to_dict()["method"]["jerk"] == "lp"
    assert parse_request(req.to_dict(), ur10).method.jerk == "lp"
    assert request_schema()["properties"]["method"]["properties"]["jerk"]["enum"] == ["vs", "reduced", "lp"]


def test_third_order_velocity_sinking_is_the_default_jerk_stage(jerk_profile):
    vs = vsgate.plan(_request(jerk_profile))
    assert parse_request(_request("ur10"), load_profile("ur10")).method.jerk == "vs"
    assert vs.report["third_order"]["method"] == "vs"
    assert vs.report["peak"] <= 1.001 and max(vs.report["peak_utilization"]["jerk"]) <= 1.001
    assert vs.report["grid_duration"] >= vs.report["third_order"]["second_order_duration"]
