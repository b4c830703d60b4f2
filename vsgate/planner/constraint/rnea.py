"""The path coefficients of the joint torques (d, c, g of paper eqs. 5–7) in the C kernel, one sweep per point.

``vs_rnea_coeffs`` in ``_vskernel.c`` runs the recursive Newton–Euler algorithm for g = RNEA(q, 0, 0),
d = M q' and c = M q'' + C(q, q') q' together, sharing the joint transforms of each point (Pinocchio's batched
``rneaInParallel`` computes them three times). It covers chains of revolute joints about a local x, y or z axis
(Pinocchio's ``JointModelRX/RY/RZ``, which both shipped profiles use); ``RneaKernel.of(model)`` is None for any
other model, and ``vsgate.planner.constraint.dynamics.InverseDynamics`` then keeps Pinocchio. Pinocchio's ``rnea`` is the
reference (``tests/test_rnea.py``).
"""
from __future__ import annotations

import ctypes

import numpy as np

try:  # the same extension as vsgate.planner.vs.kernel (not imported from there: kernel -> ... -> dynamics -> here)
    from vsgate.planner.native import _vskernel

    _lib = ctypes.CDLL(_vskernel.__file__)
    _lib.vs_rnea_coeffs.argtypes = [ctypes.c_int, ctypes.c_int] + [ctypes.c_void_p] * 15
    _lib.vs_rnea_coeffs.restype = ctypes.c_int
except (ImportError, OSError, AttributeError):  # pragma: no cover - depends on the install
    _lib = None

_AXES = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}


class RneaKernel:
    """The model's joint placements and inertias as flat arrays for ``vs_rnea_coeffs``."""

    def __init__(self, parent, axis, placement_R, placement_p, mass, lever, inertia, armature, gravity):
        self.nj = len(axis)
        self._parent = np.ascontiguousarray(parent, dtype=np.int32)
        self._axis = np.ascontiguousarray(axis, dtype=np.int32)
        self._arrays = [np.ascontiguousarray(a, dtype=float) for a in
                        (placement_R, placement_p, mass, lever, inertia, armature, gravity)]
        self._ptrs = [self._parent.ctypes.data, self._axis.ctypes.data] + [a.ctypes.data for a in self._arrays]

    @classmethod
    def of(cls, model) -> "RneaKernel | None":
        """The kernel for a Pinocchio model, or None (kernel not built, or joints it does not cover)."""
        if _lib is None or model.njoints - 1 > 64 or model.nq != model.nv:
            return None
        parent, axis, Rs, ps, mass, lever, inertia = [], [], [], [], [], [], []
        for j in range(1, model.njoints):
            kind = model.joints[j].shortname()
            if kind not in _AXES or model.idx_vs[j] != j - 1 or model.idx_qs[j] != j - 1:
                return None
            parent.append(model.parents[j] - 1)
            axis.append(_AXES[kind])
            M, Y = model.jointPlacements[j], model.inertias[j]
            Rs.append(np.asarray(M.rotation).ravel())
            ps.append(np.asarray(M.translation))
            mass.append(Y.mass)
            lever.append(np.asarray(Y.lever))
            inertia.append(np.asarray(Y.inertia).ravel())
        armature = np.asarray(getattr(model, "armature", np.zeros(model.nv)), dtype=float)
        return cls(parent, axis, Rs, ps, mass, lever, inertia, armature, np.asarray(model.gravity.linear))

    def __call__(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray):
        """(d, c, g), each (n, dof), from q, q', q'' (n, dof)."""
        q, dq, ddq = (np.ascontiguousarray(a, dtype=float) for a in (q, dq, ddq))
        n = q.shape[0]
        d, c, g = np.empty((n, self.nj)), np.empty((n, self.nj)), np.empty((n, self.nj))
        status = _lib.vs_rnea_coeffs(n, self.nj, *self._ptrs, q.ctypes.data, dq.ctypes.data,
                                             ddq.ctypes.data, d.ctypes.data, c.ctypes.data, g.ctypes.data)
        if status:
            raise RuntimeError(f"vs_rnea_coeffs failed with status {status}")
        return d, c, g
