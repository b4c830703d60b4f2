"""vsgate.planner.third_order.jerk_lp: the warm-started HiGHS model against linprog on the same LPs."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import sparse

from vsgate.errors import InfeasibleError
from vsgate.planner.third_order import jerk_lp
from vsgate.planner.third_order.jerk_lp import HighsLp, LinprogLp


def _random_lp(seed: int, n: int = 30, m: int = 200):
    """A bounded feasible LP: max Σ w·z over random rows a·z ≤ 1 + |a|·0.1 in a box, one equality row."""
    rng = np.random.default_rng(seed)
    A = sparse.random(m, n, density=0.2, random_state=rng, format="csr")
    A.data = rng.normal(size=A.nnz)
    b = 1.0 + 0.1 * np.abs(A).sum(axis=1).A1
    A_eq = sparse.csr_matrix(np.r_[np.ones(2), np.zeros(n - 2)][None, :])
    return -rng.random(n), -np.ones(n) * 5, np.ones(n) * 5, A_eq, np.zeros(1), A, b


needs_highs = pytest.mark.skipif(not jerk_lp._HAVE_HIGHS, reason="scipy's HiGHS bindings not usable")


@needs_highs
@pytest.mark.parametrize("seed", range(5))
def test_rows_added_in_batches_give_linprogs_optimum_on_all_rows(seed):
    cost, lb, ub, A_eq, b_eq, A, b = _random_lp(seed)
    cold = LinprogLp(cost, lb, ub, A_eq, b_eq, A, b).solve()
    warm = HighsLp(cost, lb, ub, A_eq, b_eq, A[:50], b[:50])
    first = warm.solve()
    for lo in range(50, A.shape[0], 50):
        warm.add(A[lo:lo + 50], b[lo:lo + 50])
        z = warm.solve()
    assert float(cost @ first) <= float(cost @ z) + 1e-12  # more rows never improve the optimum
    assert float(cost @ z) == pytest.approx(float(cost @ cold), rel=1e-9, abs=1e-12)
    assert np.all(A @ z <= b + 1e-8) and np.all(z >= lb - 1e-9) and np.all(z <= ub + 1e-9)
    assert abs(z[0] + z[1]) < 1e-8


@needs_highs
def test_a_basis_from_the_same_rows_starts_the_next_model():
    cost, lb, ub, A_eq, b_eq, A, b = _random_lp(7)
    first = HighsLp(cost, lb, ub, A_eq, b_eq, A, b)
    z1 = first.solve()
    again = HighsLp(cost, lb, ub, A_eq, b_eq, A, b, basis=first.basis())
    z2 = again.solve()
    assert again.highs.getInfo().simplex_iteration_count == 0  # already optimal: no pivot
    np.testing.assert_allclose(z2, z1, atol=1e-9)


@pytest.mark.parametrize("cls", [LinprogLp, pytest.param(HighsLp, marks=needs_highs)])
def test_an_infeasible_lp_raises(cls):
    A = sparse.csr_matrix(np.array([[1.0, 0.0], [-1.0, 0.0]]))
    lp = cls(np.array([-1.0, -1.0]), np.zeros(2), np.ones(2), sparse.csr_matrix((0, 2)), np.zeros(0),
             A, np.array([-0.5, 0.0]))  # z0 ≤ −0.5 and z0 ≥ 0
    with pytest.raises(InfeasibleError):
        lp.solve()


@needs_highs
@pytest.mark.parametrize("method", ["reduced", "lp"])
def test_the_jerk_stage_gives_the_same_profile_with_the_linprog_fallback(method, monkeypatch):
    import test_jerk as tj
    from vsgate.planner.geometry.paths import JointSplinePath

    path = JointSplinePath([[0.0, 0.0], [1.0, -0.5], [2.0, 0.3]])
    args = (path, 200, [1.0, 1.5], [2.0, 2.0], [20.0, 20.0], method)
    _, warm = tj.jerk_limited(*args)
    monkeypatch.setattr(jerk_lp, "_HAVE_HIGHS", False)
    _, cold = tj.jerk_limited(*args)
    assert warm.duration() == pytest.approx(cold.duration(), rel=1e-7)
    np.testing.assert_allclose(warm.x, cold.x, rtol=1e-5, atol=1e-9 * cold.x.max())


@needs_highs
@pytest.mark.parametrize("waypoints", [[[0.0, 0.0], [1.0, -0.5], [2.0, 0.3]], [[0.0], [3.0]]])
def test_the_chain_start_gives_the_all_slack_starts_profile_in_fewer_pivots(waypoints, monkeypatch):
    import test_jerk as tj
    from vsgate.planner.third_order import jerk
    from vsgate.planner.geometry.paths import JointSplinePath

    pivots = []
    solve = HighsLp.solve

    def counting(self):
        z = solve(self)
        pivots.append(self.highs.getInfo().simplex_iteration_count)
        return z

    monkeypatch.setattr(HighsLp, "solve", counting)
    dof = len(waypoints[0])
    args = (JointSplinePath(waypoints), 400, [1.0] * dof, [2.0] * dof, [20.0] * dof)
    results = {}
    for chain in (True, False):
        monkeypatch.setattr(jerk, "CHAIN_START_MAX", 10 ** 6 if chain else 0)
        pivots.clear()
        results[chain] = (tj.jerk_limited(*args)[1], pivots[0])  # the first solve is a cold start
    (chained, n_chain), (slack, n_slack) = results[True], results[False]
    assert chained.duration() == pytest.approx(slack.duration(), rel=1e-9)
    np.testing.assert_allclose(chained.x, slack.x, rtol=1e-6, atol=1e-9 * slack.x.max())
    assert n_chain < n_slack


@needs_highs
def test_dropping_rows_far_from_binding_keeps_the_optimal_basis_a_basis():
    from vsgate.planner.third_order.jerk_lp import drop_rows

    cost, lb, ub, A_eq, b_eq, A, b = _random_lp(3)
    full = HighsLp(cost, lb, ub, A_eq, b_eq, A, b)
    z = full.solve()
    slack = (b - A @ z) / np.maximum(np.abs(b), 1e-9)
    keep = slack < 0.05
    assert 0 < keep.sum() < len(keep)  # some rows go, some stay
    small = HighsLp(cost, lb, ub, A_eq, b_eq, A[np.flatnonzero(keep)], b[keep],
                    basis=drop_rows(full.basis(), A_eq.shape[0], keep))
    np.testing.assert_allclose(small.solve(), z, atol=1e-9)
    assert small.highs.getInfo().simplex_iteration_count == 0  # the dropped basis is the small model's optimum
