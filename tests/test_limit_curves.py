"""vsgate.planner.vs.limit_curves: AVC, ATC (closed form and the paper's scan), static feasibility."""
from __future__ import annotations

import numpy as np
import pytest

from vsgate.errors import InfeasibleError
from vsgate.planner.vs import sinking as vs
from vsgate.planner.constraint.constraints import Rows
from vsgate.planner.vs.limit_curves import atc_scan, avc_atc
from vs_cases import multi_joint_rows


def test_exact_atc_opens_and_closes_the_acceleration_interval():
    path, s, rows = multi_joint_rows()
    avc, atc = avc_atc(rows)
    dq, ddq = path(s, 1), path(s, 2)
    amax = np.array([3.0, 2.0, 4.0])

    def interval(i, x):
        lo, hi = -np.inf, np.inf
        for j in range(3):
            a, b = dq[i, j], ddq[i, j]
            if abs(a) < 1e-12:
                continue
            bounds = sorted([(-amax[j] - b * x) / a, (amax[j] - b * x) / a])
            lo, hi = max(lo, bounds[0]), min(hi, bounds[1])
        return lo, hi

    for i in range(0, len(s), 37):
        if not np.isfinite(atc[i]):
            continue
        lo, hi = interval(i, atc[i] * (1 - 1e-6))
        assert lo <= hi
        lo, hi = interval(i, atc[i] * (1 + 1e-6))
        assert lo > hi
    # AVC from the velocity rows: ṡ ≤ v_j / |q'_j|
    expected = np.min((np.array([1.0, 1.5, 2.0]) / np.maximum(np.abs(dq), 1e-300)) ** 2, axis=1)
    np.testing.assert_allclose(avc, expected, rtol=1e-12)


def test_scan_atc_is_below_and_near_exact():
    path, s, rows = multi_joint_rows(100)
    avc, atc = avc_atc(rows)
    scan = atc_scan(rows, np.sqrt(avc), 2000)
    finite = np.isfinite(atc) & (atc < avc)
    assert np.all(scan[finite] <= atc[finite] * (1 + 1e-12))
    # resolution of the scan: one level of sqrt(avc)/1999 in ṡ
    assert np.all(np.sqrt(atc[finite]) - np.sqrt(scan[finite]) <= np.sqrt(avc[finite]) / 1999 + 1e-12)


def test_static_infeasibility_names_s_and_joint():
    path, s, rows = multi_joint_rows(50)
    hi = rows.hi.copy()
    hi[20, 4] = -0.5  # acceleration row of joint 2 cannot hold rest at s[20]
    bad = Rows(rows.a, rows.b, rows.e, rows.lo, hi, rows.limit, rows.joint)
    with pytest.raises(InfeasibleError, match=rf"s = {s[20]:.6g}.*joint 2"):
        vs.solve(bad, s, vs.VsOptions())
