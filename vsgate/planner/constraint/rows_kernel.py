"""The planner's standard rows in one C call: ``vs_standard_rows`` in ``_vsrows.c`` (ctypes binding).

For the planner's own constraint list (joint velocity, acceleration, torque) on a model the C Newton–Euler
sweep covers (``vsgate.planner.constraint.rnea.RneaKernel``), the rows at the grid points, the kinematic rows at the
segment midpoints and the midpoints' torque rows where they can bind (``grid_rows.may_bind``) come from one
call: the same arithmetic as ``grid_rows._standard_rows`` (the reference, and the path for any other model),
without its many small array operations, which cost more than the dynamics at N = 100.
"""
from __future__ import annotations

import ctypes

import numpy as np

from vsgate.planner.constraint.constraints import Rows
from vsgate.planner.constraint.rnea import RneaKernel, _lib

if _lib is not None:
    try:
        _lib.vs_standard_rows.argtypes = [ctypes.c_int, ctypes.c_int] + [ctypes.c_void_p] * 17 + [ctypes.c_double] \
            + [ctypes.c_void_p] * 13
        _lib.vs_standard_rows.restype = ctypes.c_int
        AVAILABLE = True
    except AttributeError:  # pragma: no cover - an extension built before this function existed
        AVAILABLE = False
else:  # pragma: no cover - depends on the install
    AVAILABLE = False


def kernel_of(torque) -> RneaKernel | None:
    """The torque constraint's C dynamics, or None where rows must come from the Python reference."""
    kernel = getattr(getattr(torque, "dynamics", None), "_coefficients", None)
    return kernel if AVAILABLE and isinstance(kernel, RneaKernel) else None


def standard_rows(kernel: RneaKernel, vel, acc, tor, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray,
                  margin: float) -> tuple[Rows, Rows]:
    """(rows at the N + 1 grid points, rows at the N midpoints) from q, q', q'' at the grid points and
    midpoints alternating ((2N + 1, dof), rad and path units); limits in SI (rad/s, rad/s², N·m)."""
    q, dq, ddq = (np.ascontiguousarray(x, dtype=float) for x in (q, dq, ddq))
    n, dof = (len(q) - 1) // 2, q.shape[1]
    m = 3 * dof
    # the ten row arrays, the limits and the work space in one allocation: one address lookup, the others
    # by offset (each ``.ctypes.data`` costs about a microsecond, a tenth of this call at N = 100)
    sizes = [(n + 1) * m] * 5 + [n * m] * 5 + [dof] * 5 + [2 * (n + 1) * dof]
    buf = np.empty(sum(sizes))
    offsets = np.concatenate([[0], np.cumsum(sizes)]).tolist()
    base = buf.ctypes.data
    addresses = [base + 8 * o for o in offsets[:-1]]
    point = [buf[offsets[k]:offsets[k + 1]].reshape(n + 1, m) for k in range(5)]
    mid = [buf[offsets[k]:offsets[k + 1]].reshape(n, m) for k in range(5, 10)]
    for k, src in enumerate((vel.vmax ** 2, acc.amax, tor.tau_max, tor.coulomb, tor.viscous)):
        buf[offsets[10 + k]:offsets[11 + k]] = src
    flags = np.empty(n + dof, dtype=np.uint8)  # need (n), then the acceleration columns (dof)
    status = _lib.vs_standard_rows(n, dof, *kernel._ptrs, q.ctypes.data, dq.ctypes.data, ddq.ctypes.data,
                                   *addresses[10:15], margin, *addresses[:10], flags.ctypes.data, addresses[15],
                                   flags.ctypes.data + n)
    if status:
        raise RuntimeError(f"vs_standard_rows failed with status {status}")
    limit = (vel.limit,) * dof + (acc.limit,) * dof + (tor.limit,) * dof
    joint = tuple(range(dof)) * 3
    rows, mids = Rows(*point, limit, joint), Rows(*mid, limit, joint)
    rows.__dict__["c_addresses"] = tuple(addresses[:5])  # the kernel reads them from here (kernel.row_pointers)
    mids.__dict__["c_addresses"] = tuple(addresses[5:10])
    return rows, mids
