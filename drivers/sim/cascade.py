"""The control loops of one simulated CSP servo drive: interpolator → position loop → velocity loop → torque.

Units: rad, rad/s, rad/s², N·m at the joint (load side); s. The drive's counts are converted at the
object dictionary boundary (:mod:`drivers.sim.twin`), not here.

Interpolator (CiA 402 CSP)
    At each SYNC the latched target 0x607A becomes the end of a straight segment from the previous
    target, covered over the interpolation period 0x60C2: the position demand (0x6062, the reference of
    0x60F4) reaches each target one period after it was latched. The feed-forward estimates the smooth
    motion through the targets from the last three segments: the slope of a segment is the velocity at
    its middle, the change of slope over one period the acceleration at its start, so within a segment
    (``e`` s into it, period T) v_ff = slope + a_ff · (e − T/2) and a_ff = the change of slope / T.
Position loop
    P: v_cmd = v_ff + K_p (p_demand − p), K_p = 2π · ``position_bandwidth_hz``.
Velocity loop
    PI on the actual velocity: τ = τ_ff + K_v (e_v + ω_i ∫e_v), K_v = J · 2π · ``velocity_bandwidth_hz``
    with J the joint's inertia estimate (kg·m², the mass matrix diagonal at power-on), ω_i = K_v's
    zero at ``velocity_bandwidth_hz`` / 4. The integrator holds while the torque is saturated in
    its direction (anti-windup). With K_p ≪ K_v / J the position loop closes at about its bandwidth.
    :meth:`CspServo.command` hands the terms to the arm, which closes the proportional term implicitly
    (the velocity loop of a real drive runs at 8-16 kHz, far faster than the twin's internal step; the
    coupled arm's fast modes, up to ~20 × the designed bandwidth on the UR10, would otherwise make an
    explicit step unstable); :meth:`CspServo.torque` is the explicit loop for one isolated joint.
Torque feed-forward τ_ff
    J · a_ff by default (the drive's own inertia estimate); :class:`drivers.sim.twin.ArmTwin` passes the
    rigid-body model's torque for the demands of all joints instead (the torque offset 0x60B2 a robot
    controller feeds forward in CSP, computed from the setpoints, never from the actual motion).

``feed_forward`` False drops v_ff and τ_ff (a pure cascade: steady following error v / K_p).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vsgate.errors import RequestError
from vsgate.profile import POSITION_BANDWIDTH_HZ, VELOCITY_BANDWIDTH_HZ, DriveMapping


@dataclass(frozen=True)
class LoopTuning:
    """Bandwidths (Hz) of one drive's loops and whether it feeds the setpoint's derivatives forward."""

    position_bandwidth_hz: float = POSITION_BANDWIDTH_HZ
    velocity_bandwidth_hz: float = VELOCITY_BANDWIDTH_HZ
    feed_forward: bool = True

    def __post_init__(self) -> None:
        for key in ("position_bandwidth_hz", "velocity_bandwidth_hz"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise RequestError(f"{key}: {v!r} must be a number > 0 (Hz)")
        if self.position_bandwidth_hz * 2 > self.velocity_bandwidth_hz:
            raise RequestError(f"position_bandwidth_hz {self.position_bandwidth_hz} must be at most half of "
                               f"velocity_bandwidth_hz {self.velocity_bandwidth_hz} (the cascade needs an inner "
                               f"loop faster than the outer one)")

    @classmethod
    def of_drive(cls, mapping: DriveMapping, feed_forward: bool = True) -> "LoopTuning":
        """The bandwidths of a profile's ``joints[i].drive`` section."""
        return cls(mapping.position_bandwidth_hz, mapping.velocity_bandwidth_hz, feed_forward)

    def check_step(self, step: float, where: str = "") -> None:
        """Refuse bandwidths the twin's internal ``step`` (s) cannot resolve. The velocity loop's
        proportional term is integrated implicitly (stable for any gain, :mod:`drivers.sim.dynamics`);
        the position loop and the velocity integrator are explicit: 2π · f_p · step < 1/2 and
        2π · f_v / 4 · step < 0.8."""
        if 2.0 * math.pi * self.position_bandwidth_hz * step >= 0.5:
            raise RequestError(f"{where}position_bandwidth_hz {self.position_bandwidth_hz} is too high for the "
                               f"twin's internal step {step * 1e3:g} ms (below {0.25 / (math.pi * step):.0f} Hz; "
                               f"raise the steps per servo period)")
        # the velocity integrator (ω_i = 2π·f_v/4) is explicit too: beyond ω_i·step ≈ 1 it rings and
        # bang-bangs at the torque limit (1500 Hz at 0.5 ms did; 1000 Hz settles)
        if 2.0 * math.pi * self.velocity_bandwidth_hz / 4.0 * step >= 0.8:
            raise RequestError(f"{where}velocity_bandwidth_hz {self.velocity_bandwidth_hz} is too high for the "
                               f"twin's internal step {step * 1e3:g} ms (below {1.6 / (math.pi * step):.0f} Hz; "
                               f"raise the steps per servo period)")


class CspServo:
    """One joint's interpolator and cascade (see module docstring)."""

    def __init__(self, tuning: LoopTuning, inertia: float, torque_limit: float, position: float):
        if not inertia > 0:
            raise RequestError(f"inertia estimate {inertia!r} kg·m² must be > 0")
        self.tuning = tuning
        self.inertia = float(inertia)
        self.torque_limit = float(torque_limit)
        self.kp = 2.0 * math.pi * tuning.position_bandwidth_hz
        self.kv = self.inertia * 2.0 * math.pi * tuning.velocity_bandwidth_hz
        self.wi = 2.0 * math.pi * tuning.velocity_bandwidth_hz / 4.0
        self.reset(position)

    def reset(self, position: float) -> None:
        """Demand at ``position``, at rest, integrator empty (on enable / after a stop)."""
        self._start = self._end = float(position)
        self._period = 0.0
        self._elapsed = 0.0
        self._slope = 0.0
        self._accel = 0.0
        self._integral = 0.0
        self._at_limit = 0

    def preload(self, torque: float) -> None:
        """Fill the integrator so that the loop at rest, without error, commands ``torque`` (N·m)."""
        self._integral = float(torque) / (self.kv * self.wi)

    def restart(self, position: float, velocity: float) -> None:
        """The demand taken over at ``position`` (rad), moving at ``velocity`` (rad/s), at rest in no segment:
        where a stop ramp starts (from the joint's actual motion). The integrator keeps the torque it
        holds, so the load stays carried."""
        self._start = self._end = float(position)
        self._slope = float(velocity)
        self._accel = 0.0
        self._period = self._elapsed = 0.0

    def latch(self, target: float, period: float) -> None:
        """A new target (rad) at a SYNC: the next segment runs from the current demand end to it."""
        start = self._end
        slope = (float(target) - start) / period
        self._accel = (slope - self._slope) / period
        self._start, self._end, self._slope = start, float(target), slope
        self._period, self._elapsed = period, 0.0

    @property
    def moving(self) -> bool:
        return self._period > 0 and self._elapsed < self._period

    def demand(self) -> float:
        """Interpolated position demand (rad) now (0x6062 / the reference of 0x60F4)."""
        if not self.moving:
            return self._end
        return self._start + self._slope * self._elapsed

    def feed_forward(self) -> tuple[float, float]:
        """(velocity, acceleration) of the smooth motion through the targets now (rad/s, rad/s²);
        (0, 0) between motions and without feed-forward."""
        if not (self.moving and self.tuning.feed_forward):
            return 0.0, 0.0
        return self._slope + self._accel * (self._elapsed - 0.5 * self._period), self._accel

    def command(self, position: float, velocity: float, dt: float, torque_ff: float | None = None,
                saturated: int = 0) -> tuple[float, float, float]:
        """The velocity loop's terms for the actual ``position``/``velocity``: (τ₀, K_v, v_cmd) with the
        motor torque τ = τ₀ + K_v (v_cmd − velocity) (N·m, N·m·s/rad, rad/s); advances the demand ``dt`` s
        and the integrator, which holds while the motor is at its limit in the error's direction
        (``saturated``: +1 / −1 at the upper / lower limit in the last step, 0 not). ``torque_ff``: the
        model's feed-forward torque (N·m; None: J · a_ff from the inertia estimate)."""
        v_ff, a_ff = self.feed_forward()
        if torque_ff is None or not self.tuning.feed_forward:
            torque_ff = self.inertia * a_ff
        v_cmd = v_ff + self.kp * (self.demand() - position)
        tau0 = torque_ff + self.kv * self.wi * self._integral
        e_v = v_cmd - velocity
        if not ((saturated > 0 and e_v > 0) or (saturated < 0 and e_v < 0)):
            self._integral += e_v * dt
        self._elapsed += dt
        return tau0, self.kv, v_cmd

    def torque(self, position: float, velocity: float, dt: float, torque_ff: float | None = None) -> float:
        """Torque command (N·m) of a loop sampled every ``dt`` s (explicit: the velocity at the start of the
        step), saturated at :attr:`torque_limit`; advances the demand ``dt`` s. The integrator holds when
        the previous command was at the limit in the error's direction."""
        limit = self.torque_limit
        tau0, kv, v_cmd = self.command(position, velocity, dt, torque_ff, self._at_limit)
        tau = tau0 + kv * (v_cmd - velocity)
        self._at_limit = 1 if tau >= limit else -1 if tau <= -limit else 0
        return max(-limit, min(limit, tau))


class ServoBank:
    """The cascades of every joint of an arm as arrays, for the twin's inner loop (one set of numpy
    operations per internal step instead of one Python call per joint).

    :meth:`gather` copies the state of the :class:`CspServo` objects in, :meth:`scatter` writes it back;
    in between, :meth:`demand`, :meth:`feed_forward` and :meth:`command` do for all joints, element by
    element, exactly the arithmetic of the scalar methods (same operations in the same order), so the twin
    gives the same numbers either way. Units as :class:`CspServo`.
    """

    def __init__(self, servos: list[CspServo]):
        self.servos = servos
        self.kp = np.array([s.kp for s in servos])
        self.kv = np.array([s.kv for s in servos])
        self.kv_wi = np.array([s.kv * s.wi for s in servos])
        self.inertia = np.array([s.inertia for s in servos])
        self.ff = np.array([s.tuning.feed_forward for s in servos], dtype=bool)
        self.gather()

    def gather(self) -> None:
        """The servos' interpolator and integrator state into the arrays."""
        state = np.array([(s._start, s._end, s._period, s._elapsed, s._slope, s._accel, s._integral)
                          for s in self.servos])
        self.start, self.end, self.period, self.elapsed, self.slope, self.accel, self.integral = state.T.copy()

    def scatter(self) -> None:
        """The arrays back into the servos (what advanced: elapsed time and integrators)."""
        for i, s in enumerate(self.servos):
            s._elapsed = float(self.elapsed[i])
            s._integral = float(self.integral[i])

    def moving(self) -> np.ndarray:
        return (self.period > 0) & (self.elapsed < self.period)

    def demand(self) -> np.ndarray:
        """Every joint's interpolated position demand (rad), as :meth:`CspServo.demand`."""
        return np.where(self.moving(), self.start + self.slope * self.elapsed, self.end)

    def feed_forward(self) -> tuple[np.ndarray, np.ndarray]:
        """(velocity, acceleration) feed-forward of every joint, as :meth:`CspServo.feed_forward`."""
        on = self.moving() & self.ff
        v = np.where(on, self.slope + self.accel * (self.elapsed - 0.5 * self.period), 0.0)
        return v, np.where(on, self.accel, 0.0)

    def command(self, position: np.ndarray, velocity: np.ndarray, dt: float, torque_ff: np.ndarray | None,
                saturated: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`CspServo.command` for the ``active`` joints (the others: zeros, state untouched)."""
        demand = self.demand()
        v_ff, a_ff = self.feed_forward()
        own = self.inertia * a_ff
        tff = own if torque_ff is None else np.where(self.ff, torque_ff, own)
        v_cmd = v_ff + self.kp * (demand - position)
        tau0 = tff + self.kv_wi * self.integral
        e_v = v_cmd - velocity
        hold = ((saturated > 0) & (e_v > 0)) | ((saturated < 0) & (e_v < 0))
        self.integral = np.where(active & ~hold, self.integral + e_v * dt, self.integral)
        self.elapsed = np.where(active, self.elapsed + dt, self.elapsed)
        zero = np.zeros(len(self.kp))
        return np.where(active, tau0, zero), np.where(active, self.kv, zero), np.where(active, v_cmd, zero)
