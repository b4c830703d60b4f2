"""Shared test settings, rig builders and fixtures.

Hypothesis runs derandomized in CI so a run is reproducible from its commit. ``ur10`` is the shipped UR10
profile and ``kin`` its tool kinematics (module-scoped). ``loop_rig`` is a servo loop holding six simulated drives on a fresh virtual bus,
all on one manual clock paced by :class:`drivers.sim.clock.Lockstep` (``make_loop_rig(profile, **options)``
builds more, each closed at the end of the test). ``make_gateway_rig(profile, **drive_side)`` is a context
manager giving (gateway, client, motion) on simulated drives and loopback Zenoh, the drives enabled through the
client's ``enable`` (the gateway's safe start leaves them not enabled; ``enable=False`` keeps it so).
"""
from __future__ import annotations

import contextlib
import dataclasses
import itertools
import os
import secrets

import can
import numpy as np
import pytest
from hypothesis import settings

from drivers.master import Cia402Master
from drivers.sim.arm import SimArm
from drivers.sim.clock import Lockstep, ManualClock
from vsgate.planner.samples import SampledTrajectory
from vsgate.profile import load_profile
from vsgate.streaming.servo_loop import ServoLoop
from vsgate.streaming.session import DriveSession

settings.register_profile("ci", derandomize=True, print_blob=True, deadline=None)
settings.register_profile("dev", deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


@pytest.fixture(scope="module")
def ur10():
    return load_profile("ur10")


@pytest.fixture(scope="module")
def kin(ur10):
    """The UR10's tool kinematics (pose and Jacobian of its tool frame)."""
    from vsgate.planner.geometry.ik import ToolKinematics

    return ToolKinematics(ur10.model, ur10.tool_frame)


# --------------------------------------------------------------------------- the servo loop rig

_channels = itertools.count()


@dataclasses.dataclass
class LoopRig:
    """One servo loop and what it drives (see :func:`make_loop_rig_now`)."""

    profile: object
    clock: ManualClock
    lockstep: Lockstep
    arm: SimArm
    master: Cia402Master
    loop: ServoLoop
    sent: list
    session: DriveSession
    marks: dict = dataclasses.field(default_factory=dict)

    def drive(self, node_id: int):
        return self.arm.drive(node_id)

    def quintic(self, delta, duration: float = 0.4, start=None) -> SampledTrajectory:
        """Rest-to-rest quintic from where the loop holds the arm (or ``start``) by ``delta`` (rad per joint)."""
        q0 = self.held_q() if start is None else np.asarray(start, dtype=float)
        period = self.profile.servo_period
        n = int(round(duration / period)) + 1
        s = np.linspace(0.0, 1.0, n)
        s = 10 * s**3 - 15 * s**4 + 6 * s**5
        return SampledTrajectory(q0 + np.outer(s, np.broadcast_to(delta, (self.profile.dof,))), period)

    def held_q(self) -> np.ndarray:
        return np.array([d.to_rad(c) for d, c in zip(self.profile.drives, self.loop.held)])

    def expected_counts(self, traj: SampledTrajectory) -> np.ndarray:
        return np.stack([d.to_counts(traj.q[:, j]) for j, d in enumerate(self.profile.drives)], axis=1)

    def mark(self) -> None:
        """From the next SYNC on, :meth:`latched` and :meth:`latch_log` count (the loop held the arm before)."""
        self.marks = {"sync": self.loop.syncs_sent + 1}

    def latch_log(self, node_id: int) -> list:
        """What the drive latched from the mark (or from the start of the last motion handed over) on."""
        handle = self.marks.get("handle")
        first = handle.first_sync if handle is not None and handle.first_sync else self.marks.get("sync", 0)
        return [e for e in self.drive(node_id).latch_log if e.sync_count >= first]

    def latched(self, node_id: int) -> list[int]:
        return [e.counts for e in self.latch_log(node_id)]

    def run(self, traj: SampledTrajectory):
        return self.submit(traj).wait(60.0)

    def submit(self, traj: SampledTrajectory):
        self.mark()
        handle = self.loop.submit(traj)
        self.marks["handle"] = handle
        return handle

    def sent_frames(self) -> list[can.Message]:
        return [m for m in self.sent if not m.is_rx]


def make_loop_rig_now(profile=None, **loop_options) -> LoopRig:
    """A servo loop over six simulated drives on a fresh virtual bus, paced by one Lockstep; booted,
    enabled and holding. ``loop_options`` go to the loop (the rig records every frame into ``sent``)."""
    profile = profile or load_profile("ur10")
    lockstep = Lockstep(1000.0)
    sent: list = []
    session = DriveSession(profile, f"virtual:test-loop-{next(_channels)}", lockstep, sim_drives=True,
                           sdo_timeout=1.0, streamer_options={"recorder": sent.append, **loop_options}).open()
    return LoopRig(profile, lockstep.clock, lockstep, session.arm, session.master, session.loop, sent, session)


def close_loop_rig(rig: LoopRig) -> None:
    rig.session.close(disable=False)


@pytest.fixture
def make_loop_rig():
    rigs = []

    def make(profile=None, **loop_options) -> LoopRig:
        rigs.append(make_loop_rig_now(profile, **loop_options))
        return rigs[-1]

    yield make
    for r in rigs:
        close_loop_rig(r)


@pytest.fixture
def loop_rig(make_loop_rig):
    return make_loop_rig()


# --------------------------------------------------------------------------- the gateway rig

@contextlib.contextmanager
def gateway_rig(profile, plan_processes: int = 0, enable: bool = True, **drive_side):
    """(gateway, client, motion) with simulated drives on a fresh virtual bus; everything closed afterwards.
    ``plan_processes`` 0 plans (and re-times) in the gateway's threads; 1 in spawned processes, as deployed.
    ``enable``: the client sends ``enable`` once the gateway is alive (it starts with its drives not enabled)."""
    from vsgate.gateway.client import Client
    from vsgate.gateway.config import ZenohSettings, build_config, free_port, loopback_endpoint
    from vsgate.gateway.motion_control.loop_motion import open_drive_side
    from vsgate.gateway.service import Gateway, GatewayOptions

    motion = open_drive_side(profile, f"virtual:gw-test-{secrets.token_hex(4)}", sim_drives=True, **drive_side)
    port = free_port()
    gw = Gateway(build_config(ZenohSettings(listen=(loopback_endpoint(port),), loopback_only=True)),
                 profile, motion, GatewayOptions(robot="ur10", plan_processes=plan_processes))
    gw.start()
    client = Client("ur10", connect=[loopback_endpoint(port)], timeout=30)
    try:
        client.wait_alive()
        if enable:  # the gateway starts with its drives configured, not enabled: enable as a client would
            assert client.enable()["enabled"]
        yield gw, client, motion
    finally:
        client.close()
        gw.close()


@pytest.fixture
def make_gateway_rig():
    return gateway_rig
