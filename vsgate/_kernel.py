"""ctypes bindings of the C kernel ``vsgate/_vskernel.c`` (PMV passes and exact sinking).

The Python implementations in ``vsgate.vs`` are the reference; when the extension was not
built (no compiler at install time) they are used instead, only slower.
"""
from __future__ import annotations

import ctypes

import numpy as np

from vsgate.errors import InfeasibleError

try:
    from vsgate import _vskernel  # noqa: F401  (built by setup.py)

    _lib = ctypes.CDLL(_vskernel.__file__)
except (ImportError, OSError):  # pragma: no cover - depends on the install
    _lib = None

AVAILABLE = _lib is not None

if _lib is not None:
    _d = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")
    _u8 = np.ctypeslib.ndpointer(dtype=np.uint8, flags="C_CONTIGUOUS")
    _i = ctypes.c_int
    _pi = ctypes.POINTER(ctypes.c_int)
    for _name in ("vs_forward_pass", "vs_backward_pass"):
        getattr(_lib, _name).argtypes = [_i, _i, _d, _d, _d, _d, _d, _i, _d, _i]
        getattr(_lib, _name).restype = _i
    _lib.vs_sink.argtypes = [_i, _i, _d, _d, _d, _d, _d, _u8, _i, _d, _i, _pi, _pi, _pi, _pi]
    _lib.vs_sink.restype = _i
    _lib.vs_avc_atc.argtypes = [_i, _i, _d, _d, _d, _d, _d, _u8, _d, _d, _d]
    _lib.vs_avc_atc.restype = _i


def use(backend: str) -> bool:
    if backend == "python":
        return False
    if backend == "c" and not AVAILABLE:
        raise RuntimeError("the C kernel vsgate._vskernel is not built (reinstall with a C compiler)")
    return AVAILABLE


def _arrays(seg_rows):
    return [np.ascontiguousarray(a, dtype=np.float64) for a in
            (seg_rows.p2, seg_rows.p1, seg_rows.q2, seg_rows.q1, seg_rows.W)]


def forward_pass(seg_rows, x: np.ndarray, stop_at_cap: bool = False) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype=np.float64)
    N, K = seg_rows.W.shape
    _lib.vs_forward_pass(N, K, *_arrays(seg_rows), int(seg_rows.viscous), x, int(stop_at_cap))
    return x


def backward_pass(seg_rows, x: np.ndarray, stop_at_cap: bool = False) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype=np.float64)
    N, K = seg_rows.W.shape
    _lib.vs_backward_pass(N, K, *_arrays(seg_rows), int(seg_rows.viscous), x, int(stop_at_cap))
    return x


def sink(seg_rows, x: np.ndarray, max_iterations: int) -> tuple[np.ndarray, int, int]:
    x = np.ascontiguousarray(x, dtype=np.float64)
    N, K = seg_rows.W.shape
    it, sunk, seg, row = ctypes.c_int(0), ctypes.c_int(0), ctypes.c_int(-1), ctypes.c_int(-1)
    upper = np.ascontiguousarray(seg_rows.upper, dtype=np.uint8)
    status = _lib.vs_sink(N, K, *_arrays(seg_rows), upper, int(seg_rows.viscous), x, int(max_iterations),
                          ctypes.byref(it), ctypes.byref(sunk), ctypes.byref(seg), ctypes.byref(row))
    if status == 1:
        raise InfeasibleError(f"velocity sinking cannot satisfy segment {seg.value} (row {seg_rows.row[row.value]}); "
                              f"the grid may be too coarse")
    if status == 2:
        raise InfeasibleError(f"velocity sinking did not converge in {max_iterations} iterations")
    if status == 3:
        raise MemoryError("velocity sinking kernel: out of memory")
    return x, it.value, sunk.value


def avc_atc(rows) -> tuple[np.ndarray, np.ndarray]:
    n, m = rows.a.shape
    arrs = [np.ascontiguousarray(x, dtype=np.float64) for x in (rows.a, rows.b, rows.e, rows.lo, rows.hi)]
    is_vel = np.array([lim == "velocity" for lim in rows.limit], dtype=np.uint8)
    avc, atc, work = np.empty(n), np.empty(n), np.empty(4 * max(m, 1))
    _lib.vs_avc_atc(n, m, *arrs, is_vel, avc, atc, work)
    return avc, atc
