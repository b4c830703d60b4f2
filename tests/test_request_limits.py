"""Request limits are request errors, checked up front with the field and the limit named (issue 20 item 3):
the jerk stage's grid range, joint-limit excess, the shortest paths the planner builds (the validator and
the paths share ``vsgate.planner.geometry.shortest``), and a solver that gives no answer is not infeasibility."""
from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from scipy import sparse

import vsgate
from vsgate.errors import InfeasibleError, PathError, RequestError, SolverError, VsgateError
from vsgate.gateway.client import GATEWAY_EXIT_CODES
from vsgate.planner.third_order import jerk_lp
from vsgate.planner.geometry.cartesian import CirclePath, LinePath
from vsgate.planner.geometry.paths import JointSplinePath
from vsgate.planner.spec.request import MAX_JERK_GRID, MIN_JERK_GRID, parse_request
from vsgate.planner.spec.schema import request_schema
from vsgate.planner.geometry.shortest import MIN_BLEND, MIN_CARTESIAN_LENGTH, MIN_WAYPOINT_STEP
from vsgate.profile import PROFILES_DIR, load_profile

HOME = [0.0, -1.9, 1.9, -1.5708, -1.5708, 0.0]
WAYPOINTS = [[0.0, -1.6, 1.4, -1.4, -1.57, 0.0], [0.5, -1.3, 1.1, -1.2, -1.3, 0.4]]
TOOL = [0.9, 0.17, 0.35]  # a reachable tool point of the UR10 (m, base frame)


@pytest.fixture(scope="module")
def ur10():
    return load_profile("ur10")


@pytest.fixture(scope="module")
def jerk_profile(tmp_path_factory):
    """The UR10 with jerk limits (20 × its acceleration limits) as a profile file."""
    data = yaml.safe_load((PROFILES_DIR / "ur10.yaml").read_text())
    data["urdf"], data["name"] = str(PROFILES_DIR / "ur10.urdf"), "ur10-jerk-limits"
    for joint in data["joints"]:
        joint["jerk"] = 20.0 * float(joint["acceleration"])
    path = tmp_path_factory.mktemp("profiles") / "ur10-jerk.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def _joint(profile: str, grid: int) -> dict:
    return {"profile": profile, "grid": grid, "path": {"kind": "joint", "waypoints": WAYPOINTS}}


# ---------------------------------------------------------------- the jerk stage's grid range

def test_a_grid_too_small_for_the_jerk_stage_is_a_request_error_naming_the_limit(jerk_profile):
    with pytest.raises(RequestError) as err:
        vsgate.plan(_joint(jerk_profile, 2))
    assert str(err.value) == ("grid: 2 segments: plans on profile ur10-jerk-limits are jerk-limited (it has jerk "
                              "limits), which needs a grid of at least 3 segments; use \"grid\": 3 or more")
    assert err.value.exit_code == 2 and not isinstance(err.value, InfeasibleError)
    assert parse_request(_joint("ur10", 2), load_profile("ur10")).grid == 2  # second order: 2 is fine


def test_a_grid_beyond_what_the_jerk_stage_plans_in_60_s_is_refused_up_front(jerk_profile):
    assert MIN_JERK_GRID == 3 and MAX_JERK_GRID <= 100_000
    with pytest.raises(RequestError, match=rf"^grid: 100000 segments: .* the third-order stage plans at most "
                                           rf"{MAX_JERK_GRID} segments \(within 60 s\); use \"grid\": {MAX_JERK_GRID}"):
        vsgate.plan(_joint(jerk_profile, 100_000))
    profile = load_profile(jerk_profile)
    assert parse_request(_joint(jerk_profile, MAX_JERK_GRID), profile).grid == MAX_JERK_GRID
    assert parse_request(_joint("ur10", 100_000), load_profile("ur10")).grid == 100_000
    grid = request_schema()["properties"]["grid"]
    assert (grid["minimum"], grid["maximum"]) == (2, 100_000) and f"{MAX_JERK_GRID}" in grid["description"]


# ---------------------------------------------------------------- joint limits: the excess

def test_a_waypoint_one_ulp_outside_pi_prints_apart_from_the_limit_with_its_excess(ur10):
    lo = float(ur10.position_limits[2, 0])
    assert lo == -math.pi
    wp = [list(WAYPOINTS[0]), list(WAYPOINTS[1])]
    wp[0][2] = math.nextafter(lo, -4.0)
    with pytest.raises(RequestError) as err:
        parse_request({"profile": "ur10", "path": {"kind": "joint", "waypoints": wp}}, ur10)
    assert str(err.value) == ("path.waypoints[0][2]: -3.141592653589794 rad outside joint 3 (elbow_joint) limits "
                              "[-3.141592653589793, 3.141592653589793]: below the lower limit by 4.44e-16 rad")


def test_a_program_target_outside_its_limits_prints_the_excess(ur10):
    moves = [{"kind": "joint", "target": HOME[:2] + [4.0] + HOME[3:]}]
    with pytest.raises(RequestError) as err:
        parse_request({"profile": "ur10", "path": {"kind": "program", "start": HOME, "moves": moves}}, ur10)
    assert str(err.value) == ("path.moves[0].target[2]: 4 rad outside joint 3 (elbow_joint) limits "
                              "[-3.14159, 3.14159]: above the upper limit by 0.858 rad")


# ---------------------------------------------------------------- the shortest paths

@pytest.mark.parametrize("length", [1e-8, 0.5 * MIN_CARTESIAN_LENGTH, MIN_CARTESIAN_LENGTH, 2 * MIN_CARTESIAN_LENGTH])
def test_the_validator_refuses_exactly_the_lines_the_path_cannot_build(ur10, length):
    end = [TOOL[0], TOOL[1], TOOL[2] + length]
    request = {"profile": "ur10", "path": {"kind": "line", "start": TOOL, "end": end}}
    try:
        LinePath(ur10, TOOL, end)
        built = True
    except PathError as exc:
        assert "coincide" in str(exc)
        built = False
    if built:
        assert parse_request(request, ur10).path["end"] == end
    else:
        with pytest.raises(RequestError, match=rf"^path\.end: too close to path\.start: the line is {length:.3g} m "
                                               rf"long; the shortest line is 1e-06 m$"):
            parse_request(request, ur10)
    assert built == (math.dist(TOOL, end) >= MIN_CARTESIAN_LENGTH)


@pytest.mark.parametrize("radius, sweep, field", [(0.1, 1e-8, "sweep"), (0.1, 1e-5, None), (5e-7, 1.0, "radius"),
                                                  (0.1, 1e-10, "sweep")])
def test_the_validator_refuses_exactly_the_arcs_the_path_cannot_build(ur10, radius, sweep, field):
    centre = [TOOL[0] - radius, TOOL[1], TOOL[2]]
    request = {"profile": "ur10", "path": {"kind": "circle", "center": centre, "radius": radius, "sweep": sweep}}
    if field is None:
        CirclePath(ur10, centre, radius, sweep=sweep)
        assert parse_request(request, ur10).path["sweep"] == sweep
        return
    with pytest.raises(PathError, match=rf"^{field}: "):
        CirclePath(ur10, centre, radius, sweep=sweep)
    with pytest.raises(RequestError, match=rf"^path\.{field}: "):
        parse_request(request, ur10)


def test_joint_waypoints_are_duplicates_by_the_same_norm_in_the_validator_and_the_path(ur10):
    step = 0.8 * MIN_WAYPOINT_STEP  # on two joints: max |Δ| below the limit, the norm above it
    near = [WAYPOINTS[0], [WAYPOINTS[0][0] + step, WAYPOINTS[0][1] + step] + WAYPOINTS[0][2:]]
    JointSplinePath(near)
    assert len(parse_request({"profile": "ur10", "path": {"kind": "joint", "waypoints": near}}, ur10).path["waypoints"]) == 2
    same = [WAYPOINTS[0], [WAYPOINTS[0][0] + step] + WAYPOINTS[0][1:]]
    with pytest.raises(PathError, match=r"duplicates"):
        JointSplinePath(same)
    with pytest.raises(RequestError, match=r"^path\.waypoints\[1\]: duplicates waypoints\[0\] \(distance 8e-10 rad; "
                                           r"consecutive waypoints must be at least 1e-09 rad apart\)$"):
        parse_request({"profile": "ur10", "path": {"kind": "joint", "waypoints": same}}, ur10)


@pytest.mark.parametrize("blend", [1e-9, 1e-300, 0.5 * MIN_BLEND])
def test_a_blend_too_small_to_plan_is_refused_by_the_validator(ur10, blend):
    moves = [{"kind": "linear", "target": TOOL, "blend": blend}, {"kind": "linear", "target": [0.8, 0.17, 0.35]}]
    with pytest.raises(RequestError, match=r"^path\.moves\[0\]\.blend: must be 0 \(an exact stop\) or at least "
                                           r"1e-06 m \(a smaller blend passes the corner at almost no speed\)"):
        parse_request({"profile": "ur10", "path": {"kind": "program", "start": HOME, "moves": moves}}, ur10)


# ---------------------------------------------------------------- a solver without an answer

def test_a_solver_failure_has_its_own_code_and_exit_code_not_infeasibility():
    assert SolverError.code == "solver_failed" and SolverError.exit_code == 17
    assert not issubclass(SolverError, InfeasibleError) and issubclass(SolverError, VsgateError)
    assert GATEWAY_EXIT_CODES["solver_failed"] == 17


@pytest.mark.skipif(not jerk_lp._HAVE_HIGHS, reason="scipy's HiGHS bindings not usable")
def test_highs_stopped_before_an_optimum_is_a_solver_error():
    rng = np.random.default_rng(3)
    n, m = 30, 200
    A = sparse.random(m, n, density=0.2, random_state=rng, format="csr")
    A.data = rng.normal(size=A.nnz)
    b = 1.0 + 0.1 * np.abs(A).sum(axis=1).A1
    lp = jerk_lp.HighsLp(-rng.random(n), -5 * np.ones(n), 5 * np.ones(n), sparse.csr_matrix((0, n)), np.zeros(0), A, b)
    lp.highs.setOptionValue("simplex_iteration_limit", 1)  # HiGHS gives up: status "Iteration limit reached"
    with pytest.raises(SolverError, match=r"the LP solver HiGHS ended with status .*not a proof that no profile "
                                          r"exists") as err:
        lp.solve()
    assert not isinstance(err.value, InfeasibleError)
