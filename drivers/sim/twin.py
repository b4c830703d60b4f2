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
import pinocchio as pin

from drivers.sim import twin_kernel
from drivers.sim.cascade import CspServo, LoopTuning, ServoBank
from drivers.sim.dynamics import ArmDynamics, Payload  # noqa: F401  (Payload: part of TwinOptions)
from drivers.sim.motor import AxisState
from vsgate.errors import RequestError

#: default internal step as a fraction of the servo period (4 ms / 8 = 0.5 ms)
STEPS_PER_PERIOD = 8


@dataclass(frozen=True)
class JointScale:
    """counts = q · counts_per_rad + zero_offset (a joint's drive mapping); joint torque = motor torque ·
    ``gear_ratio``; ``rated_torque`` (N·m at the joint): the drive's built-in rating (1000 per mille of
    0x6072 / 0x6077) when its EDS has no 0x6076 (None: the joint's motor torque limit)."""

    counts_per_rad: float
    zero_offset: float = 0.0
    gear_ratio: float = 1.0
    rated_torque: float | None = None


class ArmTwin:
    """All joints of one arm: dynamics + one :class:`CspServo` each (see module docstring)."""

    def __init__(self, dynamics: ArmDynamics, tunings: Sequence[LoopTuning], scales: Sequence[JointScale],
                 step: float, motor_torque_limits=None, feed_forward_model: pin.Model | None = None):
        n = dynamics.model.nv
        if len(tunings) != n or len(scales) != n:
            raise RequestError(f"twin: {n} joints need {n} loop tunings and scales, got {len(tunings)}, {len(scales)}")
        if not step > 0:
            raise RequestError(f"twin: internal step {step!r} s must be > 0")
        for i, t in enumerate(tunings):
            t.check_step(step, f"joint {i}: ")
        self.dynamics = dynamics
        self.step = float(step)
        if motor_torque_limits is not None:
            dynamics.torque_limits = ArmDynamics._vector(motor_torque_limits, n, "motor_torque_limits", positive=True)
        #: what the motors can give (N·m); the drives' 0x6072 max torque may limit them further
        self.motor_torque_limits = dynamics.torque_limits.copy()
        self.drive_torque_limits = np.full(n, np.inf)
        inertia = np.diag(dynamics.mass_matrix())
        self.servos = [CspServo(t, inertia[i], dynamics.torque_limits[i], dynamics.q[i]) for i, t in enumerate(tunings)]
        #: the rigid-body model the torque feed-forward is computed on (None: each drive's J · a_ff)
        self.ff_model = feed_forward_model
        self._ff_data = None if feed_forward_model is None else feed_forward_model.createData()
        self.scales = list(scales)
        self.time = 0.0
        self._joint_time = np.zeros(n)
        self.saturation_time = np.zeros(n)  # internal steps each motor spent at its torque limit
        self.steps = 0
        # the inner loop in C where it was built (drivers/sim/twin_kernel.py), else numpy
        self._kernel = twin_kernel.StepKernel(self) if twin_kernel.AVAILABLE and n <= twin_kernel.MAX_JOINTS else None

    def axis(self, joint: int) -> "TwinAxis":
        return TwinAxis(self, joint)

    def advance(self, joint: int, dt: float) -> None:
        """Joint ``joint``'s drive has got ``dt`` s further: integrate the arm up to the furthest drive."""
        self._joint_time[joint] += max(0.0, dt)
        target = float(self._joint_time.max())
        d, h = self.dynamics, self.step
        if self.time + 0.5 * h > target:
            return
        use_model = self.ff_model is not None and self.servos[0].tuning.feed_forward
        if self._kernel is not None:
            self._kernel.run(target, use_model)
            return
        bank = ServoBank(self.servos)  # every joint's cascade at once, the servos' state copied in and back
        try:
            while self.time + 0.5 * h <= target:
                ff = self._model_torque_of(bank.demand(), *bank.feed_forward()) if use_model else None
                at_limit = np.where(d.saturated, np.sign(d.tau), 0.0)
                tau0, gain, v_cmd = bank.command(d.q, d.qd, h, ff, at_limit, ~d.brakes)
                d.step(tau0, h, damping=gain, velocity_ref=v_cmd)
                self.saturation_time += d.saturated & ~d.brakes
                self.time += h
                self.steps += 1
        finally:
            bank.scatter()

    def _model_torque_of(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Inverse dynamics of :attr:`ff_model` (N·m) at demands ``q``, ``v``, ``a`` (rad, rad/s, rad/s²)."""
        return pin.rnea(self.ff_model, self._ff_data, q, v, a).copy()

    def model_torque(self, at_rest: bool = False) -> np.ndarray | None:
        """The torque feed-forward (N·m per joint): inverse dynamics of :attr:`ff_model` at the drives'
        demands (position, velocity and acceleration feed-forward; ``at_rest``: zero velocity and
        acceleration). None without a model or with feed-forward off."""
        if self.ff_model is None or not self.servos[0].tuning.feed_forward:
            return None
        q = np.array([s.demand() for s in self.servos])
        if at_rest:
            return pin.computeGeneralizedGravity(self.ff_model, self._ff_data, q).copy()
        va = np.array([s.feed_forward() for s in self.servos])
        return pin.rnea(self.ff_model, self._ff_data, q, va[:, 0], va[:, 1]).copy()

    def limit_torque(self, joint: int, limit: float | None) -> None:
        """The drive's own torque limit (N·m at the joint; 0x6072 max torque), None: none; the motor's
        limit still applies."""
        self.drive_torque_limits[joint] = np.inf if limit is None else max(0.0, float(limit))
        value = min(self.motor_torque_limits[joint], self.drive_torque_limits[joint])
        self.dynamics.torque_limits[joint] = max(value, 1e-9)
        self.servos[joint].torque_limit = self.dynamics.torque_limits[joint]

    @property
    def saturation_seconds(self) -> np.ndarray:
        """Time (s) each motor has spent at its torque limit while released."""
        return self.saturation_time * self.step

    def release(self, joint: int) -> None:
        """Brake off (the drive enables): the cascade starts at the actual position, its integrator
        preloaded with the torque the brake was holding (gravity) less the feed-forward's share of it,
        so the joint does not sag."""
        d = self.dynamics
        if d.brakes[joint]:
            d.brakes[joint] = False
            servo = self.servos[joint]
            servo.reset(d.q[joint])
            ff = self.model_torque(at_rest=True)
            servo.preload(d.gravity()[joint] - (0.0 if ff is None else ff[joint]))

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
        self._rated: float | None = None
        self._stopping = False  # a stop ramp runs (set by decelerate, cleared by track and hold)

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

    @property
    def rated_torque(self) -> float:
        """The rated torque at the joint (N·m): 0x6076 × gear ratio, else the built-in rating."""
        if self._rated is not None:
            return self._rated
        return self.scale.rated_torque or float(self.twin.motor_torque_limits[self.joint])

    def torque_per_mille(self, rated: float) -> float:
        """0x6077 torque actual: the motor torque in per mille of the rated torque (``rated`` is the
        kinematic axis's rated acceleration, unused here)."""
        return 1000.0 * self.twin.dynamics.tau[self.joint] / self.rated_torque

    def limit_torque(self, per_mille: int | None, rated_motor: float | None) -> None:
        """The drive's 0x6072 max torque (per mille; None: the EDS has none) of its rated torque
        (``rated_motor``: 0x6076 in N·m at the motor; None: the built-in rating) limits the motor."""
        self._rated = None if not rated_motor else rated_motor * abs(self.scale.gear_ratio)
        self.twin.limit_torque(self.joint, None if per_mille is None else per_mille / 1000.0 * self.rated_torque)

    def track(self, demand: float, dt: float) -> AxisState:
        """A SYNC in operation enabled: move the arm up to now, then latch ``demand`` (counts) for the next ``dt`` s."""
        self._stopping = False
        self.twin.release(self.joint)
        self.twin.advance(self.joint, dt)
        self.twin.servos[self.joint].latch(self._rad(demand), dt)
        return self.state

    def decelerate(self, deceleration: float, dt: float) -> bool:
        """Quick stop / fault reaction: the demand ramps to rest at ``deceleration`` (counts/s²; ≤ 0:
        at once, and the brake falls), from the joint's actual position and velocity when the stop
        began. True once the demand stands.

        Not from the slope of the last latched segment: that is one period's step between two targets,
        which after SYNCs dropped in a backlog (the drives' process frozen, :mod:`drivers.sim.csp`) is the
        catch-up from the coasted demand to the master's held target, 10 rad/s and more; a ramp from it
        ran the shoulder 8-28 rad away (tools/bench_honest_motion.py ``--case late``)."""
        twin, servo, j = self.twin, self.twin.servos[self.joint], self.joint
        twin.advance(j, dt)
        if deceleration <= 0 or twin.dynamics.brakes[j] or dt <= 0:
            stopped = deceleration <= 0 or twin.dynamics.brakes[j]
            if stopped:
                twin.engage(j)
            return stopped
        if not self._stopping:  # the ramp takes over from how the joint moves now
            self._stopping = True
            servo.restart(twin.dynamics.q[j], twin.dynamics.qd[j])
        slope = servo._slope
        dv = deceleration / abs(self.scale.counts_per_rad) * dt
        new = 0.0 if abs(slope) <= dv else slope - np.sign(slope) * dv
        servo.latch(servo._end + new * dt, dt)
        return new == 0.0

    def hold(self) -> None:
        """Not in operation: the brake holds the joint."""
        self._stopping = False
        self.twin.advance(self.joint, 0.0)
        self.twin.engage(self.joint)


#: torque feed-forward of the twin's drives: the rigid-body model's inverse dynamics at the demands of all
#: joints (what a robot controller feeds forward as 0x60B2 torque offset), or each drive's own J · a_ff
TORQUE_FEED_FORWARD = ("model", "inertia")


@dataclass(frozen=True)
class TwinOptions:
    """What a user may change about the twin: a tool ``payload`` (kg, tool-frame centre of mass; the
    drives' feed-forward model knows it only with ``payload_known``, as when the plan had it too), motor torque limits as a fraction of
    the drives' peak torque (``motor_torque_scale`` × ``joints[i].drive.peak_torque``), the loops' ``tunings`` (one per joint; default the profile's drive
    sections), ``feed_forward`` for all of them and its ``torque_feed_forward`` kind
    (:data:`TORQUE_FEED_FORWARD`), and the internal step (``steps_per_period`` per servo period)."""

    payload: Payload | None = None
    payload_known: bool = False
    motor_torque_scale: float = 1.0
    tunings: tuple[LoopTuning, ...] | None = None
    feed_forward: bool = True
    torque_feed_forward: str = "model"
    steps_per_period: int = STEPS_PER_PERIOD

    def __post_init__(self) -> None:
        if not (isinstance(self.motor_torque_scale, (int, float)) and 0 < self.motor_torque_scale <= 10):
            raise RequestError(f"motor_torque_scale {self.motor_torque_scale!r} must be in (0, 10]")
        if isinstance(self.steps_per_period, bool) or not isinstance(self.steps_per_period, int) \
                or not 1 <= self.steps_per_period <= 1000:
            raise RequestError(f"steps_per_period {self.steps_per_period!r} must be an integer in [1, 1000]")
        if self.torque_feed_forward not in TORQUE_FEED_FORWARD:
            raise RequestError(f"torque_feed_forward {self.torque_feed_forward!r} must be one of "
                               f"{', '.join(TORQUE_FEED_FORWARD)}")


def twin_for_profile(profile, q0, options: TwinOptions | None = None) -> ArmTwin:
    """The twin of ``profile``'s arm (its URDF, gravity, friction, torque limits, drive loop bandwidths)
    standing at ``q0`` (rad)."""
    from dataclasses import replace

    from drivers.sim.dynamics import with_payload

    options = options or TwinOptions()
    model = with_payload(profile.model, profile.tool_frame, options.payload)
    # the motors can give the drive's peak torque (joints[i].drive.peak_torque, above the planning limit `torque`):
    # the drive's 0x6072 is set to it, so the position loop has headroom over a plan at its torque limit
    dynamics = ArmDynamics(model, profile.peak_torque_limits, q0, coulomb=profile.coulomb_friction,
                           viscous=profile.viscous_friction)
    tunings = options.tunings or tuple(LoopTuning.of_drive(m) for m in profile.drives)
    if len(tunings) != profile.dof:
        raise RequestError(f"twin: {profile.dof} joints need {profile.dof} loop tunings, got {len(tunings)}")
    tunings = tuple(replace(t, feed_forward=t.feed_forward and options.feed_forward) for t in tunings)
    scales = [JointScale(m.counts_per_rad, m.zero_offset, m.gear_ratio, float(t))
              for m, t in zip(profile.drives, profile.torque_limits)]
    ff_model = None
    if options.torque_feed_forward == "model":
        ff_model = model if options.payload_known else profile.model
    return ArmTwin(dynamics, tunings, scales, profile.servo_period / options.steps_per_period,
                   motor_torque_limits=profile.peak_torque_limits * options.motor_torque_scale,
                   feed_forward_model=ff_model)
