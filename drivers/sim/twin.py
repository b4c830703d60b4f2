"""The physical twin of an arm: its rigid-body dynamics (:mod:`drivers.sim.dynamics`) driven by one CSP
servo cascade per joint (:mod:`drivers.sim.cascade`), behind the axis interface the simulated drives'
CSP cycle uses (:class:`TwinAxis`, like :class:`drivers.sim.motor.TrackingAxis`).

Time: every joint's drive says how far it has got (one interpolation period per SYNC, or the time
since the last motion when SYNCs stopped); :class:`ArmTwin` integrates all joints together up to the
furthest of them in fixed steps of ``step`` s. The first drive to answer SYNC k thus moves the arm over
the period before it, with every joint's segment latched at SYNC k − 1, and every drive reads the arm
at t_k: what a real arm behind six drives on one SYNC does.

Units: rad, rad/s, N·m inside; counts, counts/s, counts/s² at the axis interface (``counts_per_rad``,
``zero_offset`` of each joint's drive mapping).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from drivers.sim.cascade import CspServo, LoopTuning
from drivers.sim.dynamics import ArmDynamics, Payload  # noqa: F401  (Payload: part of TwinOptions)
from drivers.sim.motor import AxisState
from vsgate.errors import RequestError

#: default internal step as a fraction of the servo period (4 ms / 8 = 0.5 ms)
STEPS_PER_PERIOD = 8


@dataclass(frozen=True)
class JointScale:
    """counts = q · counts_per_rad + zero_offset (a joint's drive mapping)."""

    counts_per_rad: float
    zero_offset: float = 0.0


class ArmTwin:
    """All joints of one arm: dynamics + one :class:`CspServo` each (see module docstring)."""

    def __init__(self, dynamics: ArmDynamics, tunings: Sequence[LoopTuning], scales: Sequence[JointScale],
                 step: float, motor_torque_limits=None):
        n = dynamics.model.nv
        if len(tunings) != n or len(scales) != n:
            raise RequestError(f"twin: {n} joints need {n} loop tunings and scales, got {len(tunings)}, {len(scales)}")
        if not step > 0:
            raise RequestError(f"twin: internal step {step!r} s must be > 0")
        self.dynamics = dynamics
        self.step = float(step)
        if motor_torque_limits is not None:
            dynamics.torque_limits = ArmDynamics._vector(motor_torque_limits, n, "motor_torque_limits", positive=True)
        inertia = np.diag(dynamics.mass_matrix())
        self.servos = [CspServo(t, inertia[i], dynamics.torque_limits[i], dynamics.q[i]) for i, t in enumerate(tunings)]
        self.scales = list(scales)
        self.time = 0.0
        self._joint_time = np.zeros(n)
        self.saturation_time = np.zeros(n)  # s each motor spent at its torque limit
        self.steps = 0

    def axis(self, joint: int) -> "TwinAxis":
        return TwinAxis(self, joint)

    def advance(self, joint: int, dt: float) -> None:
        """Joint ``joint``'s drive has got ``dt`` s further: integrate the arm up to the furthest drive."""
        self._joint_time[joint] += max(0.0, dt)
        target = float(self._joint_time.max())
        d, h = self.dynamics, self.step
        tau = np.zeros(len(self.servos))
        while self.time + 0.5 * h <= target:
            for i, servo in enumerate(self.servos):
                tau[i] = 0.0 if d.brakes[i] else servo.torque(d.q[i], d.qd[i], h)
            d.step(tau, h)
            self.saturation_time += d.saturated & ~d.brakes
            self.time += h
            self.steps += 1

    @property
    def saturation_seconds(self) -> np.ndarray:
        """Time (s) each motor has spent at its torque limit while released."""
        return self.saturation_time * self.step

    def release(self, joint: int) -> None:
        """Brake off (the drive enables): the cascade starts at the actual position, its integrator
        preloaded with the torque the brake was holding (gravity), so the joint does not sag."""
        d = self.dynamics
        if d.brakes[joint]:
            d.brakes[joint] = False
            servo = self.servos[joint]
            servo.reset(d.q[joint])
            servo._integral = d.gravity()[joint] / (servo.kv * servo.wi)

    def engage(self, joint: int) -> None:
        """Brake on: the joint stands where it is."""
        d = self.dynamics
        d.brakes[joint] = True
        d.qd[joint] = 0.0


class TwinAxis:
    """One joint of an :class:`ArmTwin` with the interface of :class:`~drivers.sim.motor.TrackingAxis`."""

    def __init__(self, twin: ArmTwin, joint: int):
        self.twin = twin
        self.joint = joint
        self.scale = twin.scales[joint]

    def _counts(self, q: float) -> float:
        return q * self.scale.counts_per_rad + self.scale.zero_offset

    def _rad(self, counts: float) -> float:
        return (counts - self.scale.zero_offset) / self.scale.counts_per_rad

    @property
    def state(self) -> AxisState:
        d, j, k = self.twin.dynamics, self.joint, self.scale.counts_per_rad
        return AxisState(self._counts(d.q[j]), d.qd[j] * k, d.qdd[j] * k)

    def interpolated_demand(self, latched: float) -> float:
        """The servo's interpolated position demand now (counts): the reference of 0x60F4 / 0x6062."""
        if self.twin.dynamics.brakes[self.joint]:
            return latched
        return self._counts(self.twin.servos[self.joint].demand())

    def torque_per_mille(self, rated: float) -> float:
        """0x6077 torque actual: the motor torque in per mille of the joint's torque limit."""
        d = self.twin.dynamics
        return 1000.0 * d.tau[self.joint] / d.torque_limits[self.joint]

    def track(self, demand: float, dt: float) -> AxisState:
        """A SYNC in operation enabled: move the arm up to now, then latch ``demand`` (counts) for the next ``dt`` s."""
        self.twin.release(self.joint)
        self.twin.advance(self.joint, dt)
        self.twin.servos[self.joint].latch(self._rad(demand), dt)
        return self.state

    def decelerate(self, deceleration: float, dt: float) -> bool:
        """Quick stop / fault reaction: the demand ramps to rest at ``deceleration`` (counts/s²; ≤ 0:
        at once, and the brake falls). True once the demand stands."""
        twin, servo = self.twin, self.twin.servos[self.joint]
        twin.advance(self.joint, dt)
        if deceleration <= 0 or twin.dynamics.brakes[self.joint] or dt <= 0:
            stopped = deceleration <= 0 or twin.dynamics.brakes[self.joint]
            if stopped:
                twin.engage(self.joint)
            return stopped
        slope = servo._slope
        dv = deceleration / abs(self.scale.counts_per_rad) * dt
        new = 0.0 if abs(slope) <= dv else slope - np.sign(slope) * dv
        servo.latch(servo._end + new * dt, dt)
        return new == 0.0

    def hold(self) -> None:
        """Not in operation: the brake holds the joint."""
        self.twin.advance(self.joint, 0.0)
        self.twin.engage(self.joint)


@dataclass(frozen=True)
class TwinOptions:
    """What a user may change about the twin: a tool ``payload`` (kg, tool-frame centre of mass),
    motor torque limits as a fraction of the profile's (``motor_torque_scale``), the loops'
    ``tunings`` (one per joint; default :class:`LoopTuning`), ``feed_forward`` for all of them, and
    the internal step (``steps_per_period`` per servo period)."""

    payload: Payload | None = None
    motor_torque_scale: float = 1.0
    tunings: tuple[LoopTuning, ...] | None = None
    feed_forward: bool = True
    steps_per_period: int = STEPS_PER_PERIOD

    def __post_init__(self) -> None:
        if not (isinstance(self.motor_torque_scale, (int, float)) and 0 < self.motor_torque_scale <= 10):
            raise RequestError(f"motor_torque_scale {self.motor_torque_scale!r} must be in (0, 10]")
        if isinstance(self.steps_per_period, bool) or not isinstance(self.steps_per_period, int) \
                or not 1 <= self.steps_per_period <= 1000:
            raise RequestError(f"steps_per_period {self.steps_per_period!r} must be an integer in [1, 1000]")


def twin_for_profile(profile, q0, options: TwinOptions | None = None) -> ArmTwin:
    """The twin of ``profile``'s arm (its URDF, gravity, friction, torque limits) standing at ``q0`` (rad)."""
    from dataclasses import replace

    from drivers.sim.dynamics import with_payload

    options = options or TwinOptions()
    model = with_payload(profile.model, profile.tool_frame, options.payload)
    dynamics = ArmDynamics(model, profile.torque_limits, q0, coulomb=profile.coulomb_friction,
                           viscous=profile.viscous_friction)
    tunings = options.tunings or tuple(LoopTuning() for _ in range(profile.dof))
    if len(tunings) != profile.dof:
        raise RequestError(f"twin: {profile.dof} joints need {profile.dof} loop tunings, got {len(tunings)}")
    tunings = tuple(replace(t, feed_forward=t.feed_forward and options.feed_forward) for t in tunings)
    scales = [JointScale(m.counts_per_rad, m.zero_offset) for m in profile.drives]
    return ArmTwin(dynamics, tunings, scales, profile.servo_period / options.steps_per_period,
                   motor_torque_limits=profile.torque_limits * options.motor_torque_scale)
