"""The physical twin (drivers.sim.twin) behind the simulated drives, with the real canopen master on a
virtual bus and a manual clock: holding on enable, tracking a CSP ramp, brakes on disable."""
from __future__ import annotations

import itertools

import can
import numpy as np
import pytest

from drivers.cia402_objects import RPDO1_STRUCT, Cia402State
from drivers.master import Cia402Master
from drivers.sim.arm import SimArm
from drivers.sim.clock import Lockstep, ManualClock
from vsgate.errors import RequestError
from vsgate.profile import load_profile

_channels = itertools.count()


@pytest.fixture
def rig():
    profile = load_profile("ur10")
    channel = f"test-twin-{next(_channels)}"
    clock = ManualClock(20.0)
    ticker = Lockstep(clock)
    arm = SimArm(profile, can.Bus(interface="virtual", channel=channel), clock=clock, model="twin")
    master = Cia402Master(can.Bus(interface="virtual", channel=channel), profile, clock=clock, sleep=ticker,
                          timeout=5.0, sdo_timeout=1.0)
    ticker.attach_master(master)
    master.connect()
    arm.start()
    ticker.attach_arm(arm)
    master.boot()
    yield profile, clock, arm, master
    master.close()
    arm.close()
    master.bus.shutdown()


def cycle(profile, clock, arm, master, q):
    """One servo period: RPDO1 to every drive with target q (rad), SYNC, wait for every drive to act."""
    counts = [arm.drives[-1].sync_count]
    for m, qi in zip(profile.drives, q):
        master.network.send_message(0x200 + m.node_id, RPDO1_STRUCT.pack(0x0F, int(m.to_counts(qi))))
    master.network.send_message(0x80, b"")
    assert all(d.wait_until(lambda s: s.sync_count > counts[0], 2.0) for d in arm.drives)
    clock.advance(profile.servo_period)
    master.tick()  # the gateway heartbeat, as the servo loop sends it


def test_enabled_twin_holds_against_gravity_and_follows_a_ramp(rig):
    profile, clock, arm, master = rig
    home = np.asarray(profile.home, dtype=float)
    master.enable()
    for _ in range(50):
        cycle(profile, clock, arm, master, home)
    assert not arm.twin.dynamics.brakes.any()  # released at the first SYNC in operation enabled
    assert np.max(np.abs(arm.positions() - home)) < 1e-5  # no sag after the brake released
    assert abs(arm.drive(2).read_object(0x6077)) > 10  # the shoulder's motor carries gravity (per mille)
    ramp = home.copy()
    for k in range(1, 101):
        ramp[2] = home[2] + 0.5 * profile.servo_period * k  # elbow at 0.5 rad/s
        cycle(profile, clock, arm, master, ramp)
    scale = abs(profile.drives[2].counts_per_rad)
    assert abs(arm.drive(3).read_object(0x60F4)) / scale < 1e-3  # 0x60F4 from the interpolated demand
    assert arm.positions()[2] == pytest.approx(ramp[2] - 0.5 * profile.servo_period, abs=1e-3)


def test_brakes_hold_every_joint_of_a_disabled_arm(rig):
    profile, clock, arm, master = rig
    home = np.asarray(profile.home, dtype=float)
    master.enable()
    for _ in range(10):
        cycle(profile, clock, arm, master, home)
    master.disable()
    assert all(d.state is Cia402State.SWITCH_ON_DISABLED for d in arm.drives)
    before = arm.positions()
    for _ in range(100):
        cycle(profile, clock, arm, master, home)
    assert arm.twin.dynamics.brakes.all()
    assert np.array_equal(arm.positions(), before)  # nothing falls


def test_model_name_is_checked():
    profile = load_profile("ur10")
    with pytest.raises(RequestError, match="sim arm model 'physics'"):
        SimArm(profile, can.Bus(interface="virtual", channel="test-twin-bad"), model="physics")
