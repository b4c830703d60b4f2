"""One bring-up of the drive side: bus, optional simulated arm, master booted, servo loop, drives enabled
(or left not enabled: ``enable=False``, the gateway's safe start).

Before anything is configured (and before this process sends anything, its heartbeat included), the bus is
listened to for another master (:func:`drivers.bus_guard.ensure_no_other_master`, ``guard``): a second
serve, replay or demo on a bus another one drives refuses to start with
:class:`drivers.bus_guard.OtherMasterActive` and leaves the other's drives alone. A reopen after a lost bus
listens again.

The gateway, replay, the servo-loop benchmark and the tests all open the drives through
:class:`DriveSession`, on one time base: :class:`RealTime` (monotonic clock, ``time.sleep``,
SCHED_FIFO where allowed) or :class:`drivers.sim.clock.Lockstep` (a manual clock paced by the
simulated drives' answers, for deterministic tests).
"""
from __future__ import annotations

import logging
import time
from typing import Any, Callable

import can
import numpy as np

from drivers.bus import format_can_spec, open_bus, parse_can_spec, profile_on_bus
from drivers.bus_guard import ensure_no_other_master
from drivers.master import Cia402Master
from drivers.realtime import MASTER_NOTIFIER_PRIORITY, NotifierPriority
from vsgate.errors import VsgateError
from vsgate.profile import BusConfig, Profile
from drivers.sim.arm import SimArm
from vsgate.streaming.servo_loop import ServoLoop

log = logging.getLogger(__name__)


class RealTime:
    """Wall-clock time base: monotonic clock, time.sleep, SCHED_FIFO if allowed; the gateway heartbeat is
    produced by the servo loop (and the master's own waits during boot). Simulated drives tick on their
    own thread every ``sim_tick`` s."""

    heartbeat = "tick"
    realtime = True

    def __init__(self, sim_tick: float = 0.005) -> None:
        self.clock: Callable[[], float] = time.monotonic
        self.sleep: Callable[[float], None] = time.sleep
        self.sim_tick = sim_tick

    def attach_arm(self, arm) -> None:
        arm.start_realtime(self.sim_tick)

    def attach_master(self, master) -> None:
        pass

    def attach_loop(self, streamer) -> None:
        pass


class DriveSession:
    """Bus + optional simulated drives + :class:`Cia402Master` (booted) + the :class:`ServoLoop`, drives enabled.

    ``bus``: a CAN spec (``virtual:arm``, ``remote:ws://127.0.0.1:PORT/``, ``socketcan:can0``), a
    :class:`BusConfig`, or None for the profile's bus. ``sim_initial``: joint angles (rad) the simulated
    drives start at (default the profile's home); ``sim_model`` is "kinematic" (fast, for tests that need
    CiA 402 behaviour only) or "twin" (rigid-body dynamics behind CSP cascades, :mod:`drivers.sim.twin`),
    ``sim_options`` the twin's :class:`drivers.sim.twin.TwinOptions` (payload, motor torque scale, loops).
    ``streamer_options`` go to the loop's constructor. ``enable``: :meth:`open` ends with every drive enabled
    and held (default; replay, tools, loop tests) or, False, booted and configured but not enabled (switch on
    disabled; the loop sends SYNC only: the gateway's safe start). ``guard``: listen for another master first
    (module docstring); ``guard_window`` (s) overrides :func:`drivers.bus_guard.listen_window`.
    :meth:`open` unwinds everything it opened when any step fails; :meth:`close` disables the drives
    (unless told not to), then releases master, buses and simulation, and returns the problems met.
    """

    def __init__(self, profile: Profile, bus: str | BusConfig | None = None, timebase: Any = None, *,
                 sim_drives: bool = False, sim_initial: np.ndarray | None = None, boot_timeout: float = 5.0,
                 sdo_timeout: float = 0.5, streamer_options: dict | None = None, sim_model: str = "kinematic",
                 sim_options: Any = None, enable: bool = True, guard: bool = True,
                 guard_window: float | None = None):
        self.profile = profile
        self.enable_on_open = enable
        self.guard = guard
        self.guard_window = guard_window
        self.sim_model = sim_model
        self.sim_options = sim_options
        if isinstance(bus, str):
            bus = parse_can_spec(bus, profile.bus.bitrate)
        self.config: BusConfig = bus or profile.bus
        self.profile = profile_on_bus(profile, self.config)  # the bus-load check sees the bus's bit rate
        self.timebase = timebase or RealTime()
        self.sim_drives = sim_drives
        self.sim_initial = sim_initial
        self.boot_timeout = boot_timeout
        self.sdo_timeout = sdo_timeout
        self.streamer_options = dict(streamer_options or {})
        self.arm = None
        self.bus: can.BusABC | None = None
        self.master: Cia402Master | None = None
        self.loop: ServoLoop | None = None
        self._closers: list[Callable[[], Any]] = []

    @property
    def bus_spec(self) -> str:
        return format_can_spec(self.config)

    def open(self) -> "DriveSession":
        tb = self.timebase
        try:
            self._open_bus()  # listened to before the simulated drives (or anything of ours) go on it
            if self.sim_drives:
                initial = None if self.sim_initial is None else list(self.sim_initial)
                # the drives' SYNC window: the profile's feedback window, not 1.5 periods: a stalling host
                # (up to 60 ms here) must not trip it, and it is what the master supervises from its side too;
                # likewise a SYNC is stale (dropped) only past that window: in-process drives share our GIL
                self.arm = SimArm(self.profile, open_bus(self.config), clock=tb.clock, initial_positions=initial,
                                  sync_loss_window=self.profile.streaming.feedback_timeout, model=self.sim_model,
                                  twin=self.sim_options, stale_after=self.profile.streaming.feedback_timeout)
                self._closers.append(self.arm.close)
            self._open_drive_side(start_arm=True)
            if self.enable_on_open:
                self.loop.enable()
        except BaseException:
            self._release()
            raise
        return self

    def restart_sim_drives(self, initial: np.ndarray | None = None) -> SimArm:
        """Power-cycle the simulated drives (``sim_drives``): close them and start new ones on the same bus,
        standing at ``initial`` (rad; default where the old ones stood, as absolute encoders would), with
        their power-on parameters and boot-up messages: what a restarted ``vsgate sim-drives`` does. The
        master is not told: it has to notice (:mod:`vsgate.gateway.motion_control.reboots`)."""
        if self.arm is None:
            raise VsgateError("restart_sim_drives: this session has no simulated drives")
        old = self.arm
        q = old.positions() if initial is None else np.asarray(initial, dtype=float)
        lo, hi = self.profile.position_limits[:, 0], self.profile.position_limits[:, 1]
        old.close()
        self.arm = SimArm(self.profile, open_bus(self.config), clock=self.timebase.clock,
                          initial_positions=list(np.clip(q, lo, hi)),
                          sync_loss_window=self.profile.streaming.feedback_timeout, model=self.sim_model,
                          twin=self.sim_options, stale_after=self.profile.streaming.feedback_timeout)
        self._closers[self._closers.index(old.close)] = self.arm.close
        self.arm.start()
        self.timebase.attach_arm(self.arm)
        return self.arm

    def _open_bus(self) -> None:
        """Our bus, listened to for another master (nothing sent) when ``guard``."""
        self.bus = open_bus(self.config)
        self._closers.append(self.bus.shutdown)
        if self.guard:
            ensure_no_other_master(self.bus, self.profile, f"CAN bus {self.bus_spec}", self.guard_window)

    def _open_drive_side(self, start_arm: bool = False) -> None:
        """On our open bus: the master (listening, then booting every drive), the servo loop (started)."""
        tb = self.timebase
        # SYNC comes every period from the loop: the drives supervise it (RPDO deadline, SYNC window)
        self.master = Cia402Master(self.bus, self.profile, clock=tb.clock, sleep=tb.sleep, heartbeat=tb.heartbeat,
                                   timeout=self.boot_timeout, sdo_timeout=self.sdo_timeout,
                                   sync_timeout=self.profile.streaming.feedback_timeout)
        self._closers.append(self.master.close)
        tb.attach_master(self.master)
        self.master.connect()  # listening before the simulated drives send their boot-up messages
        if self.streamer_options.get("realtime", tb.realtime):
            # the master's frame reader at real-time priority too, from the boot on: an SDO answer or a TPDO1
            # read late (the drive answered in time) is a false fault, and an enable that fails
            self.master.add_listener(NotifierPriority(MASTER_NOTIFIER_PRIORITY))
        if start_arm and self.arm is not None:
            self.arm.start()
            tb.attach_arm(self.arm)
        self.master.boot()
        options = {"clock": tb.clock, "sleep": tb.sleep, "realtime": tb.realtime, **self.streamer_options}
        self.loop = ServoLoop(self.master, **options)
        tb.attach_loop(self.loop)
        self._closers.append(self.loop.close)
        self.loop.start()

    def reopen(self) -> None:
        """After a lost bus (or a servo loop that died): close loop, master and our bus, then open the bus
        again, boot the drives and start a new loop (state ``stopped``: enable to move). Raises the
        DriveError of the bus or boot when the bus is not back yet (then nothing is left open)."""
        keep = [self.arm.close] if self.arm is not None else []
        for closer in reversed([c for c in self._closers if c not in keep]):
            try:
                closer()
            except Exception:  # noqa: BLE001 - the old bus is broken: release what can be released
                log.debug("closing %s while reopening", closer, exc_info=True)
        self._closers = keep
        try:
            self._open_bus()
            self._open_drive_side()
        except BaseException:
            for closer in reversed(self._closers[len(keep):]):
                try:
                    closer()
                except Exception:  # noqa: BLE001
                    log.debug("closing %s after a failed reopen", closer, exc_info=True)
            self._closers = keep
            raise

    def close(self, disable: bool = True) -> list[str]:
        """Disable the drives (unless ``disable`` is False, e.g. after a stop), then release everything."""
        problems = []
        if disable and self.master is not None:
            try:
                if self.loop is not None:
                    self.loop.disable()
                self.master.disable()
            except VsgateError as exc:
                problems.append(f"disabling the drives: {exc}")
        self._release()
        return problems

    def _release(self) -> None:
        # the loop first (silent from then on), master (notifier), then our bus, then the simulation
        for closer in reversed(self._closers):
            try:
                closer()
            except Exception:  # noqa: BLE001 - release the rest whatever one of them does
                log.exception("closing %s failed", closer)
        self._closers.clear()

    def __enter__(self) -> "DriveSession":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()
