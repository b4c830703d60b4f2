"""The C backend: ctypes bindings of the kernel ``vsgate/planner/native/_vskernel.c``.

``CBackend`` has the stage functions of ``vsgate.planner.vs.backend`` (AVC/ATC, segment rows, the PMV
passes, the exact sinking) in C. The Python modules ``limit_curves``, ``segments``, ``pmv`` and
``sink`` are the reference; ``backend.make_backend`` uses them when the extension was not built (no
compiler at install time), only slower. ``AVAILABLE`` says whether it was.
"""
from __future__ import annotations

import ctypes
import dataclasses

import numpy as np

from vsgate.errors import InfeasibleError, StuckError
from vsgate.planner.vs import sink as _reference
from vsgate.planner.constraint.constraints import Rows
from vsgate.planner.vs.segments import SegmentRows

try:
    from vsgate.planner.native import _vskernel  # noqa: F401  (built by setup.py)

    _lib = ctypes.CDLL(_vskernel.__file__)
except (ImportError, OSError):  # pragma: no cover - depends on the install
    _lib = None

AVAILABLE = _lib is not None

if _lib is not None:
    # raw pointers: the arrays are checked (float64, C-contiguous) where they are made, once per
    # problem (``_Args``), not on every call -- ndpointer's per-call checks cost more than the passes
    _d = ctypes.c_void_p
    _u8 = ctypes.c_void_p
    _i = ctypes.c_int
    _pi = ctypes.POINTER(ctypes.c_int)
    for _name in ("vs_forward_pass", "vs_backward_pass"):
        getattr(_lib, _name).argtypes = [_i, _i, _d, _d, _d, _d, _d, _i, _d, _i]
        getattr(_lib, _name).restype = _i
    _lib.vs_sink.argtypes = [_i, _i, _d, _d, _d, _d, _d, _u8, _i, _d, _i, _pi, _pi, _pi, _pi]
    _lib.vs_sink.restype = _i
    _lib.vs_avc_atc.argtypes = [_i, _i, _d, _d, _d, _d, _d, _u8, _d, _d, _d]
    _lib.vs_avc_atc.restype = _i
    _lib.vs_build.argtypes = [_i, _i] + [_d] * 10 + [_u8, _d, _i, _d, _i] + [_d] * 5 + [_u8, _d, _d, _i, _d] \
        + [_d] * 5 + [_pi, ctypes.POINTER(ctypes.c_void_p)]
    _lib.vs_build.restype = _i
    _lib.vs_solve.argtypes = [_i, _i] + [_d] * 5 + [_u8, _i, _d, _d, _d, _u8, ctypes.c_double, ctypes.c_double, _i, _i,
                                                   _i, _d] + [_d] * 5 + [_i, ctypes.c_double, _d, _d, _d, _pi, _d]
    _lib.vs_solve.restype = _i
    _lib.vs_compact_free.argtypes = [_d]
    _lib.vs_compact_free.restype = None


def _ptr(a: np.ndarray, dtype=np.float64) -> tuple[np.ndarray, int]:
    a = np.ascontiguousarray(a, dtype=dtype)
    return a, a.ctypes.data


def row_pointers(rows: Rows) -> tuple[list, list[int]]:
    """(arrays to keep alive, the addresses of a, b, e, lo, hi as the kernel reads them). Rows made by
    ``rows_kernel.standard_rows`` carry the addresses of their own arrays (``c_addresses``: a Rows is frozen
    and its arrays are C-contiguous float64, so they hold as long as the object); others are converted here."""
    known = rows.__dict__.get("c_addresses")
    if known is not None:
        return [], list(known)
    arrays = [_ptr(x) for x in (rows.a, rows.b, rows.e, rows.lo, rows.hi)]
    return [a for a, _ in arrays], [p for _, p in arrays]


class _Args:
    """The segment arrays as C-contiguous float64 plus their addresses, kept alive together.

    ``dense=False``: where the rows have the kernel's compact form (``_CSegmentRows``), which is all ``vs_solve``
    reads, the full-width arrays are left alone (their pointers None), so they are never built for a solve.
    """

    def __init__(self, seg_rows, dense: bool = True):
        if dense:
            arrays = [_ptr(a) for a in (seg_rows.p2, seg_rows.p1, seg_rows.q2, seg_rows.q1, seg_rows.W)]
            self.keep = [a for a, _ in arrays]
            self.pointers = [p for _, p in arrays]
        else:
            self.keep, self.pointers = [], [None] * 5
        self.upper, upper_ptr = _ptr(seg_rows.upper, np.uint8)
        self.N, self.K = len(seg_rows.caps) - 1, len(seg_rows.upper)
        self.upper_ptr = upper_ptr
        self.viscous = int(seg_rows.viscous)
        coupled = seg_rows._coupled
        self.nc = len(coupled[0]) if coupled else 0
        if self.nc:
            c_seg = np.ascontiguousarray(coupled[0], dtype=np.int32)
            c_arr = [_ptr(a) for a in coupled[1:]]
            self.keep += [c_seg] + [a for a, _ in c_arr]
            self.coupled_ptrs = [c_seg.ctypes.data] + [p for _, p in c_arr]
        else:
            self.coupled_ptrs = [None] * 6


def _arrays(seg_rows, dense: bool = True) -> _Args:
    """The kernel's arguments for these rows, made once (``dense=False``: for ``vs_solve`` on the compact form)."""
    key = "_c_args" if dense else "_c_solve_args"
    args = seg_rows.__dict__.get(key)
    if args is None:
        args = _Args(seg_rows, dense)
        setattr(seg_rows, key, args)
    return args


class CBackend:
    """The stage functions in C (see ``vsgate.planner.vs.backend``); needs ``AVAILABLE``."""

    name = "c"

    def __init__(self):
        if not AVAILABLE:
            raise RuntimeError("the C kernel vsgate.planner.native._vskernel is not built (reinstall with a C compiler)")

    def forward_pass(self, seg_rows: SegmentRows, x: np.ndarray, stop_at_cap: bool = False) -> np.ndarray:
        return self._pass(_lib.vs_forward_pass, seg_rows, x, stop_at_cap)

    def backward_pass(self, seg_rows: SegmentRows, x: np.ndarray, stop_at_cap: bool = False) -> np.ndarray:
        return self._pass(_lib.vs_backward_pass, seg_rows, x, stop_at_cap)

    @staticmethod
    def _pass(fn, seg_rows: SegmentRows, x: np.ndarray, stop_at_cap: bool) -> np.ndarray:
        a = _arrays(seg_rows)
        x, xp = _ptr(x)
        if fn(a.N, a.K, *a.pointers, a.viscous, xp, int(stop_at_cap)):
            raise MemoryError("velocity sinking kernel: out of memory")
        return x

    def sink(self, seg_rows: SegmentRows, x: np.ndarray, max_iterations: int, sink_step: float | None = None,
             history: list | None = None) -> tuple[np.ndarray, int, int]:
        """The exact sinking in C; the paper's step variant and a recorded history only exist in the reference."""
        if sink_step is not None or history is not None:
            return _reference.sink(seg_rows, x, max_iterations, sink_step, history)
        a = _arrays(seg_rows)
        x = x.copy()
        x, xp = _ptr(x)
        it, sunk, seg, row = ctypes.c_int(0), ctypes.c_int(0), ctypes.c_int(-1), ctypes.c_int(-1)
        status = _lib.vs_sink(a.N, a.K, *a.pointers, a.upper_ptr, a.viscous, xp, int(max_iterations),
                              ctypes.byref(it), ctypes.byref(sunk), ctypes.byref(seg), ctypes.byref(row))
        if status == 1:
            raise StuckError(seg.value, int(seg_rows.row[row.value]))
        if status == 2:
            raise InfeasibleError(f"velocity sinking did not converge in {max_iterations} iterations")
        if status == 3:
            raise MemoryError("velocity sinking kernel: out of memory")
        return x, it.value, sunk.value

    def solve(self, seg_rows: SegmentRows, base: np.ndarray, ds: np.ndarray, rest: np.ndarray | None,
              x_start: float, x_end: float, stop_at_cap: bool, max_iterations: int, refine_rounds: int,
              refine_tolerance: float):
        """The exact solve of ``VelocitySinking.run`` in one call (passes, sinking, re-splits of the coupled caps).

        Returns (x, pmv, cap of that run, iterations, lowered points, refine rounds, moving); moving is False if a
        run came to rest inside the path (x is that run). The Python reference is ``VelocitySinking.run`` on the
        stage functions.
        """
        compact = seg_rows.__dict__.get("_c_compact")
        a = _arrays(seg_rows, dense=compact is None)
        base, base_ptr = _ptr(base)
        n1 = a.N + 1
        out = np.empty(3 * n1)  # x, its PMV and cap: one allocation, one address
        at, x, pmv, cap = out.ctypes.data, out[:n1], out[n1:2 * n1], out[2 * n1:]
        info = np.zeros(5, dtype=np.int32)
        caps, _ = _ptr(seg_rows.caps)
        status = _lib.vs_solve(a.N, a.K, *a.pointers, a.upper_ptr, a.viscous, ds.ctypes.data, base_ptr,
                               caps.ctypes.data, None if rest is None else rest.ctypes.data, x_start, x_end,
                               int(stop_at_cap), int(max_iterations), a.nc, *a.coupled_ptrs, int(refine_rounds),
                               refine_tolerance, at, at + 8 * n1, at + 16 * n1,
                               info.ctypes.data_as(_pi), compact)
        if status == 1:
            raise StuckError(int(info[3]), int(seg_rows.row[info[4]]))
        if status == 2:
            raise InfeasibleError(f"velocity sinking did not converge in {max_iterations} iterations")
        if status == 3:
            raise MemoryError("velocity sinking kernel: out of memory")
        return x, pmv, cap, int(info[0]), int(info[1]), int(info[2]), status != 4

    def avc_atc(self, rows: Rows) -> tuple[np.ndarray, np.ndarray]:
        n, m = rows.a.shape
        keep, ptrs = row_pointers(rows)
        is_vel, is_vel_ptr = _ptr(rows.velocity_mask.view(np.uint8), np.uint8)
        buf = np.empty(2 * n + 4 * max(m, 1))  # AVC², ATC², the kernel's work space: one allocation, one address
        at = buf.ctypes.data
        _lib.vs_avc_atc(n, m, *ptrs, is_vel_ptr, at, at + 8 * n, at + 16 * n)
        return buf[:n], buf[n:2 * n]

    def build_segments(self, rows: Rows, s: np.ndarray, discretization: str, mid_rows: Rows | None,
                       mmv: np.ndarray) -> SegmentRows:
        """The C twin of ``SegmentRows.build`` (rows of every segment, coupled rows replaced by caps).

        Only the kernel's compact form, the caps and the coupled entries are made here: ``vs_solve`` needs no
        more. The full-width arrays (p2 … W) are made on first use (``_CSegmentRows``), by the same build.
        """
        if discretization not in ("interpolation", "collocation"):
            raise ValueError(f"unknown discretization {discretization!r}")
        out = _build(rows, s, discretization == "interpolation", mid_rows, mmv, dense=False)
        return _CSegmentRows.made(out, (rows, s, discretization == "interpolation", mid_rows, mmv))


class _CSegmentRows(SegmentRows):
    """Segment rows from ``vs_build`` whose full-width arrays are built when something reads them (the Python
    stages, the single C stages); the planner's solve runs on the compact form alone."""

    _DENSE = ("p2", "p1", "q2", "q1", "W")

    @classmethod
    def made(cls, out: dict, args: tuple) -> "_CSegmentRows":
        self = object.__new__(cls)  # the dense fields stay unset until read (__getattr__)
        self.upper, self.row, self.viscous, self.caps = out["upper"], out["row"], out["viscous"], out["caps"]
        if out["coupled"] is not None:
            self._coupled = out["coupled"]
        self._args = args
        self._c_compact = out["compact"]  # the kernel's compact form of these rows, for vs_solve
        return self

    def __reduce__(self):
        # a copy or a pickle is a plain SegmentRows: the compact form's address means nothing elsewhere
        state = {"_coupled": self._coupled} if self._coupled else None
        return SegmentRows, tuple(getattr(self, f.name) for f in dataclasses.fields(SegmentRows)), state

    def __del__(self):
        compact, self._c_compact = getattr(self, "_c_compact", None), None
        if compact and _lib is not None:
            _lib.vs_compact_free(compact)

    def __getattr__(self, name: str):
        if name not in _CSegmentRows._DENSE:
            raise AttributeError(name)
        dense = _build(*self._args, dense=True)
        for key in _CSegmentRows._DENSE:
            setattr(self, key, dense[key])
        return dense[name]


def _build(rows: Rows, s: np.ndarray, interpolation: bool, mid_rows: Rows | None, mmv: np.ndarray,
           dense: bool) -> dict:
    """One ``vs_build``: the full-width arrays (``dense``) or the compact form, with caps and coupled entries."""
    n1, m = rows.a.shape
    N = n1 - 1
    is_vel = rows.velocity_mask.view(np.uint8)
    nv = int(m - is_vel.sum())
    K = (4 if interpolation else 2) * nv + (2 * m if mid_rows is not None else 0)
    keep, pt_ptrs = row_pointers(rows)
    keep_mid, mid_ptrs = row_pointers(mid_rows) if mid_rows is not None else ([], [None] * 5)
    ds, ds_ptr = _ptr(np.diff(s))
    mmv_arr, mmv_ptr = _ptr(mmv)
    names, c_names = ("p2", "p1", "q2", "q1", "W"), ("W", "p2", "q2", "p1", "q1")
    # coupled entries: near zero crossings of q'_j and on midpoint velocity rows, up to ~N·K/10 on a
    # long multi-joint spline; room for them at once (a second call to vs_build costs a whole build)
    capacity = N * K // 8 + 64
    while True:
        out = {name: np.empty((N, K)) for name in names} if dense else {}
        # small outputs in two allocations (each array's address costs a ctypes lookup): the caps and the
        # coupled entries' five columns; the row indices, the coupled segments, the upper flags
        floats, ints = np.empty(N + 1 + 5 * capacity), np.empty(K + capacity + (K + 3) // 4, dtype=np.int32)
        f_ptr, i_ptr = floats.ctypes.data, ints.ctypes.data
        caps, coupled = floats[:N + 1], floats[N + 1:].reshape(5, capacity)
        caps.fill(np.inf)
        row, c_seg, upper = ints[:K], ints[K:K + capacity], ints[K + capacity:].view(np.uint8)[:K]
        n_c, compact = (ctypes.c_int * 2)(), ctypes.c_void_p(None)
        status = _lib.vs_build(N, m, *pt_ptrs, *mid_ptrs, is_vel.ctypes.data, ds_ptr,
                               int(interpolation), mmv_ptr, K, *(out[k].ctypes.data if dense else None for k in names),
                               i_ptr + 4 * (K + capacity), i_ptr, f_ptr, capacity, i_ptr + 4 * K,
                               *(f_ptr + 8 * (N + 1 + j * capacity) for j in range(5)), n_c,
                               None if dense else ctypes.byref(compact))
        if status or n_c[0] <= capacity:
            break
        _lib.vs_compact_free(compact)
        capacity = n_c[0]
    if status:
        raise RuntimeError(f"vs_build failed with status {status}")
    nc, viscous = n_c[0], bool(n_c[1])
    out.update(upper=upper.view(bool), row=row, viscous=viscous, caps=caps, compact=compact.value,
               coupled=(c_seg[:nc],) + tuple(coupled[j, :nc] for j in range(5)) if nc else None)
    return out
