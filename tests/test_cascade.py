"""The twin's drive loops (drivers.sim.cascade): step response against the designed bandwidth,
feed-forward on a ramp, validation."""
from __future__ import annotations

import math

import pytest

from drivers.sim.cascade import CspServo, LoopTuning
from vsgate.errors import RequestError


def run_inertia(servo: CspServo, inertia: float, seconds: float, dt: float = 0.0005, q=0.0, v=0.0):
    """A pure inertia (kg·m²) driven by the servo; yields (t, position) every step."""
    for k in range(1, int(round(seconds / dt)) + 1):
        tau = servo.torque(q, v, dt)
        v += tau / inertia * dt
        q += v * dt
        yield k * dt, q


def test_position_step_rises_at_the_position_bandwidth():
    tuning = LoopTuning(position_bandwidth_hz=15.0, velocity_bandwidth_hz=80.0, feed_forward=False)
    servo = CspServo(tuning, inertia=0.5, torque_limit=1e6, position=0.0)
    servo.latch(1e-3, 1e-9)  # a step of the demand
    t63 = next(t for t, q in run_inertia(servo, 0.5, 0.2) if q >= 0.632e-3)
    designed = 1.0 / (2 * math.pi * tuning.position_bandwidth_hz)
    assert t63 == pytest.approx(designed, rel=0.3)


def test_ramp_with_feed_forward_follows_to_a_fraction_of_the_error_without():
    period, speed, inertia = 0.004, 1.0, 0.5
    errors = {}
    for ff in (True, False):
        servo = CspServo(LoopTuning(feed_forward=ff), inertia, 1e6, 0.0)
        q = v = 0.0
        worst = 0.0
        for k in range(1, 251):  # 1 s
            servo.latch(speed * period * k, period)
            for _ in range(8):
                tau = servo.torque(q, v, period / 8)
                v += tau / inertia * period / 8
                q += v * period / 8
            if k > 50:
                worst = max(worst, abs(servo.demand() - q))
        errors[ff] = worst
    assert errors[False] == pytest.approx(speed / (2 * math.pi * LoopTuning().position_bandwidth_hz), rel=0.1)  # v / K_p
    assert errors[True] < errors[False] / 100


def test_tuning_errors_name_the_key():
    with pytest.raises(RequestError, match="velocity_bandwidth_hz"):
        LoopTuning(velocity_bandwidth_hz=0)
    with pytest.raises(RequestError, match="position_bandwidth_hz 50"):
        LoopTuning(position_bandwidth_hz=50, velocity_bandwidth_hz=80)
