"""The twin's quick stop after the drives' process was frozen mid-motion (tools/bench_honest_motion.py
``--case late``: ``vsgate sim-drives`` SIGSTOPped for 0.15 s, then SIGCONTed).

Emulated in process, deterministically: a manual clock jumps over the freeze, then the backlog of SYNCs
and RPDOs arrives, each stamped with when it came on the bus (the drives' ``arrival_time``), so all but
the last are stale and dropped (the axis coasts on through them, :mod:`drivers.sim.csp`). The master
held its target while the drives were silent (the gateway's feedback-lost fault), so the first fresh
SYNC latches a target behind the coasted demand: one period with a step back (a segment slope of about
10 rad/s on the shoulder), then the quick stop. The stop must ramp from how the joint actually moves,
not from that one segment's slope (it ran the shoulder 8-28 rad away in the bench). Real python-can
virtual bus, real canopen master and EDS files; nothing here asserts wall-clock time.
"""
from __future__ import annotations

import itertools

import can
import numpy as np
import pytest

from drivers.cia402_objects import RPDO1_STRUCT, Cia402State
from drivers.master import Cia402Master
from drivers.sim.arm import SimArm
from drivers.sim.clock import Lockstep, ManualClock
from vsgate.profile import load_profile

_channels = itertools.count()
SHOULDER = 1  # shoulder_lift: the joint that carries the most gravity
ENABLE, QUICK_STOP = 0x0F, 0x0B  # controlwords: enable operation; quick stop (bit 2 clear)


class FrozenRig:
    """Twin drives + master on one virtual bus and a manual clock; frames stamped as arriving when
    :attr:`arrived_at` says (None: when processed), as the bus stamps them in a real cell."""

    def __init__(self, profile):
        self.profile = profile
        channel = f"test-twin-qs-{next(_channels)}"
        self.clock = ManualClock(30.0)
        self.arrived_at: float | None = None
        ticker = Lockstep(self.clock)
        self.arm = SimArm(profile, can.Bus(interface="virtual", channel=channel), clock=self.clock, model="twin",
                          arrival_time=lambda _stamp: self.clock() if self.arrived_at is None else self.arrived_at)
        self.master = Cia402Master(can.Bus(interface="virtual", channel=channel), profile, clock=self.clock,
                                   sleep=ticker, timeout=5.0, sdo_timeout=1.0)
        ticker.attach_master(self.master)
        self.master.connect()
        self.arm.start()
        ticker.attach_arm(self.arm)

    def sync(self, q, controlword: int = ENABLE) -> None:
        """RPDO1 (``controlword``, target ``q`` rad) to every drive, then SYNC; waits until every drive took it."""
        count = self.arm.drives[-1].sync_count
        for m, qi in zip(self.profile.drives, q):
            self.master.network.send_message(0x200 + m.node_id, RPDO1_STRUCT.pack(controlword, int(m.to_counts(qi))))
        self.master.network.send_message(0x80, b"")
        assert all(d.wait_until(lambda s: s.sync_count > count, 2.0) for d in self.arm.drives)

    def cycle(self, q, controlword: int = ENABLE) -> None:
        self.sync(q, controlword)
        self.clock.advance(self.profile.servo_period)
        self.master.tick()

    def close(self) -> None:
        self.master.close()
        self.arm.close()
        self.master.bus.shutdown()


@pytest.fixture
def rig():
    bench = FrozenRig(load_profile("ur10"))
    bench.master.boot()
    yield bench
    bench.close()


def test_quick_stop_after_a_freeze_ramps_from_the_actual_motion_not_the_catch_up_step(rig):
    profile, twin = rig.profile, rig.arm.twin
    period = profile.servo_period
    rig.master.enable()
    q = np.array(profile.home, dtype=float)
    speed = 0.5  # rad/s on the shoulder, as in the bench's log
    for _ in range(60):
        q[SHOULDER] += speed * period
        rig.cycle(q)
    assert twin.dynamics.qd[SHOULDER] == pytest.approx(speed, abs=0.05)
    # frozen 0.1 s: the master holds its last target; the backlog arrives when the process runs again
    frozen_at, backlog = rig.clock(), 25
    rig.clock.advance(backlog * period)
    for k in range(1, backlog + 1):
        rig.arrived_at = frozen_at + k * period  # the last one arrived just now: fresh
        rig.sync(q)
    rig.arrived_at = None
    drives = rig.arm.drives
    assert all(d.stale_syncs_dropped == backlog - 1 for d in drives)
    assert twin.servos[SHOULDER]._slope < -5.0  # the fresh SYNC latched the held target: a step back
    coasted = twin.dynamics.q[SHOULDER]
    assert coasted > q[SHOULDER] + 0.03  # the axis coasted on through the dropped SYNCs
    rig.clock.advance(period)
    rig.cycle(q, QUICK_STOP)  # the stop begins: each ramp takes over from its joint's motion now
    began = twin.dynamics.q.copy()
    ramp_speed = np.array([abs(s._slope) for s in twin.servos])
    for _ in range(400):  # quick stop, then the brakes hold
        rig.cycle(q, QUICK_STOP)
    assert all(d.state in (Cia402State.SWITCH_ON_DISABLED, Cia402State.QUICK_STOP_ACTIVE) for d in drives)
    assert twin.dynamics.brakes.all()
    stopped = twin.dynamics.q
    # the shoulder: a ramp from how it moved, within v² / 2a of where it was (not one from the 10 rad/s
    # catch-up step, which ran it 8.6 rad away here)
    reach = speed ** 2 / (2 * profile.acceleration_limits[SHOULDER])
    assert abs(stopped[SHOULDER] - coasted) < reach + (coasted - q[SHOULDER]) + 0.01
    # every joint: its ramp's distance from the velocity it had when the stop began, no further
    ramp_reach = ramp_speed ** 2 / (2 * profile.acceleration_limits) + ramp_speed * period
    assert np.all(np.abs(stopped - began) <= ramp_reach + 0.01)
    lo, hi = np.asarray(profile.position_limits).T
    assert np.all((lo < stopped) & (stopped < hi))
