"""Arm dynamics of the twin (drivers.sim.dynamics) against closed forms: a pendulum under gravity,
the gravity torque that holds an arm at rest, torque saturation, brakes."""
from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from drivers.sim.dynamics import ArmDynamics, Payload, with_payload
from vsgate.errors import RequestError
from vsgate.profile import load_profile

G = 9.81


def pendulum(mass=2.0, length=0.8) -> pin.Model:
    """One revolute joint about y, a point mass ``length`` m below it (z down at q = 0)."""
    model = pin.Model()
    model.gravity.linear = np.array([0.0, 0.0, -G])
    j = model.addJoint(0, pin.JointModelRY(), pin.SE3.Identity(), "swing")
    model.appendBodyToJoint(j, pin.Inertia(mass, np.array([0.0, 0.0, -length]), np.zeros((3, 3))), pin.SE3.Identity())
    return model


def test_single_pendulum_swings_at_its_closed_form_frequency():
    length, theta0, dt = 0.8, 0.01, 0.0005
    dyn = ArmDynamics(pendulum(length=length), [100.0], [theta0])
    dyn.brakes[:] = False
    omega = math.sqrt(G / length)
    worst = 0.0
    for k in range(1, 4001):  # 2 s, about 1.1 periods
        dyn.step([0.0], dt)
        worst = max(worst, abs(dyn.q[0] - theta0 * math.cos(omega * k * dt)))
    assert worst < 2e-3 * theta0


def test_gravity_torque_holds_the_arm_at_rest():
    profile = load_profile("ur10")
    q0 = np.asarray(profile.home, dtype=float)
    dyn = ArmDynamics(profile.model, profile.torque_limits, q0)
    dyn.brakes[:] = False
    g = dyn.gravity()
    assert abs(g[1]) > 10.0  # the shoulder carries the arm: a real load
    for _ in range(2000):  # 1 s
        dyn.step(g, 0.0005)
    assert np.max(np.abs(dyn.q - q0)) < 1e-9 and np.max(np.abs(dyn.qd)) < 1e-8
    dyn.step(np.zeros(6), 0.0005)
    assert np.abs(dyn.qd[1]) > 1e-4  # without it the arm falls


def test_saturation_caps_the_motor_torque():
    model = pendulum(mass=2.0, length=0.8)
    dyn = ArmDynamics(model, [5.0], [0.0])
    dyn.brakes[:] = False
    dyn.step([50.0], 0.0005)
    assert dyn.tau[0] == 5.0 and dyn.saturated[0]
    inertia = 2.0 * 0.8 ** 2
    assert dyn.qdd[0] == pytest.approx(5.0 / inertia, rel=1e-9)  # at q = 0 gravity has no moment
    dyn.step([-3.0], 0.0005)
    assert dyn.tau[0] == -3.0 and not dyn.saturated[0]


def test_engaged_brake_holds_a_joint_against_gravity():
    profile = load_profile("ur10")
    q0 = np.asarray(profile.home, dtype=float)
    dyn = ArmDynamics(profile.model, profile.torque_limits, q0)
    dyn.brakes[:] = True
    dyn.brakes[0] = False  # only the base (vertical axis, no gravity moment) is free
    for _ in range(200):
        dyn.step(np.zeros(6), 0.0005)
    assert np.array_equal(dyn.q[1:], q0[1:]) and np.all(dyn.qd[1:] == 0)


def test_payload_adds_gravity_load_at_the_tool():
    profile = load_profile("ur10")
    q0 = np.asarray(profile.home, dtype=float)
    bare = ArmDynamics(profile.model, profile.torque_limits, q0).gravity()
    loaded = ArmDynamics(with_payload(profile.model, profile.tool_frame, Payload(5.0)), profile.torque_limits, q0).gravity()
    assert abs(loaded[1] - bare[1]) > 5.0 * G * 0.3  # 5 kg at > 0.3 m from the shoulder axis
    with pytest.raises(RequestError, match="payload mass"):
        Payload(-1.0)
    with pytest.raises(RequestError, match="torque_limits"):
        ArmDynamics(profile.model, [1.0] * 5, q0)
