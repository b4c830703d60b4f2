"""The CANopen master of one arm: a canopen ``Network`` on a python-can bus, the gateway heartbeat,
one :class:`drivers.cia402.Cia402Drive` per joint and the :class:`drivers.cia402_monitor.FaultMonitor`.

Boot (:meth:`Cia402Master.boot`), for every drive of the profile:

1. wait for its boot-up or heartbeat; drives silent for ``PRESENCE_WINDOW`` s (booted
   before the master listened, no producer heartbeat) get NMT reset communication and
   must then send their boot-up within the rest of the timeout,
2. NMT pre-operational,
3. SDO configuration: RPDO1 = controlword 0x6040 + target position 0x607A,
   TPDO1 = statusword 0x6041 + position actual 0x6064 (both transmission type 1,
   synchronous), other PDOs disabled; 0x6060 = 8 (checked on 0x6061);
   0x60C2 = servo period; 0x6065 following error window; 0x607D software
   position limits (counts, ordered for the drive's direction); 0x607F max
   profile velocity (the joint velocity limit × (1 + 1e-3), counts/s); 0x1017 producer
   heartbeat; 0x1016 sub 1 consumer heartbeat watching node 127 (the gateway);
   0x6007 abort connection option = 1 (fault) if the drive has it, so a drive that
   loses the gateway stops by itself even when no quick stop can reach it,
4. NMT operational (confirmed by a heartbeat that shows state 0x05).

The gateway (node 127) produces its heartbeat, COB-ID 0x77F, state
OPERATIONAL, every ``profile.streaming.heartbeat_period`` from :meth:`connect`
until :meth:`close`: by default with the bus's periodic-send task (real time);
with ``heartbeat="tick"`` only when :meth:`Cia402Master.tick` is called and the
injected clock says one is due (for tests on a manual clock shared with the
simulated drives, whose consumer heartbeat runs on that clock).
"""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable

import can
import canopen
import numpy as np

from drivers.cia402 import Cia402Drive, DriveSettings
from drivers.cia402_monitor import FaultMonitor
from drivers.cia402_objects import DEFAULT_EDS, GATEWAY_NODE_ID, Heartbeat, NmtState
from vsgate.errors import DriveError
from vsgate.profile import Profile

Clock = Callable[[], float]
Sleep = Callable[[float], None]
log = logging.getLogger(__name__)


class GatewayHeartbeat:
    """Producer heartbeat of the gateway (COB-ID 0x700 + 127, one byte: NMT state OPERATIONAL).

    mode "periodic": python-can periodic-send task at ``period`` s (real time).
    mode "tick": :meth:`tick` sends one whenever ``clock`` has advanced a period since the last.
    """

    def __init__(self, network: canopen.Network, period: float, clock: Clock, mode: str = "periodic"):
        if mode not in ("periodic", "tick"):
            raise ValueError(f"heartbeat mode {mode!r} must be 'periodic' or 'tick'")
        self.network = network
        self.period = period
        self.clock = clock
        self.mode = mode
        self.cob_id = Heartbeat.cob_id(GATEWAY_NODE_ID)
        self.data = bytes([NmtState.OPERATIONAL])
        self._task = None
        self._last: float | None = None
        self.errors = 0

    def start(self) -> None:
        if self.mode == "periodic" and self._task is None:
            self._task = self.network.send_periodic(self.cob_id, self.data, self.period)
        elif self.mode == "tick":
            self._last = None
            self.tick()

    def tick(self) -> None:
        if self.mode != "tick":
            return
        now = self.clock()
        if self._last is not None and now - self._last < self.period:
            return
        self._last = now if self._last is None or now - self._last >= 2 * self.period else self._last + self.period
        try:
            self.network.send_message(self.cob_id, self.data)
        except can.CanError as exc:
            self.errors += 1
            log.error("gateway heartbeat not sent: %s", exc)

    def stop(self) -> None:
        if self._task is not None:
            self._task.stop()
            self._task = None


class Cia402Master:
    """Master of ``profile``'s drives on ``bus`` (any python-can bus; see :mod:`drivers.bus`).

    ``clock`` (monotonic seconds) stamps supervision events (heartbeat, EMCY,
    TPDO1 arrival) and must be the streamer's clock; ``timeout`` (s) bounds
    every boot wait and state-machine transition, measured in real time;
    ``sleep`` is called between polls during those waits (inject one that
    advances a manual clock and ticks simulated drives in tests). ``sdo_timeout``
    (s) is the wait for each SDO answer (canopen retries once). The master does not
    own the bus: :meth:`close` stops the notifier and heartbeat, not the bus.
    """

    #: s to listen for boot-ups / heartbeats before resetting the communication of silent drives
    PRESENCE_WINDOW = 0.5

    def __init__(self, bus: can.BusABC, profile: Profile, eds: str | Path = DEFAULT_EDS,
                 clock: Clock = time.monotonic, sleep: Sleep = time.sleep, timeout: float = 2.0,
                 heartbeat: str = "periodic", sdo_timeout: float = 0.5):
        self.bus = bus
        self.profile = profile
        self.eds = str(eds)
        self.clock = clock
        self.timeout = timeout
        self.network = canopen.Network(bus)
        # the notifier thread polls the bus with this timeout; short, so that close() returns promptly
        self.network.NOTIFIER_CYCLE = 0.1
        node_ids = tuple(d.node_id for d in profile.drives)
        self.monitor = FaultMonitor(node_ids, profile.streaming.heartbeat_timeout, clock, profile.joint_names)
        nodes = []
        for mapping in profile.drives:
            node = canopen.RemoteNode(mapping.node_id, self.eds)
            node.sdo.RESPONSE_TIMEOUT = sdo_timeout  # per SDO segment; canopen retries once
            self.network.add_node(node)
            nodes.append(node)
        self.monitor.subscribe(self.network)  # EMCY through each RemoteNode's canopen EMCY consumer
        self.drives: tuple[Cia402Drive, ...] = tuple(
            Cia402Drive(node, mapping, name, self.monitor.heartbeats[mapping.node_id], timeout=timeout, sleep=sleep)
            for node, mapping, name in zip(nodes, profile.drives, profile.joint_names))
        self.heartbeat = GatewayHeartbeat(self.network, profile.streaming.heartbeat_period, clock, heartbeat)
        self._connected = False

    # ------------------------------------------------------------------ connection

    def connect(self) -> "Cia402Master":
        """Start receiving (canopen notifier on the bus) and producing the gateway heartbeat 0x77F."""
        if self._connected:
            return self
        self.network.connect()
        self._connected = True
        self.heartbeat.start()
        return self

    def tick(self) -> None:
        """Clock-driven services (the gateway heartbeat in "tick" mode); cheap, call as often as you like."""
        self.heartbeat.tick()

    def add_listener(self, listener: can.Listener | Callable[[can.Message], None]) -> None:
        """Also deliver every received frame to ``listener`` (e.g. a recorder); call after :meth:`connect`."""
        self.network.notifier.add_listener(listener)

    def remove_listener(self, listener) -> None:
        try:
            self.network.notifier.remove_listener(listener)
        except ValueError:
            pass

    def close(self) -> None:
        """Stop the gateway heartbeat and the notifier. Drives keep their state; their consumer heartbeat
        (0x1016) will notice the gateway is gone."""
        self.heartbeat.stop()
        if self._connected:
            self.network.notifier.stop(self.network.NOTIFIER_SHUTDOWN_TIMEOUT)
            self._connected = False
        self.monitor.unsubscribe(self.network)

    def __enter__(self) -> "Cia402Master":
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ boot and state

    def settings(self, joint: int) -> DriveSettings:
        st = self.profile.streaming
        lo, hi = self.profile.position_limits[joint]
        return DriveSettings(position_limits=(float(lo), float(hi)), following_error_window=st.following_error_window,
                             servo_period=self.profile.servo_period, heartbeat_period=st.heartbeat_period,
                             heartbeat_timeout=st.heartbeat_timeout,
                             max_velocity_counts=int(self.profile.max_velocity_counts()[joint]))

    def boot(self, timeout: float | None = None) -> None:
        """Boot and configure every drive (see module docstring); ends with all drives NMT operational."""
        self.connect()
        timeout = self.timeout if timeout is None else timeout
        # 1. listen for boot-ups / heartbeats; a drive that booted before we listened and has no producer
        #    heartbeat yet is silent: reset its communication, which makes it send a boot-up
        window = min(timeout / 2.0, self.PRESENCE_WINDOW)
        deadline = time.monotonic() + window
        silent = [d for d in self.drives if not d.wait_for_presence(max(0.0, deadline - time.monotonic()))]
        bootups = {d.node_id: d.heartbeat.bootups for d in silent}
        for drive in silent:
            drive.reset_communication()
        for drive in silent:
            drive.wait_for_bootup(timeout - window, bootups[drive.node_id], total=timeout)
        for j, drive in enumerate(self.drives):
            drive.configure(self.settings(j))
        for drive in self.drives:
            drive.start(timeout)

    def enable(self) -> None:
        """All drives to OPERATION ENABLED (fault reset where needed), holding their actual positions."""
        for drive in self.drives:
            drive.enable()

    def disable(self) -> None:
        for drive in self.drives:
            drive.disable()

    def quick_stop_sdo(self) -> list[DriveError]:
        """Quick stop every drive by SDO (outside streaming). Returns the errors of drives that did not answer;
        tries all drives regardless."""
        errors = []
        for drive in self.drives:
            try:
                drive.quick_stop()
            except DriveError as exc:
                errors.append(exc)
        return errors

    def states(self) -> dict[int, int]:
        """Statusword of every drive by SDO, by node id."""
        return {d.node_id: d.statusword() for d in self.drives}

    def actual_positions_counts(self) -> np.ndarray:
        """0x6064 of every drive (counts) by SDO, in joint order."""
        return np.array([d.position_actual() for d in self.drives], dtype=np.int64)

    def actual_positions(self) -> np.ndarray:
        """Joint positions (rad) from 0x6064 by SDO, in joint order."""
        return np.array([d.position_actual_rad() for d in self.drives])
