"""Motor + position loop model of a simulated servo axis, in drive units.

Units: position in counts, velocity in counts/s, acceleration in counts/s²,
time in s. All in the drive's own (motor-side) frame.

Tracking (cyclic synchronous position): the axis is a critically damped
second-order loop around the demand ``r`` held constant over one step
(zero-order hold of the latched target),

    ẍ = ω² (r − x) − 2 ω ẋ,

integrated exactly over the step, so it is stable for any ω·dt. Actual
position trails a ramping demand by 2·v/ω at steady velocity v, with no
overshoot for a step.

Stopping (quick stop, fault reaction): constant deceleration to standstill,
ignoring the demand.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class AxisState:
    """Position (counts), velocity (counts/s), last acceleration (counts/s²)."""

    position: float
    velocity: float = 0.0
    acceleration: float = 0.0


class TrackingAxis:
    """A critically damped position loop with natural frequency ``omega`` (rad/s)."""

    def __init__(self, position: float, omega: float):
        if not omega > 0:
            raise ValueError(f"tracking natural frequency must be > 0 rad/s, got {omega}")
        self.omega = float(omega)
        self.state = AxisState(float(position))

    def track(self, demand: float, dt: float) -> AxisState:
        """Advance ``dt`` seconds towards a constant ``demand`` (counts)."""
        if dt <= 0:
            return self.state
        w = self.omega
        e0 = self.state.position - demand
        v0 = self.state.velocity
        b = v0 + w * e0
        decay = math.exp(-w * dt)
        e1 = (e0 + b * dt) * decay
        v1 = (v0 - w * b * dt) * decay
        self.state = AxisState(demand + e1, v1, -w * w * e1 - 2.0 * w * v1)
        return self.state

    def decelerate(self, deceleration: float, dt: float) -> bool:
        """Ramp the velocity towards 0 at ``deceleration`` (counts/s²) for ``dt`` s.

        Returns True once the axis is at standstill. A deceleration of 0 or less
        stops the axis at once (used for "disable drive function").
        """
        v = self.state.velocity
        if v == 0.0:
            self.state = AxisState(self.state.position, 0.0, 0.0)
            return True
        if deceleration <= 0:
            self.state = AxisState(self.state.position, 0.0, 0.0)
            return True
        if dt <= 0:
            return False
        sign = 1.0 if v > 0 else -1.0
        t_stop = abs(v) / deceleration
        if t_stop <= dt:
            x = self.state.position + v * t_stop - sign * 0.5 * deceleration * t_stop * t_stop
            self.state = AxisState(x, 0.0, -sign * deceleration)
            return True
        x = self.state.position + v * dt - sign * 0.5 * deceleration * dt * dt
        self.state = AxisState(x, v - sign * deceleration * dt, -sign * deceleration)
        return False

    def interpolated_demand(self, latched: float) -> float:
        """The position demand (counts) the following error is measured from: the latched target
        (this model holds it over the period)."""
        return latched

    def torque_per_mille(self, rated_acceleration: float) -> float:
        """0x6077: the acceleration in per mille of the rated one (this model has no torque)."""
        return 1000.0 * self.state.acceleration / rated_acceleration if rated_acceleration else 0.0

    def hold(self) -> None:
        """Standstill at the current position (brake / disabled axis)."""
        self.state = AxisState(self.state.position, 0.0, 0.0)
