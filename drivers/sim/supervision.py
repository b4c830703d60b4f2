"""How a simulated drive supervises its master (CiA 301 error control), on the drive's injected clock.

Heartbeat consumer (0x1016 sub 1: producer node id << 16 | ms)
    Monitoring starts with the first heartbeat received (and again after a fault reset); it is
    checked on every SYNC, in frame order, and by :meth:`SimDrive.tick` once no SYNC came for half
    the consumer time. A lost heartbeat → EMCY 0x8130 and the 0x6007 abort connection option
    (:meth:`~drivers.sim.device_control.DeviceControl._connection_lost`).
"""
from __future__ import annotations

import logging

from drivers.cia402_objects import EmcyCode, Heartbeat
from drivers.sim.link import frame_handler

logger = logging.getLogger("drivers.sim.drive")


class Supervision:
    """The master supervision of :class:`~drivers.sim.drive.SimDrive` (a mixin sharing its lock,
    object dictionary and subscriptions). Every method runs with the drive's lock held."""

    def _init_supervision(self) -> None:
        self._hb_consumer_id = 0
        self._hb_consumer_timeout = 0.0  # s
        self._hb_last_rx: float | None = None

    def _configure_heartbeat_consumer(self) -> None:
        """(Re)read 0x1016 sub 1 and subscribe to the producer's heartbeat."""
        for cob, cb in [s for s in self._subscriptions if s[1] == self._on_heartbeat]:
            self.network.unsubscribe(cob, cb)
            self._subscriptions.remove((cob, cb))
        raw = self._read(0x1016, 1)
        self._hb_consumer_id = (raw >> 16) & 0x7F
        self._hb_consumer_timeout = (raw & 0xFFFF) / 1000.0
        self._hb_last_rx = None
        if self._hb_consumer_id and self._hb_consumer_timeout > 0:
            self._subscribe(Heartbeat.cob_id(self._hb_consumer_id), self._on_heartbeat)

    def _rearm_supervision(self) -> None:
        """After a fault reset: watch again from the next heartbeat."""
        self._hb_last_rx = None

    def _on_operation_enabled(self) -> None:
        """Entering operation enabled (nothing to start yet for the heartbeat)."""

    def _sync_received(self, now: float) -> None:
        """A SYNC arrived at ``now`` (drive clock, s)."""

    def _rpdo_received(self, cfg) -> None:
        """An RPDO of the right length arrived."""

    def _supervise(self, now: float) -> None:
        """The clock-driven checks of :meth:`SimDrive.tick`."""
        # While SYNCs flow, the SYNC handler checks the consumer heartbeat in frame order, so a
        # heartbeat still queued behind a notifier backlog is never mistaken for a lost one.
        if self._last_sync_time is None or now - self._last_sync_time > self._hb_consumer_timeout / 2:
            self._check_heartbeat_consumer(now)

    def _check_heartbeat_consumer(self, now: float) -> None:
        if self._hb_last_rx is None or not self._hb_consumer_timeout:
            return
        if now - self._hb_last_rx > self._hb_consumer_timeout:
            logger.warning("%s: heartbeat of node %d lost (%.3f s > %.3f s)", self.name, self._hb_consumer_id,
                           now - self._hb_last_rx, self._hb_consumer_timeout)
            self._hb_last_rx = None
            self._connection_lost(EmcyCode.HEARTBEAT)

    @frame_handler
    def _on_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        self._hb_last_rx = self.clock()
