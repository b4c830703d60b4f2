"""The physical twin (drivers.sim.twin) behind the simulated drives, with the real canopen master on a
virtual bus and a manual clock: holding on enable, tracking a CSP ramp, brakes on disable."""
from __future__ import annotations

import can
import numpy as np
import pytest

from drivers.cia402_objects import Cia402State
from drivers.sim.arm import SimArm
from vsgate.errors import RequestError
from vsgate.profile import load_profile
from sim_helpers import Rig


@pytest.fixture
def rig():
    bench = Rig(load_profile("ur10"), clock_start=20.0)
    bench.master.boot()
    yield bench
    bench.close()


def test_enabled_twin_holds_against_gravity_and_follows_a_ramp(rig):
    profile, clock, arm, master = rig.profile, rig.clock, rig.arm, rig.master
    home = np.asarray(profile.home, dtype=float)
    master.enable()
    for _ in range(50):
        rig.cycle(home)
    assert not arm.twin.dynamics.brakes.any()  # released at the first SYNC in operation enabled
    assert np.max(np.abs(arm.positions() - home)) < 1e-5  # no sag after the brake released
    assert abs(arm.drive(2).read_object(0x6077)) > 10  # the shoulder's motor carries gravity (per mille)
    ramp = home.copy()
    for k in range(1, 101):
        ramp[2] = home[2] + 0.5 * profile.servo_period * k  # elbow at 0.5 rad/s
        rig.cycle(ramp)
    scale = abs(profile.drives[2].counts_per_rad)
    assert abs(arm.drive(3).read_object(0x60F4)) / scale < 1e-3  # 0x60F4 from the interpolated demand
    assert arm.positions()[2] == pytest.approx(ramp[2] - 0.5 * profile.servo_period, abs=1e-3)


def test_brakes_hold_every_joint_of_a_disabled_arm(rig):
    profile, clock, arm, master = rig.profile, rig.clock, rig.arm, rig.master
    home = np.asarray(profile.home, dtype=float)
    master.enable()
    for _ in range(10):
        rig.cycle(home)
    master.disable()
    assert all(d.state is Cia402State.SWITCH_ON_DISABLED for d in arm.drives)
    before = arm.positions()
    for _ in range(100):
        rig.cycle(home)
    assert arm.twin.dynamics.brakes.all()
    assert np.array_equal(arm.positions(), before)  # nothing falls


def test_model_name_is_checked():
    profile = load_profile("ur10")
    with pytest.raises(RequestError, match="sim arm model 'physics'"):
        SimArm(profile, can.Bus(interface="virtual", channel="test-twin-bad"), model="physics")
