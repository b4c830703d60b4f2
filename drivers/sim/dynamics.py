"""Rigid-body dynamics of a simulated arm: what the motors' torques do to the joints.

Units and frames: joint space, rad, rad/s, rad/s², N·m (load side of the gears; the profile's
limits are load-side too). Gravity is the Pinocchio model's (``model.gravity``, base frame, m/s²).

One :meth:`ArmDynamics.step` of ``dt`` s (fixed, well below the servo period) integrates

    M(q) q̈ = sat(τ_motor) − τ_viscous(q̇) − C(q, q̇) q̇ − g(q) − τ_coulomb

by semi-implicit (symplectic) Euler: q̇ first, then q with the new q̇, so an undamped pendulum keeps
its energy. ``M`` is Pinocchio's CRBA, ``C q̇ + g`` its RNEA at zero acceleration. Each motor torque
saturates at its limit (the profile's torque limit or the drive's 0x6072). A joint whose brake is
engaged does not move: the free joints are solved with its q̈ = 0 (the brake takes whatever torque
that needs). Coulomb friction sticks a free joint whose velocity it would reverse within a step.

An optional point payload (mass, kg; centre of mass in the tool frame, m) is added to the inertia of
the tool frame's parent joint.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from vsgate.errors import RequestError


@dataclass(frozen=True)
class Payload:
    """A point mass at the tool: ``mass`` (kg), ``com`` (m, in the tool frame)."""

    mass: float
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.mass) and self.mass >= 0):
            raise RequestError(f"payload mass {self.mass!r} kg must be a finite number >= 0")
        if len(self.com) != 3 or not np.all(np.isfinite(self.com)):
            raise RequestError(f"payload com {self.com!r} must be 3 finite numbers (m, tool frame)")


def with_payload(model: pin.Model, tool_frame: str, payload: Payload | None) -> pin.Model:
    """A copy of ``model`` with ``payload`` rigidly attached at ``tool_frame``."""
    model = model.copy()
    if payload is None or payload.mass == 0:
        return model
    if not model.existFrame(tool_frame):
        raise RequestError(f"payload: tool frame {tool_frame!r} not in the model")
    frame = model.frames[model.getFrameId(tool_frame)]
    com_in_joint = frame.placement.act(np.asarray(payload.com, dtype=float))
    point = pin.Inertia(float(payload.mass), com_in_joint, np.zeros((3, 3)))
    model.inertias[frame.parentJoint] = model.inertias[frame.parentJoint] + point
    return model


class ArmDynamics:
    """The joints of ``model`` under motor torques (see module docstring).

    ``torque_limits``, ``coulomb``, ``viscous``: per joint (N·m, N·m, N·m·s/rad); ``q0``: initial
    positions (rad), at rest; every brake engaged at power-on.
    """

    def __init__(self, model: pin.Model, torque_limits, q0, *, coulomb=None, viscous=None):
        n = model.nv
        self.model = model
        self.data = model.createData()
        self.torque_limits = self._vector(torque_limits, n, "torque_limits", positive=True)
        self.coulomb = self._vector(np.zeros(n) if coulomb is None else coulomb, n, "coulomb")
        self.viscous = self._vector(np.zeros(n) if viscous is None else viscous, n, "viscous")
        self.q = self._vector(q0, n, "q0", signed=True).copy()
        self.qd = np.zeros(n)
        self.qdd = np.zeros(n)
        self.tau = np.zeros(n)  # motor torque applied in the last step (after saturation), N·m
        self.saturated = np.zeros(n, dtype=bool)  # motor torque at its limit in the last step
        self.brakes = np.ones(n, dtype=bool)
        self._zero = np.zeros(n)

    @staticmethod
    def _vector(v, n: int, name: str, positive: bool = False, signed: bool = False) -> np.ndarray:
        a = np.asarray(v, dtype=float)
        if a.shape != (n,) or not np.all(np.isfinite(a)):
            raise RequestError(f"{name}: expected {n} finite numbers, got {v!r}")
        if positive and not np.all(a > 0):
            raise RequestError(f"{name}: every entry must be > 0, got {list(a)}")
        if not positive and not signed and np.any(a < 0):
            raise RequestError(f"{name}: every entry must be >= 0, got {list(a)}")
        return a

    def gravity(self, q=None) -> np.ndarray:
        """g(q): the joint torques (N·m) that hold the arm at rest at ``q`` (default: where it is)."""
        return pin.computeGeneralizedGravity(self.model, self.data, self.q if q is None else np.asarray(q, float))

    def mass_matrix(self, q=None) -> np.ndarray:
        """M(q) (kg·m², symmetric)."""
        M = pin.crba(self.model, self.data, self.q if q is None else np.asarray(q, float))
        return np.triu(M) + np.triu(M, 1).T

    def step(self, tau_motor, dt: float, damping=None, velocity_ref=None) -> None:
        """Advance ``dt`` s with the motor torques ``tau_motor`` (N·m, saturated here).

        With ``damping`` (N·m·s/rad per joint) and ``velocity_ref`` (rad/s), each motor torque is
        ``tau_motor + damping · (velocity_ref − q̇⁺)`` with q̇⁺ the velocity at the end of the step: the
        proportional term of a velocity loop, integrated implicitly, i.e. as the velocity loop of a drive
        sampled much faster than ``dt`` (stable for any gain; see :mod:`drivers.sim.twin`). A motor whose
        torque would pass its limit is held at the limit and the others solved again."""
        n = len(self.q)
        tau0 = np.asarray(tau_motor, dtype=float)
        k = np.zeros(n) if damping is None else np.asarray(damping, dtype=float)
        ref = np.zeros(n) if velocity_ref is None else np.asarray(velocity_ref, dtype=float)
        free = ~self.brakes
        self.saturated = np.zeros(n, dtype=bool)
        if not free.any():
            self.tau = np.clip(tau0 + k * ref, -self.torque_limits, self.torque_limits)
            self.qd = np.zeros(n)
            self.qdd = np.zeros(n)
            return
        M = self.mass_matrix()
        bias = pin.rnea(self.model, self.data, self.q, self.qd, self._zero)
        qd = self._solve_velocity(M[np.ix_(free, free)], bias[free], tau0[free], k[free], ref[free], free, dt)
        # Coulomb friction: a velocity impulse against the motion that cannot reverse it (stiction)
        dv = self.coulomb / np.diag(M) * dt
        stick = free & (np.abs(qd) <= dv)
        qd = np.where(stick, 0.0, qd - np.sign(qd) * dv)
        qd[~free] = 0.0
        self.qdd = (qd - self.qd) / dt
        self.qd = qd
        self.q = self.q + self.qd * dt

    def _solve_velocity(self, M, bias, tau0, k, ref, free, dt) -> np.ndarray:
        """q̇⁺ of the free joints (see :meth:`step`), with the torques and saturation flags it implies."""
        lim = self.torque_limits[free]
        v = self.qd[free]
        fixed = np.zeros(len(v), dtype=bool)  # motors held at their limit
        held = np.zeros(len(v))
        for _ in range(len(v) + 1):
            kk = np.where(fixed, 0.0, k)
            base = np.where(fixed, held, tau0 + kk * ref)
            A = M + dt * np.diag(kk)
            vp = np.linalg.solve(A, M @ v + dt * (base - self.viscous[free] * v - bias))
            tau = np.where(fixed, held, tau0 + kk * (ref - vp))
            over = ~fixed & (np.abs(tau) > lim)
            if not over.any():
                break
            fixed |= over
            held = np.where(over, np.sign(tau) * lim, held)
        tau_full = np.zeros(len(self.q))
        tau_full[free] = tau
        self.tau = tau_full
        sat = np.zeros(len(self.q), dtype=bool)
        sat[free] = fixed | (np.abs(tau) >= lim)
        self.saturated = sat
        out = np.zeros(len(self.q))
        out[free] = vp
        return out
