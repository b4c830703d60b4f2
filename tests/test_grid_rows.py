"""vsgate.planner.vs.grid_rows: rows at grid points and midpoints, torque midpoints only where they can bind."""
from __future__ import annotations

import numpy as np
import pytest

from vsgate.planner.constraint.constraints import JointTorqueConstraint, PathPoints, Rows
from vsgate.planner.vs.grid_rows import _state_bounds, grid_rows
from vsgate.planner.planning import build_constraints, build_path, cached_profile
from vsgate.planner.spec.request import parse_request

CASES = {
    "ur10 joint": {"profile": "ur10", "path": {"kind": "joint", "waypoints": [[0, -1.57, 1.57, 0, 1.57, 0],
                                                                             [1, -1, 1, 0.5, 1, 0.5]]}},
    "paper line": {"profile": "paper-arm", "path": {"kind": "line", "start": [1.4507, 0.2558, 0.4899],
                                                    "end": [-0.3334, -0.9160, -0.1551]}},
}


def problem(name, grid=200):
    req = parse_request(dict(CASES[name], grid=grid), cached_profile(CASES[name]["profile"]))
    profile = cached_profile(req.profile)
    return build_path(req, profile), build_constraints(req, profile)


def full_rows(path, constraints, s):
    return Rows.stack([c.rows(PathPoints.of(path, s)) for c in constraints])


@pytest.mark.parametrize("name", sorted(CASES))
def test_grid_point_rows_are_the_full_rows(name):
    path, constraints = problem(name)
    s, rows, mid = grid_rows(path, constraints, 200)
    ref = full_rows(path, constraints, s)
    for a, b in zip((rows.a, rows.b, rows.e, rows.lo, rows.hi), (ref.a, ref.b, ref.e, ref.lo, ref.hi)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    assert rows.limit == ref.limit and mid.limit == ref.limit and mid.a.shape == (200, len(ref.limit))


@pytest.mark.parametrize("name", sorted(CASES))
def test_left_out_midpoint_torque_rows_cannot_bind(name):
    path, constraints = problem(name)
    s, rows, mid = grid_rows(path, constraints, 200)
    ref = full_rows(path, constraints, 0.5 * (s[1:] + s[:-1]))
    torque = np.array([lim == "torque" for lim in ref.limit])
    computed = np.isfinite(mid.hi[:, torque])
    np.testing.assert_allclose(mid.hi[:, torque][computed], ref.hi[:, torque][computed], rtol=1e-12)
    # where left out: at the midpoint itself every admissible state keeps the row inside its bound
    kin = Rows(*(arr[:, ~torque] for arr in (ref.a, ref.b, ref.e, ref.lo, ref.hi)),
               tuple(lim for lim, t in zip(ref.limit, torque) if not t), tuple(j for j, t in zip(ref.joint, torque) if not t))
    x_max, u_max = _state_bounds(kin)
    a, b, e = ref.a[:, torque], ref.b[:, torque], ref.e[:, torque]
    reach = np.abs(a) * u_max[:, None] + np.abs(b) * x_max[:, None] + np.abs(e) * np.sqrt(x_max)[:, None]
    room = np.minimum(ref.hi[:, torque], -ref.lo[:, torque])
    assert np.all(reach[~computed] < room[~computed])


def test_torque_limited_paths_keep_their_midpoint_rows():
    path, constraints = problem("paper line")
    _, _, mid = grid_rows(path, constraints, 200)
    torque = np.array([lim == "torque" for lim in mid.limit])
    assert np.isfinite(mid.hi[:, torque]).any()  # the paper's line is torque-limited: rows are kept there
    assert any(isinstance(c, JointTorqueConstraint) for c in constraints)


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_planners_constraints_take_the_in_place_assembly_with_the_same_rows(name):
    from vsgate.planner.vs.grid_rows import grid_and_midpoints, rows_of

    path, constraints = problem(name)
    for grid, spacing in ((7, "uniform"), (200, "uniform"), (200, "graded")):
        fast = grid_rows(path, constraints, grid, spacing)
        ref = rows_of(path, constraints, *grid_and_midpoints(path, grid, spacing))
        np.testing.assert_array_equal(fast[0], ref[0])
        for got, want in zip(fast[1:], ref[1:]):
            for a, b in zip((got.a, got.b, got.e, got.lo, got.hi), (want.a, want.b, want.e, want.lo, want.hi)):
                np.testing.assert_array_equal(a, b)
            assert got.limit == want.limit and got.joint == want.joint


@pytest.mark.parametrize("name", sorted(CASES) + ["ur10 joint, one joint still"])
@pytest.mark.parametrize("spacing", ["uniform", "graded"])
def test_the_c_rows_are_the_python_rows_to_the_last_bit(name, spacing):
    """``rows_kernel.standard_rows`` (one C call) against ``_standard_rows`` (numpy), with friction, and a
    joint that does not move (q'_j = 0 everywhere: no velocity bound from it, its acceleration rows left out of
    may_bind's state bounds)."""
    from vsgate.planner.vs import grid_rows as gr
    from vsgate.planner.constraint import rows_kernel

    if name.endswith("still"):
        req = {"profile": "ur10", "path": {"kind": "joint", "waypoints": [[0, -1.57, 1.57, 0, 1.57, 0],
                                                                          [1, -1, 1, 0, 1, 0.5]]}}
        profile = cached_profile("ur10")
        parsed = parse_request(dict(req, grid=200), profile)
        path, constraints = build_path(parsed, profile), build_constraints(parsed, profile)
    else:
        path, constraints = problem(name)
    vel, acc, tor = constraints
    # Coulomb and viscous friction (the shipped profiles model none): their sign and ṡ terms in the torque rows
    constraints = [vel, acc, JointTorqueConstraint(None, tor.tau_max, 0.03 * tor.tau_max, 0.01 * tor.tau_max,
                                                   tor.dynamics)]
    kernel = rows_kernel.kernel_of(constraints[2])
    assert kernel is not None  # both shipped arms are chains the C sweep covers
    s, s2 = gr.grid_and_midpoints(path, 200, spacing)
    q, dq, ddq = path.derivatives(s2)  # what _standard_rows evaluates too
    fast = rows_kernel.standard_rows(kernel, *constraints, q, dq, ddq, gr.MARGIN)
    _, *ref = gr._standard_rows(path, *constraints, s, s2)
    for got, want in zip(fast, ref):
        for a, b in zip((got.a, got.b, got.e, got.lo, got.hi), (want.a, want.b, want.e, want.lo, want.hi)):
            np.testing.assert_array_equal(a, b)
        assert got.limit == want.limit and got.joint == want.joint
    torque = [lim == "torque" for lim in fast[1].limit]
    made = np.isfinite(fast[1].hi[:, torque]).all(axis=1)
    assert made.any() or name != "paper line"  # the paper's line binds on torque: midpoint rows are made there
    assert np.any(fast[0].e != 0) and np.any(fast[0].hi[:, torque] != -fast[0].lo[:, torque])  # friction is in
    if name.endswith("still"):
        assert np.all(fast[0].b[:, 3] == 0.0) and np.all(fast[0].a[:, 6 + 3] == 0.0)


def test_rows_from_the_c_call_carry_their_addresses_but_a_pickle_or_copy_does_not():
    """The C kernel reads the addresses ``rows_kernel`` stored on its rows; in another process (the re-timing
    process gets rows by pickle) or on a copy they must be looked up again, and the results are the same."""
    import copy
    import pickle

    from vsgate.planner.vs.kernel import CBackend, row_pointers

    path, constraints = problem("paper line", grid=60)
    _, rows, mid = grid_rows(path, constraints, 60)
    assert "c_addresses" in vars(rows) and "c_addresses" in vars(mid)
    assert row_pointers(rows)[1] == [rows.a.ctypes.data, rows.b.ctypes.data, rows.e.ctypes.data,
                                     rows.lo.ctypes.data, rows.hi.ctypes.data]
    for clone in (pickle.loads(pickle.dumps(rows)), copy.copy(rows), copy.deepcopy(rows)):
        assert "c_addresses" not in vars(clone)
        for got, want in zip(CBackend().avc_atc(clone), CBackend().avc_atc(rows)):
            np.testing.assert_array_equal(got, want)
