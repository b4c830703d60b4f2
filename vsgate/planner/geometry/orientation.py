"""Tool orientation along a Cartesian path: fixed, or turned by slerp over part of the path.

An orientation law gives, at path coordinates s (m), the tool rotation R(s) (3×3, base frame), its
angular rate ω(s) = dR/ds as a base-frame vector (rad/m) and ω'(s) (rad/m²): the angular rows of the
twist the IK derivatives need (``ToolKinematics.path_derivatives``).
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin


class FixedOrientation:
    """R(s) = R for every s; ω = ω' = 0."""

    def __init__(self, rotation: np.ndarray):
        self.rotation = np.asarray(rotation, dtype=float)

    def at(self, ss: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(ss)
        return np.broadcast_to(self.rotation, (n, 3, 3)), np.zeros((n, 3)), np.zeros((n, 3))

    def end(self) -> np.ndarray:
        return self.rotation


def smoothstep(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """σ(t) = 10t³ − 15t⁴ + 6t⁵ on [0, 1] (clipped outside) with σ', σ''; both vanish at 0 and 1."""
    t = np.clip(t, 0.0, 1.0)
    return (t ** 3 * (10 - 15 * t + 6 * t * t), 30 * t * t * (1 - t) ** 2, 60 * t * (1 - t) * (1 - 2 * t))


class SlerpOrientation:
    """From R0 to R1 along the shortest rotation (slerp) while s runs over [s0, s1]; R0 before, R1 after.

    The slerp parameter follows :func:`smoothstep` of (s − s0)/(s1 − s0) rather than a straight ramp, so
    ω and ω' are zero at s0 and s1: where a move meets a blend or an exact stop the tool's angular rate
    (and so q', q'') is continuous. R(s) = R0·Exp(a·θ·σ), a the unit axis in the R0 frame, θ the angle.
    """

    def __init__(self, r0: np.ndarray, r1: np.ndarray, s0: float, s1: float):
        if not s1 > s0:
            raise ValueError(f"slerp interval must be non-empty, got [{s0}, {s1}]")
        self.r0, self.r1, self.s0, self.s1 = np.asarray(r0, float), np.asarray(r1, float), float(s0), float(s1)
        rotvec = pin.log3(self.r0.T @ self.r1)
        self.angle = float(np.linalg.norm(rotvec))
        self.axis = rotvec / self.angle if self.angle > 1e-12 else np.array([0.0, 0.0, 1.0])
        self.axis_base = self.r0 @ self.axis  # Exp(aθ) fixes a, so the base-frame axis is constant
        self.breaks = (self.s0, self.s1)  # σ‴ jumps here: the IK samples belong on them

    def at(self, ss: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        width = self.s1 - self.s0
        sig, dsig, ddsig = smoothstep((np.asarray(ss, float) - self.s0) / width)
        rots = np.array([self.r0 @ pin.exp3(self.axis * (self.angle * g)) for g in sig])
        omega = np.outer(dsig * self.angle / width, self.axis_base)
        domega = np.outer(ddsig * self.angle / (width * width), self.axis_base)
        return rots, omega, domega

    def end(self) -> np.ndarray:
        return self.r1
