"""Helpers of the simulated-drive tests: a copy of a shipped profile with edits, and simulated drives + the
real canopen master on one python-can virtual bus, paced by a manual clock (one servo period per cycle)."""
from __future__ import annotations

import itertools
import shutil

import can
import numpy as np
import yaml

from drivers.cia402_objects import RPDO1_STRUCT
from drivers.master import Cia402Master
from drivers.sim.arm import SimArm
from drivers.sim.clock import Lockstep, ManualClock
from vsgate.planner.samples import SampledTrajectory
from vsgate.profile import PROFILES_DIR

_channels = itertools.count()


def drain_frames(bus: can.BusABC) -> list[can.Message]:
    """Every frame waiting on an observer bus, without blocking."""
    out = []
    while (m := bus.recv(0)) is not None:
        out.append(m)
    return out


def profile_copy(tmp_path, edit) -> str:
    """ur10.yaml + URDF copied to tmp_path with ``edit(data)`` applied; returns the YAML path."""
    shutil.copy(PROFILES_DIR / "ur10.urdf", tmp_path / "ur10.urdf")
    data = yaml.safe_load((PROFILES_DIR / "ur10.yaml").read_text())
    edit(data)
    path = tmp_path / "ur10.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


class Rig:
    """Twin drives + master on one virtual bus, manual clock, one servo period per :meth:`cycle`."""

    def __init__(self, profile, *, twin=None, initial=None, model="twin", clock_start: float = 50.0):
        self.profile = profile
        channel = f"test-sim-{next(_channels)}"
        self.clock = ManualClock(clock_start)
        ticker = Lockstep(self.clock)
        self.arm = SimArm(profile, can.Bus(interface="virtual", channel=channel), clock=self.clock, model=model,
                          twin=twin, initial_positions=initial)
        self.master = Cia402Master(can.Bus(interface="virtual", channel=channel), profile, clock=self.clock,
                                   sleep=ticker, timeout=5.0, sdo_timeout=1.0)
        ticker.attach_master(self.master)
        self.master.connect()
        self.arm.start()
        ticker.attach_arm(self.arm)

    def cycle(self, q):
        """RPDO1 (controlword 0x0F, target q rad) to every drive, SYNC, wait until every drive acted."""
        count = self.arm.drives[-1].sync_count
        for m, qi in zip(self.profile.drives, q):
            self.master.network.send_message(0x200 + m.node_id, RPDO1_STRUCT.pack(0x0F, int(m.to_counts(qi))))
        self.master.network.send_message(0x80, b"")
        assert all(d.wait_until(lambda s: s.sync_count > count, 2.0) for d in self.arm.drives)
        self.clock.advance(self.profile.servo_period)
        self.master.tick()

    def close(self):
        self.master.close()
        self.arm.close()
        self.master.bus.shutdown()


def quintic(q0, delta, period: float, duration: float = 0.4):
    """Joint positions (n, dof) rad of a rest-to-rest quintic from q0 by delta, one sample every ``period`` s."""
    import numpy as np

    n = int(round(duration / period)) + 1
    s = np.linspace(0.0, 1.0, n)
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    return q0 + np.outer(s, delta)


def joint_move(profile, start, delta, seconds) -> SampledTrajectory:
    """A smooth rest-to-rest move (cosine blend) from ``start`` by ``delta`` (rad) in ``seconds``."""
    period = profile.servo_period
    t = np.arange(int(round(seconds / period)) + 1) * period
    shape = 0.5 - 0.5 * np.cos(np.pi * t / seconds)
    return SampledTrajectory(np.asarray(start) + np.outer(shape, delta), period)


def track_peak(twin, profile, traj: SampledTrajectory, settle_cycles: int) -> float:
    """Drive the twin's axes through ``traj`` and ``settle_cycles`` more periods at its end; the peak of
    |servo demand - twin position| over all joints (rad)."""
    axes = [twin.axis(j) for j in range(profile.dof)]
    peak = 0.0
    for q in list(traj.q) + [traj.q[-1]] * settle_cycles:
        for a in axes:
            a.track(a._counts(q[a.joint]), profile.servo_period)
        peak = max(peak, max(abs(s.demand() - x) for s, x in zip(twin.servos, twin.dynamics.q)))
    return peak
