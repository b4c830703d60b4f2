"""The control loops of one simulated CSP servo drive: interpolator → position loop → velocity loop → torque.

Units: rad, rad/s, rad/s², N·m at the joint (load side); s. The drive's counts are converted at the
object dictionary boundary (:mod:`drivers.sim.twin`), not here.

Interpolator (CiA 402 CSP)
    At each SYNC the latched target 0x607A becomes the end of a straight segment from the previous
    target, covered over the interpolation period 0x60C2: the position demand reaches each target one
    period after it was latched. Velocity feed-forward is the segment's slope; acceleration
    feed-forward the change of slope between the last two segments over one period.
Position loop
    P: v_cmd = v_ff + K_p (p_demand − p), K_p = 2π · ``position_bandwidth_hz``.
Velocity loop
    PI on the actual velocity: τ = J a_ff + K_v (e_v + ω_i ∫e_v), K_v = J · 2π · ``velocity_bandwidth_hz``
    with J the joint's inertia estimate (kg·m², the mass matrix diagonal at power-on), ω_i = K_v's
    zero at ``velocity_bandwidth_hz`` / 4. The integrator holds while the torque is saturated in
    its direction (anti-windup). With K_p ≪ K_v / J the position loop closes at about its bandwidth.

``feed_forward`` False drops v_ff and a_ff (a pure cascade: steady following error v / K_p).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from vsgate.errors import RequestError


@dataclass(frozen=True)
class LoopTuning:
    """Bandwidths (Hz) of one drive's loops and whether it feeds the setpoint's derivatives forward."""

    position_bandwidth_hz: float = 15.0
    velocity_bandwidth_hz: float = 80.0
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

    def latch(self, target: float, period: float) -> None:
        """A new target (rad) at a SYNC: the next segment runs from the current demand end to it."""
        start = self._end
        slope = (float(target) - start) / period
        self._accel = (slope - self._slope) / period
        self._start, self._end, self._slope = start, float(target), slope
        self._period, self._elapsed = period, 0.0

    def demand(self) -> float:
        """Interpolated position demand (rad) now (0x6062 / the reference of 0x60F4)."""
        if self._period <= 0 or self._elapsed >= self._period:
            return self._end
        return self._start + self._slope * self._elapsed

    def torque(self, position: float, velocity: float, dt: float) -> float:
        """Torque command (N·m) for the actual ``position``/``velocity``; advances the demand ``dt`` s."""
        moving = self._period > 0 and self._elapsed < self._period
        v_ff = self._slope if moving and self.tuning.feed_forward else 0.0
        a_ff = self._accel if moving and self.tuning.feed_forward else 0.0
        v_cmd = v_ff + self.kp * (self.demand() - position)
        e_v = v_cmd - velocity
        tau = self.inertia * a_ff + self.kv * (e_v + self.wi * self._integral)
        limit = self.torque_limit
        if not ((tau >= limit and e_v > 0) or (tau <= -limit and e_v < 0)):
            self._integral += e_v * dt
        self._elapsed += dt
        return max(-limit, min(limit, tau))
