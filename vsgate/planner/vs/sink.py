"""The sinking stage (paper, steps 3–6): lower grid points until every segment is admissible.

The Python reference of the C kernel's ``vs_sink``, and the only implementation of the paper's
step variant and of the iteration history (figures). Every segment whose constant s̈ violates one
of its inequalities (``SegmentRows``) gets its ending point lowered (s̈ too large, the paper's A_pm)
or its starting point lowered (s̈ too small, A_pl); one iteration treats all offending segments at
once, as in the paper. ``sink_step=None`` lowers each point to exactly the largest admissible
x = ṡ² (a root of a quadratic in ṡ); a number is the paper's "slightly down", ṡ × (1 − sink_step).
"""
from __future__ import annotations

import numpy as np

from vsgate.errors import InfeasibleError, StuckError
from vsgate.planner.vs.bounds import max_x
from vsgate.planner.vs.segments import SegmentRows


def sink(seg_rows: SegmentRows, x: np.ndarray, max_iterations: int, sink_step: float | None = None,
         history: list | None = None) -> tuple[np.ndarray, int, int]:
    """Iterate until no segment violates; returns (x, iterations, number of distinct points lowered).

    ``history`` (optional list) receives x after every iteration.
    """
    x = x.copy()
    n_seg = len(x) - 1
    active = np.arange(n_seg)
    lowered = np.zeros(len(x), bool)
    iterations = 0
    while active.size:
        viol = seg_rows.violation(active, x)
        bad_seg = viol.any(axis=1)
        if not bad_seg.any():
            break
        iterations += 1
        if iterations > max_iterations:
            raise InfeasibleError(f"velocity sinking did not converge in {max_iterations} iterations")
        segs = active[bad_seg]
        bf, bb = _lowered_ends(seg_rows, segs, viol[bad_seg], x, sink_step)
        new = x.copy()
        np.minimum.at(new, segs + 1, bf)
        np.minimum.at(new, segs, bb)
        changed = np.nonzero(new < x)[0]
        lowered[changed] = True
        x = new
        if history is not None:
            history.append(x.copy())
        # only segments touching a changed point can have become violated
        touch = np.unique(np.concatenate([changed - 1, changed]))
        active = touch[(touch >= 0) & (touch < n_seg)]
    return x, iterations, int(lowered.sum())


def _lowered_ends(seg_rows: SegmentRows, segs: np.ndarray, v: np.ndarray, x: np.ndarray,
                  sink_step: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(new ending point, new starting point) of each violated segment (+inf: leave it)."""
    rho_b = seg_rows.rho_backward(segs, x)
    rho_f = seg_rows.rho_forward(segs, x)
    p2, q2 = seg_rows.p2[segs], seg_rows.q2[segs]
    # which end to lower for each violated inequality (paper steps 4 and 5): s̈ too large ->
    # the ending point; s̈ too small -> the starting point; the other end where that cannot help
    can_b = (p2 > 0) & (rho_b >= 0)
    can_f = q2 > 0
    use_f = v & can_f & (seg_rows.upper[None, :] | ~can_b)
    use_b = v & ~use_f & can_b
    stuck = v & ~use_f & ~use_b
    if stuck.any():
        r = np.argwhere(stuck)[0]
        raise StuckError(int(segs[r[0]]), int(seg_rows.row[r[1]]))
    if sink_step is None:  # lower to exactly the largest admissible value
        bf = np.where(use_f, np.where(rho_f >= 0, max_x(np.maximum(rho_f, 0.0), q2, seg_rows.q1[segs]), 0.0),
                      np.inf).min(axis=1)
        bb = np.where(use_b, max_x(np.maximum(rho_b, 0.0), p2, seg_rows.p1[segs]), np.inf).min(axis=1)
    else:  # the paper's "slightly down": ṡ × (1 − sink_step)
        f2 = (1.0 - sink_step) ** 2
        bf = np.where(use_f.any(axis=1), x[segs + 1] * f2, np.inf)
        bb = np.where(use_b.any(axis=1), x[segs] * f2, np.inf)
    return bf, bb
