"""The PMV passes (paper, step 4): V1 forward from the start, V2 backward from the end.

The Python reference of the C kernel's ``vs_forward_pass`` / ``vs_backward_pass``: one grid point
at a time, each x = ṡ² (s-units²/s²) as large as its segment's inequalities and the cap allow.
Both take x already holding the cap with the rest value at the starting end, and return it.
"""
from __future__ import annotations

import numpy as np

from vsgate.planner.vs.segments import SegmentRows


def forward_pass(seg_rows: SegmentRows, x: np.ndarray, stop_at_cap: bool = False) -> np.ndarray:
    """V1: from x_0, each x_{i+1} lowered to what segment i allows given x_i (in place).

    With ``stop_at_cap`` the integration ends where it first meets the cap (the paper's V1,
    concatenated with the MMV); otherwise it runs over the whole path.
    """
    for i in range(len(x) - 1):
        b = seg_rows.forward_bound(np.array([i]), x)[0]
        if b < x[i + 1]:
            x[i + 1] = b
        elif stop_at_cap:
            break
    return x


def backward_pass(seg_rows: SegmentRows, x: np.ndarray, stop_at_cap: bool = False) -> np.ndarray:
    """V2: from x_N backwards, each x_i lowered to what segment i allows given x_{i+1} (in place)."""
    for i in range(len(x) - 2, -1, -1):
        b = seg_rows.backward_bound(np.array([i]), x)[0]
        if b < x[i]:
            x[i] = b
        elif stop_at_cap:
            break
    return x
