"""The stage functions of velocity sinking behind one interface, chosen once per algorithm object.

``make_backend(name)`` returns the C kernel (``vsgate.planner.vs.kernel.CBackend``) or the Python
reference (``PythonBackend``); both provide the same five stages:

* ``avc_atc(rows) -> (AVC², ATC²)``, per grid point (s-units²/s²);
* ``build_segments(rows, s, discretization, mid_rows, mmv) -> SegmentRows``;
* ``forward_pass(seg_rows, x, stop_at_cap) -> x`` and ``backward_pass(...)`` (V1, V2 in place);
* ``sink(seg_rows, x, max_iterations, sink_step=None, history=None) -> (x, iterations, lowered)``.

The tests run both on every stage and compare them.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from vsgate.planner.vs import kernel
from vsgate.planner.constraint.constraints import Rows
from vsgate.planner.vs.limit_curves import avc_atc
from vsgate.planner.vs.pmv import backward_pass, forward_pass
from vsgate.planner.vs.segments import SegmentRows
from vsgate.planner.vs.sink import sink

BACKENDS = ("auto", "c", "python")


class Backend(Protocol):
    name: str

    def avc_atc(self, rows: Rows) -> tuple[np.ndarray, np.ndarray]: ...

    def build_segments(self, rows: Rows, s: np.ndarray, discretization: str, mid_rows: Rows | None,
                       mmv: np.ndarray) -> SegmentRows: ...

    def forward_pass(self, seg_rows: SegmentRows, x: np.ndarray, stop_at_cap: bool = False) -> np.ndarray: ...

    def backward_pass(self, seg_rows: SegmentRows, x: np.ndarray, stop_at_cap: bool = False) -> np.ndarray: ...

    def sink(self, seg_rows: SegmentRows, x: np.ndarray, max_iterations: int, sink_step: float | None = None,
             history: list | None = None) -> tuple[np.ndarray, int, int]: ...


class PythonBackend:
    """The reference implementation (numpy; the passes are one Python step per grid point)."""

    name = "python"

    avc_atc = staticmethod(avc_atc)
    build_segments = staticmethod(SegmentRows.build)
    forward_pass = staticmethod(forward_pass)
    backward_pass = staticmethod(backward_pass)
    sink = staticmethod(sink)


def make_backend(name: str = "auto") -> Backend:
    """"auto": the C kernel when it was built, else the reference; "c" fails if it was not built."""
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r} (one of {', '.join(BACKENDS)})")
    if name == "python" or (name == "auto" and not kernel.AVAILABLE):
        return PythonBackend()
    return kernel.CBackend()
