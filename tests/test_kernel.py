"""vsgate.planner.vs.kernel: the C backend against the Python reference (vsgate.planner.vs.backend), stage by stage."""
from __future__ import annotations

import numpy as np
import pytest

from vsgate.planner.vs import kernel
from vsgate.planner.vs import sinking as vs
from vsgate.planner.vs.backend import PythonBackend, make_backend
from vs_cases import multi_joint_rows, viscous_rows

pytestmark = pytest.mark.skipif(not kernel.AVAILABLE, reason="C kernel not built")

C, PY = (make_backend("c") if kernel.AVAILABLE else None), PythonBackend()


def test_make_backend_chooses_once_by_name():
    assert make_backend("python").name == "python"
    assert make_backend("auto").name == "c"
    with pytest.raises(ValueError, match="unknown backend"):
        make_backend("fortran")


@pytest.mark.parametrize("disc", ["interpolation", "collocation"])
def test_whole_solve_matches(disc):
    path, s, rows = multi_joint_rows(300)
    a = vs.solve(rows, s, vs.VsOptions(discretization=disc, backend="python"))
    b = vs.solve(rows, s, vs.VsOptions(discretization=disc, backend="c"))
    np.testing.assert_allclose(a.x, b.x, rtol=1e-12, atol=1e-15)
    assert a.iterations == b.iterations


def test_avc_atc_matches():
    for rows in (multi_joint_rows(300)[2], viscous_rows()[1]):
        for c, p in zip(C.avc_atc(rows), PY.avc_atc(rows)):
            np.testing.assert_allclose(c, p, rtol=1e-12)


@pytest.mark.parametrize("disc", ["interpolation", "collocation"])
@pytest.mark.parametrize("with_mid", [True, False])
def test_segment_build_matches(disc, with_mid):
    s, rows, mid = viscous_rows(60, with_mid)
    mmv = np.minimum(*PY.avc_atc(rows))
    c = C.build_segments(rows, s, disc, mid, mmv)
    py = PY.build_segments(rows, s, disc, mid, mmv)
    for name in ("p2", "p1", "q2", "q1", "W", "caps"):
        np.testing.assert_allclose(getattr(c, name), getattr(py, name), rtol=1e-13, atol=0, err_msg=name)
    np.testing.assert_array_equal(c.upper, py.upper)
    np.testing.assert_array_equal(c.row, py.row)
    assert c.viscous and py.viscous
    assert c.has_coupled == py.has_coupled
    for a, b in zip(c._coupled, py._coupled):
        np.testing.assert_allclose(a, b, rtol=1e-13)


def _stage_inputs():
    """(segment rows, cap) on a viscous case with midpoint rows, from the reference build."""
    s, rows, mid = viscous_rows(80)
    mmv = np.minimum(*PY.avc_atc(rows))
    seg_rows = PY.build_segments(rows, s, "interpolation", mid, mmv)
    return seg_rows, np.minimum(mmv, seg_rows.caps)


@pytest.mark.parametrize("stop_at_cap", [False, True])
def test_passes_match(stop_at_cap):
    seg_rows, cap = _stage_inputs()
    for name, end in (("forward_pass", 0), ("backward_pass", -1)):
        start = cap.copy()
        start[end] = 0.0
        c = getattr(C, name)(seg_rows, start.copy(), stop_at_cap)
        p = getattr(PY, name)(seg_rows, start.copy(), stop_at_cap)
        np.testing.assert_allclose(c, p, rtol=1e-12, atol=1e-15, err_msg=name)


def test_sink_matches():
    seg_rows, cap = _stage_inputs()
    start = cap.copy()
    start[0] = start[-1] = 0.0  # the sinking does all the work from the MMV
    xc, itc, nc = C.sink(seg_rows, start, 100_000)
    xp, itp, np_ = PY.sink(seg_rows, start, 100_000)
    np.testing.assert_allclose(xc, xp, rtol=1e-12, atol=1e-15)
    assert (itc, nc) == (itp, np_) and itc > 0
    np.testing.assert_array_equal(start[1:-1], cap[1:-1])  # the input is not modified


@pytest.mark.parametrize("case", ["multi", "viscous"])
def test_whole_solve_in_one_call_matches_the_stage_by_stage_reference(case):
    """vs_solve (passes, sinking, re-splits of the coupled caps) against VelocitySinking.run on the reference."""
    if case == "multi":
        _, s, rows = multi_joint_rows(120)
        mid = None
    else:
        s, rows, mid = viscous_rows(80)
    cap = np.full(len(s), np.inf)
    cap[len(s) // 3] = 0.3  # a lowered cap, as in a repair round
    a = vs.VelocitySinking(rows, s, vs.VsOptions(backend="python"), mid_rows=mid).run(cap)
    alg = vs.VelocitySinking(rows, s, vs.VsOptions(backend="c"), mid_rows=mid)
    assert alg.seg_rows.has_coupled or case == "multi"
    b = alg.run(cap)
    np.testing.assert_allclose(b.x, a.x, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(b.pmv, a.pmv, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(b.mmv, a.mmv, rtol=1e-11, atol=1e-14)
    assert (b.iterations, b.sunk_points, b.refine_rounds) == (a.iterations, a.sunk_points, a.refine_rounds)


def test_the_c_segment_rows_build_their_full_width_arrays_on_use_and_copy_as_plain_rows():
    """``CBackend.build_segments`` keeps only the kernel's compact form until the full-width arrays are read;
    they are then those of the reference build, and a pickle or copy is a plain SegmentRows (no kernel address)."""
    import copy
    import pickle

    from vsgate.planner.vs.segments import SegmentRows

    s, rows, mid = viscous_rows(60)
    mmv = np.minimum(*C.avc_atc(rows))
    c = C.build_segments(rows, s, "interpolation", mid, mmv)
    assert "p2" not in vars(c) and c._c_compact
    ref = SegmentRows.build(rows, s, "interpolation", mid, mmv)
    for name in ("p2", "p1", "q2", "q1", "W"):
        np.testing.assert_allclose(getattr(c, name), getattr(ref, name), rtol=1e-13, atol=0)
    np.testing.assert_allclose(c.caps, ref.caps, rtol=1e-13)
    for clone in (pickle.loads(pickle.dumps(c)), copy.copy(c)):
        assert type(clone) is SegmentRows and not hasattr(clone, "_c_compact")
        np.testing.assert_array_equal(clone.W, c.W)
        assert clone.has_coupled == ref.has_coupled


def test_the_whole_solve_never_builds_the_full_width_arrays():
    path, s, rows = multi_joint_rows(300)
    algo = vs.VelocitySinking(rows, s, vs.VsOptions(backend="c"))
    got = algo.run()
    assert "p2" not in vars(algo.seg_rows) and "W" not in vars(algo.seg_rows)  # the compact form was enough
    ref = vs.solve(rows, s, vs.VsOptions(backend="python"))
    np.testing.assert_allclose(got.x, ref.x, rtol=1e-12, atol=1e-15)
