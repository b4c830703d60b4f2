"""vsgate.planner.third_order.jerk_rows: the candidate row sets of the jerk LP against the rows they stand for."""
from __future__ import annotations

import numpy as np
import pytest

from vsgate.planner.third_order.jerk_rows import Block, JerkTangents, PointMap, RowBlocks, RowSet, jerk_rows

N, DOF = 12, 3
FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)


def _grid(seed: int):
    rng = np.random.default_rng(seed)
    h = rng.uniform(0.05, 0.2, N)
    points = [PointMap.build(h, f) for f in FRACTIONS]
    derivs = [tuple(rng.normal(size=(N, DOF)) for _ in range(3)) for _ in FRACTIONS]
    jerk = np.array([5.0, np.inf, 8.0])  # one joint without a limit: no rows
    return rng, points, derivs, jerk


def _blocks(points, derivs, jerk, x0):
    out = []
    for p, (dq, ddq, dddq) in zip(points, derivs):
        out += jerk_rows(p, dq, ddq, dddq, jerk, p.ref(x0), (0.3, 0.4))
    return out


@pytest.mark.parametrize("seed", range(3))
def test_tangents_for_any_x0_are_jerk_rows_at_that_x0(seed):
    rng, points, derivs, jerk = _grid(seed)
    tangents = JerkTangents(points, derivs, jerk, (0.3, 0.4))
    first = RowBlocks([Block(points[2], *(rng.normal(size=(N, 2)) for _ in range(4)), rng.random((N, 2)) > 0.3)])
    for _ in range(2):  # the join is reused for the second x0
        x0 = rng.uniform(0.1, 2.0, N + 1)
        got = tangents.after(first, x0)
        want = first.join(RowBlocks(_blocks(points, derivs, jerk, x0)))
        for name in ("alpha", "beta", "gamma", "rhs", "seg", "at", "cols", "U"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
        assert len(np.unique(got.kind)) == len(np.unique(want.kind))
        z = rng.normal(size=2 * (N - 1))
        np.testing.assert_array_equal(got.excess(z), want.excess(z))
    assert not np.any(got.seg[len(first):] < 0) and len(got) > len(first)


def test_block_rows_are_the_rowset_rows_they_stand_for():
    rng, points, derivs, jerk = _grid(7)
    blocks = _blocks(points, derivs, jerk, rng.uniform(0.1, 2.0, N + 1))
    rows = RowBlocks(blocks)
    dense = RowSet.concat([RowSet.of(b.p, b.alpha, b.beta, b.gamma, b.rhs, b.keep) for b in blocks])
    z = rng.normal(size=2 * (N - 1))
    np.testing.assert_allclose(rows.excess(z), dense.excess(z), rtol=1e-12, atol=1e-12)
    idx = rng.permutation(len(rows))[:40]
    A, b = rows.take(idx, 2 * (N - 1))
    A_all, b_all = dense.matrix(np.ones(len(dense.rhs), bool), 2 * (N - 1))
    np.testing.assert_array_equal(A.toarray(), A_all.toarray()[idx])
    np.testing.assert_array_equal(b, b_all[idx])
    assert np.all(np.diff(A.indptr) <= 4)  # repeated columns merged (the end segments' rows)
