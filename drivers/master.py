"""The CANopen master of one arm: a canopen ``Network`` on a python-can bus, the gateway heartbeat,
one :class:`drivers.cia402.Cia402Drive` per joint and the :class:`drivers.cia402_monitor.FaultMonitor`.

Boot (:meth:`Cia402Master.boot`), for every drive of the profile:

1. wait for its boot-up or heartbeat; drives silent for ``PRESENCE_WINDOW`` s (booted
   before the master listened, no producer heartbeat) get NMT reset communication and
   must then send their boot-up within the rest of the timeout,
2. NMT pre-operational,
3. SDO configuration, planned for every drive first (:meth:`Cia402Master.configuration_plans`, reads only:
   identity, units, each object checked against the object dictionary; any refusal stops the boot before
   anything is written), then applied drive by drive (each write read back and compared;
   :mod:`drivers.config_plan`): RPDO1 = controlword 0x6040 + target position 0x607A,
   TPDO1 = statusword 0x6041 + position actual 0x6064 (both transmission type 1,
   synchronous), other PDOs disabled; 0x6060 = 8 (checked on 0x6061);
   0x60C2 = servo period; 0x6065 following error window; 0x607D software
   position limits (counts, ordered for the drive's direction); 0x607F max
   profile velocity (the joint velocity limit × (1 + 1e-3), counts/s); 0x1017 producer
   heartbeat; 0x1016 sub 1 consumer heartbeat watching node 127 (the gateway);
   and the supervision of the master, each only where the drive has the object (else a
   warning naming it): 0x6007 abort connection option = 1 (fault), 0x1029 sub 1 error behaviour
   = 0 (communication error → pre-operational: no more PDOs, SDO and EMCY still answer),
   0x605A quick stop option = 2 and 0x605E fault reaction option = 2 (both on the quick stop
   ramp), 0x6085 quick stop deceleration = the joint acceleration limit (counts/s²); with a
   ``sync_timeout`` 0x1006 communication cycle period = servo period (µs) and 0x1400 sub 5
   RPDO1 event timer = ``sync_timeout`` (ms), without one both 0 (unsupervised); 0x6072 max
   torque = the joint's ``drive.peak_torque`` in per mille of the rated torque at the joint (0x6076 × gear
   ratio, or ``drive.rated_torque`` without 0x6076; rounded up; skipped with a warning without 0x6072,
   refused without either rating); velocities and accelerations in the drive's own units; TPDO2 = 0x60F4 following error actual
   value (synchronous, every SYNC; skipped with a warning without 0x60F4 or a second TPDO, and when
   ``following_error_pdo`` is False),
4. NMT operational (confirmed by a heartbeat that shows state 0x05).

The gateway (node 127) produces its heartbeat, COB-ID 0x77F, state OPERATIONAL, every
``profile.streaming.heartbeat_period`` of the injected clock, **only** from :meth:`Cia402Master.tick`:
never as a periodic task of the bus, the bus server (python-can-remote) or the kernel (SocketCAN),
which would outlive a dead or hung master. The servo loop calls :meth:`~Cia402Master.tick` every
period, and the master's own waits (boot, enable, every SDO access) call it too, so a master that
works keeps the heartbeat alive and one that stalls, hangs or dies goes silent on the bus, and the
drives' consumer heartbeat (0x1016) stops them.

"""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable

import can
import canopen
import numpy as np

from drivers.cia402 import Cia402Drive, DriveConfigurationPlan, DriveSettings
from drivers.cia402_monitor import FaultMonitor
from drivers.cia402_objects import DEFAULT_EDS, GATEWAY_NODE_ID, Heartbeat, NmtState
from vsgate.errors import DriveError
from vsgate.profile import VELOCITY_TOLERANCE, Profile

Clock = Callable[[], float]
Sleep = Callable[[float], None]
log = logging.getLogger(__name__)


class GatewayHeartbeat:
    """Producer heartbeat of the gateway (COB-ID 0x700 + 127, one byte: NMT state OPERATIONAL),
    sent by :meth:`tick` whenever ``clock`` has advanced ``period`` s since the last one, and by
    nothing else (see the module docstring for ``mode``).
    """

    MODES = ("tick",)

    def __init__(self, network: canopen.Network, period: float, clock: Clock, mode: str = "tick",
                 send_timeout: float | None = None):
        """``send_timeout``: s the frame may wait for bus buffer space (default one heartbeat period)."""
        if mode not in self.MODES:
            raise ValueError(f"heartbeat mode {mode!r} must be 'tick': the heartbeat is sent by tick() only")
        self.network = network
        self.period = period
        self.clock = clock
        self.mode = mode
        self.send_timeout = period if send_timeout is None else send_timeout
        self.cob_id = Heartbeat.cob_id(GATEWAY_NODE_ID)
        self.data = bytes([NmtState.OPERATIONAL])
        self._running = False
        self._last: float | None = None
        self.errors = 0
        self.sent = 0

    def start(self) -> None:
        """Send the first heartbeat now; :meth:`tick` sends the next ones."""
        self._running = True
        self._last = None
        self.tick()

    def tick(self) -> None:
        """Send a heartbeat if one is due by the clock; a late tick sends one, not a burst."""
        if not self._running:
            return
        now = self.clock()
        if self._last is not None and now - self._last < self.period:
            return
        self._last = now if self._last is None or now - self._last >= 2 * self.period else self._last + self.period
        try:
            # not network.send_message: it sends without a timeout, and a bus whose transmit buffer stays
            # full (a stalled receiver, no ACK, bus-off) would then hold the servo loop's thread for ever
            message = can.Message(arbitration_id=self.cob_id, data=self.data, is_extended_id=False)
            with self.network.send_lock:
                self.network.bus.send(message, self.send_timeout)
            self.sent += 1
        except can.CanError as exc:
            self.errors += 1
            log.error("gateway heartbeat not sent: %s", exc)

    def stop(self) -> None:
        self._running = False


class Cia402Master:
    """Master of ``profile``'s drives on ``bus`` (any python-can bus; see :mod:`drivers.bus`).

    ``clock`` (monotonic seconds) stamps supervision events (heartbeat, EMCY,
    TPDO1 arrival) and must be the servo loop's clock; ``timeout`` (s) bounds
    every boot wait and state-machine transition, measured in real time;
    ``sleep`` is called between polls during those waits (inject one that
    advances a manual clock and ticks simulated drives in tests). ``sdo_timeout``
    (s) is the wait for each SDO answer (canopen retries once). The master does not
    own the bus: :meth:`close` stops the notifier and heartbeat, not the bus. ``heartbeat`` is
    "tick" (the only mode: module docstring). ``sync_timeout`` (s): the drives'
    deadline for RPDO1 (0x1400 sub 5) and the switch for their SYNC supervision (0x1006 = servo
    period); None (default) leaves both off (drives on a bench without the servo loop). ``eds``: the
    object dictionary of every drive whose joint names none (``drive.eds`` in the profile).
    ``following_error_pdo``: map 0x60F4 into TPDO2 where the drive has it (one more 4-byte frame per
    drive per SYNC), so the servo loop sees the drive's own following error.
    """

    #: s to listen for boot-ups / heartbeats before resetting the communication of silent drives
    PRESENCE_WINDOW = 0.5

    def __init__(self, bus: can.BusABC, profile: Profile, eds: str | Path = DEFAULT_EDS,
                 clock: Clock = time.monotonic, sleep: Sleep = time.sleep, timeout: float = 2.0,
                 heartbeat: str = "tick", sdo_timeout: float = 0.5, sync_timeout: float | None = None,
                 following_error_pdo: bool = True):
        if sync_timeout is not None and not sync_timeout > 0:
            raise DriveError(f"sync_timeout: {sync_timeout} s must be > 0 (or None: no SYNC/RPDO supervision)")
        self.bus = bus
        self.profile = profile
        self.eds = str(eds)
        self.clock = clock
        self.timeout = timeout
        self.sync_timeout = sync_timeout
        self.following_error_pdo = following_error_pdo
        self.network = canopen.Network(bus)
        # the notifier thread polls the bus with this timeout; short, so that close() returns promptly
        self.network.NOTIFIER_CYCLE = 0.1
        node_ids = tuple(d.node_id for d in profile.drives)
        self.monitor = FaultMonitor(node_ids, profile.streaming.heartbeat_timeout, clock, profile.joint_names)
        nodes = []
        for mapping in profile.drives:
            node = canopen.RemoteNode(mapping.node_id, str(mapping.eds or self.eds))
            node.sdo.RESPONSE_TIMEOUT = sdo_timeout  # per SDO segment; canopen retries once
            self.network.add_node(node)
            nodes.append(node)
        self.monitor.subscribe(self.network)  # EMCY through each RemoteNode's canopen EMCY consumer
        self.drives: tuple[Cia402Drive, ...] = tuple(
            Cia402Drive(node, mapping, name, self.monitor.heartbeats[mapping.node_id], timeout=timeout, sleep=sleep,
                        tick=self.tick)
            for node, mapping, name in zip(nodes, profile.drives, profile.joint_names))
        for drive, mapping in zip(self.drives, profile.drives):
            drive.eds_path = Path(mapping.eds or self.eds)  # named in the configuration's messages
        self.heartbeat = GatewayHeartbeat(self.network, profile.streaming.heartbeat_period, clock, heartbeat,
                                          send_timeout=profile.servo_period)  # sent from the servo loop's thread
        self._connected = False
        #: per node, its heartbeat consumer's restart count when it was last configured (see rebooted_nodes)
        self._configured_restarts: dict[int, int] = {}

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
        """Clock-driven services (the gateway heartbeat 0x77F when due); cheap, call as often as you like.
        The servo loop calls it every period: the heartbeat lives only as long as the caller does."""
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
        """What the master writes to joint ``joint``'s drive, in SI units (each drive converts to its units)."""
        st = self.profile.streaming
        lo, hi = self.profile.position_limits[joint]
        mapping = self.profile.drives[joint]
        return DriveSettings(position_limits=(float(lo), float(hi)), following_error_window=st.following_error_window,
                             servo_period=self.profile.servo_period, heartbeat_period=st.heartbeat_period,
                             heartbeat_timeout=st.heartbeat_timeout,
                             max_velocity=float(self.profile.velocity_limits[joint] * (1.0 + VELOCITY_TOLERANCE)),
                             quick_stop_deceleration=float(self.profile.acceleration_limits[joint]),
                             sync_timeout=self.sync_timeout,
                             peak_torque=mapping.peak_torque, rated_torque=mapping.rated_torque,
                             following_error_pdo=self.following_error_pdo, profile_key=f"joints[{joint}].drive",
                             position_window=st.position_window, position_window_time=st.position_window_time)

    def configuration_plans(self) -> list[DriveConfigurationPlan]:
        """Every drive's configuration plan (identity, units, each object to write and why not), from SDO
        reads and the object dictionaries only: nothing is written. The drives must be booted (SDO answers)."""
        return [drive.configuration_plan(self.settings(j)) for j, drive in enumerate(self.drives)]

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
        # 2-3. plan every drive first: a refused one stops the boot before anything is written to any drive
        plans = self.configuration_plans()
        refused = [p.refusal() for p in plans if not p.ok]
        if refused:
            raise DriveError("\n".join(refused), node_id=next(p.node_id for p in plans if not p.ok))
        for j, drive in enumerate(self.drives):
            drive.configure(self.settings(j), plans[j])
        for drive in self.drives:
            drive.start(timeout)
        self._configured_restarts = {d.node_id: d.heartbeat.restarts for d in self.drives}

    def rebooted_nodes(self) -> list[int]:
        """Nodes that rebooted since :meth:`boot` or :meth:`reconfigure` configured them: a boot-up message, or
        their heartbeat back after silence in a state other than operational
        (:attr:`drivers.cia402_monitor.HeartbeatConsumer.restarts`). Their configuration is lost."""
        return [d.node_id for d in self.drives
                if d.node_id in self._configured_restarts and d.heartbeat.restarts > self._configured_restarts[d.node_id]]

    def reconfigure(self, node_id: int, timeout: float | None = None) -> None:
        """Configure one drive again after it rebooted, as :meth:`boot` does (its whole configuration: PDO
        mapping, supervision, units; then NMT start, confirmed by its heartbeat); the other drives are not
        touched. Call only while nothing streams to the drives. Raises DriveError naming the node."""
        j, drive = next(((j, d) for j, d in enumerate(self.drives) if d.node_id == node_id), (None, None))
        if drive is None:
            raise DriveError(f"node {node_id} is not one of the profile's drives "
                             f"({', '.join(str(d.node_id) for d in self.drives)})", node_id=node_id)
        drive.configure(self.settings(j))
        drive.start(self.timeout if timeout is None else timeout)
        self._configured_restarts[node_id] = drive.heartbeat.restarts

    def enable(self) -> None:
        """All drives to OPERATION ENABLED (fault reset where needed), holding their actual positions.
        Every drive is NMT-started first and must confirm OPERATIONAL in a fresh heartbeat: one that left
        NMT operational (e.g. its error behaviour 0x1029 after a lost gateway heartbeat put it in
        pre-operational, where no PDO flows) is started again, its configuration kept, even when the last
        heartbeat seen predates the change; for one already operational the start is a no-op."""
        before = {drive.node_id: drive.send_start() for drive in self.drives}
        for drive in self.drives:
            drive.await_operational(before[drive.node_id], self.timeout)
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
