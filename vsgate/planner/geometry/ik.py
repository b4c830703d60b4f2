"""Inverse kinematics of one tool frame with Pinocchio, and exact path derivatives from the Jacobian.

Frames and units: poses are of the profile's ``tool_frame`` in the robot base frame (the URDF root),
positions in metres, angles in rad. Jacobians are Pinocchio frame Jacobians in ``LOCAL_WORLD_ALIGNED``:
origin at the tool point, axes of the base frame, rows (v_x, v_y, v_z, ω_x, ω_y, ω_z), so that
``J q̇ = (ṗ, ω)`` with ṗ the velocity of the tool point (m/s) and ω the angular velocity (rad/s).

Singularity measure: σ_min, the smallest singular value of that 6×6 Jacobian (linear rows in m/rad,
angular rows in rad/rad). Near a singularity ‖q̇‖ ≤ ‖(ṗ, ω)‖ / σ_min blows up; the default threshold
:data:`MIN_SINGULAR_VALUE` = 0.02 allows at most 50 rad of joint motion per metre of tool path, which at
0.1 m/s tool speed is already 5 rad/s, beyond every joint's velocity limit in the shipped profiles.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

#: default singularity threshold on σ_min of the LOCAL_WORLD_ALIGNED tool Jacobian (see module docstring)
MIN_SINGULAR_VALUE = 0.02


@dataclass(frozen=True)
class IKOptions:
    """Newton / damped-least-squares settings.

    position_tolerance: converged when the tool point is within this distance of the target (m).
    orientation_tolerance: ... and the rotation error ‖log3(Rᵀ R_target)‖ is below this (rad).
    max_iterations: Newton iterations per pose before giving up.
    max_step: largest joint change per iteration, ∞-norm (rad); longer steps are scaled down.
    damping: Levenberg–Marquardt damping λ = damping · ‖e‖² (vanishes at convergence, so the
        final iterations are plain Gauss–Newton with quadratic convergence).
    min_singular_value: singularity threshold on σ_min (see module docstring).
    """

    position_tolerance: float = 1e-10
    orientation_tolerance: float = 1e-10
    max_iterations: int = 100
    max_step: float = 0.5
    damping: float = 1e-3
    min_singular_value: float = MIN_SINGULAR_VALUE


@dataclass(frozen=True)
class IKResult:
    """Outcome of :meth:`ToolKinematics.solve`. Errors are measured at the returned ``q``."""

    q: np.ndarray  # (dof,) rad
    converged: bool
    iterations: int
    position_error: float  # m
    orientation_error: float  # rad


class ToolKinematics:
    """Forward/inverse kinematics of ``tool_frame`` of a Pinocchio model (owns its own ``pin.Data``)."""

    def __init__(self, model: pin.Model, tool_frame: str):
        if not model.existFrame(tool_frame):
            raise ValueError(f"frame {tool_frame!r} not in the model")
        self.model = model
        self.data = model.createData()
        self.frame_id = model.getFrameId(tool_frame)

    # ------------------------------------------------------------------ forward
    def pose(self, q: np.ndarray) -> pin.SE3:
        """Tool pose in the base frame at joint angles q (rad)."""
        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return pin.updateFramePlacement(self.model, self.data, self.frame_id).copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """6×dof LOCAL_WORLD_ALIGNED tool Jacobian at q (m/rad, rad/rad)."""
        return pin.computeFrameJacobian(self.model, self.data, np.asarray(q, dtype=float), self.frame_id,
                                        pin.LOCAL_WORLD_ALIGNED)

    def min_singular_value(self, q: np.ndarray) -> float:
        return float(np.linalg.svd(self.jacobian(q), compute_uv=False)[-1])

    # ------------------------------------------------------------------ inverse
    def solve(self, target: pin.SE3, seed: np.ndarray, options: IKOptions = IKOptions()) -> IKResult:
        """Joint angles placing the tool at ``target`` (base frame), by damped Newton from ``seed``.

        Error e = log6(M(q)⁻¹ M_target) (local tool frame); its Jacobian is −Jlog6(M_target⁻¹ M(q)) J_local;
        step Δq = −Jₑᵀ (Jₑ Jₑᵀ + λ I)⁻¹ e with λ = damping·‖e‖², limited to ``max_step``.
        Stays on the branch of the seed when the seed is close (no joint wrapping, no branch search).
        """
        model, data, fid = self.model, self.data, self.frame_id
        q = np.array(seed, dtype=float)
        iterations = 0
        while True:
            pin.forwardKinematics(model, data, q)
            current = pin.updateFramePlacement(model, data, fid)
            i_m_d = current.actInv(target)
            pos_err = float(np.linalg.norm(target.translation - current.translation))
            rot_err = float(np.linalg.norm(pin.log3(current.rotation.T @ target.rotation)))
            if pos_err <= options.position_tolerance and rot_err <= options.orientation_tolerance:
                return IKResult(q, True, iterations, pos_err, rot_err)
            if iterations >= options.max_iterations:
                return IKResult(q, False, iterations, pos_err, rot_err)
            err = pin.log6(i_m_d).vector
            j_local = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
            j_err = -pin.Jlog6(i_m_d.inverse()) @ j_local
            lam = options.damping * float(err @ err)
            step = -j_err.T @ np.linalg.solve(j_err @ j_err.T + lam * np.eye(6), err)
            biggest = float(np.max(np.abs(step)))
            if biggest > options.max_step:
                step *= options.max_step / biggest
            q = q + step
            iterations += 1

    # ------------------------------------------------------------------ path derivatives
    def path_derivatives(self, q: np.ndarray, twist: np.ndarray, twist_rate: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact q'(s), q''(s) of a tool path at a solved configuration q.

        twist = (p'(s), ω(s)) and twist_rate = (p''(s), ω'(s)) in the base frame, per unit path coordinate
        (for a Cartesian path in metres: p' is dimensionless, p'' in 1/m, ω in rad/m). Solves
        J q' = twist and J q'' = twist_rate − J̇ q', where J̇ q' is the classical tool acceleration at
        velocity q' and zero joint acceleration (``pin.getFrameClassicalAcceleration``).
        Returns (q', q'', singular values of J, descending).
        """
        model, data, fid = self.model, self.data, self.frame_id
        jac = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        sigma = np.linalg.svd(jac, compute_uv=False)
        dq = np.linalg.solve(jac, twist)
        pin.forwardKinematics(model, data, q, dq, np.zeros(model.nv))
        drift = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED).vector
        ddq = np.linalg.solve(jac, twist_rate - drift)
        return dq, ddq, sigma
