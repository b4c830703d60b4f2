"""How a simulated drive supervises its master (CiA 301 error control), on the drive's injected clock.

All three watches run only while the drive is NMT operational or pre-operational and are checked
by :meth:`SimDrive.tick` (the heartbeat also on every SYNC, in frame order), so they are
deterministic under :class:`~drivers.sim.clock.ManualClock` / :class:`~drivers.sim.clock.Lockstep`.
Every deadline runs from when a frame *arrived* on the bus (its timestamp, :mod:`drivers.sim.lag`),
as a drive's firmware judges it, not from when the simulator got round to processing it.

Heartbeat consumer (0x1016 sub 1: producer node id << 16 | ms)
    Monitoring starts with the first heartbeat received (and again after a fault reset); checked on
    every SYNC and by tick once no SYNC came for half the consumer time. Lost → EMCY 0x8130, the
    0x6007 abort connection option, then the 0x1029 sub 1 error behaviour (0 pre-operational if
    operational, 1 no change, 2 stopped).
SYNC supervision (0x1006 communication cycle period, µs; 0 = off)
    In operation enabled, from the first SYNC after enabling: no SYNC for longer than
    ``SYNC_LOSS_FACTOR`` × 0x1006 (or the drive's configured ``sync_loss_window``, s) → EMCY 0x8700
    and the fault reaction (0x605E: quick stop ramp 0x6085, then fault).
RPDO deadline monitoring (0x1400 + n sub 5 event timer, ms; 0 = off)
    In operation enabled, from the first RPDO after enabling: no such RPDO for longer than its event
    timer → EMCY 0x8250 (RPDO timeout) and the fault reaction.
"""
from __future__ import annotations

import logging

from drivers.cia402_objects import Cia402State, EmcyCode, ErrorBehaviour, Heartbeat, NmtState
from drivers.sim.link import frame_handler
from vsgate.errors import RequestError

logger = logging.getLogger("drivers.sim.drive")

#: SYNC is lost after this many communication cycle periods without one (CANopenNode's SYNC consumer
#: uses 1.5 × 0x1006 too: one late SYNC is tolerated, a missing one is not)
SYNC_LOSS_FACTOR = 1.5


class Supervision:
    """The master supervision of :class:`~drivers.sim.drive.SimDrive` (a mixin sharing its lock,
    object dictionary and subscriptions). Every method runs with the drive's lock held."""

    def _init_supervision(self, sync_loss_window: float | None = None) -> None:
        if sync_loss_window is not None and not sync_loss_window > 0:
            raise RequestError(f"sync_loss_window {sync_loss_window} s must be > 0 (or None: "
                             f"{SYNC_LOSS_FACTOR} × 0x1006)")
        self._sync_loss_window = sync_loss_window
        self._hb_consumer_id = 0
        self._hb_consumer_timeout = 0.0  # s
        self._hb_last_rx: float | None = None
        self._sync_watched_since: float | None = None  # armed by the first SYNC in operation enabled
        self._rpdo_last: dict[int, float] = {}  # RPDO number -> drive time it last arrived

    # ------------------------------------------------------------------ configuration and arming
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
        """After a fault reset: watch the heartbeat again from the next one."""
        self._hb_last_rx = None

    def _on_operation_enabled(self) -> None:
        """Entering operation enabled: SYNC and RPDO watches start with the next SYNC / RPDO."""
        self._sync_watched_since = None
        self._rpdo_last = {}

    def _sync_received(self, now: float) -> None:
        if self._state is Cia402State.OPERATION_ENABLED and self._sync_watched_since is None:
            self._sync_watched_since = now

    def _rpdo_received(self, cfg, arrived: float) -> None:
        if self._state is Cia402State.OPERATION_ENABLED and cfg.event_timer_ms > 0:
            self._rpdo_last[cfg.number] = arrived

    def sync_loss_window(self) -> float:
        """s without SYNC after which the drive faults (0: SYNC not supervised)."""
        with self._lock:
            period = self._read(0x1006) / 1e6  # µs; 0 without the object
            if not period:
                return 0.0
            return self._sync_loss_window or SYNC_LOSS_FACTOR * period

    # ------------------------------------------------------------------ checks
    def _supervise(self, now: float) -> None:
        """The clock-driven checks of :meth:`SimDrive.tick`."""
        # While SYNCs flow, the SYNC handler checks the consumer heartbeat in frame order, so a
        # heartbeat still queued behind a notifier backlog is never mistaken for a lost one.
        if self._last_sync_time is None or now - self._last_sync_time > self._hb_consumer_timeout / 2:
            self._check_heartbeat_consumer(now)
        if self._state is Cia402State.OPERATION_ENABLED:
            self._check_sync(now)
        if self._state is Cia402State.OPERATION_ENABLED:
            self._check_rpdo_deadlines(now)

    def _check_heartbeat_consumer(self, now: float) -> None:
        if self._hb_last_rx is None or not self._hb_consumer_timeout:
            return
        if now - self._hb_last_rx > self._hb_consumer_timeout and not self._rx_backlog():
            logger.warning("%s: heartbeat of node %d lost (%.3f s > %.3f s)", self.name, self._hb_consumer_id,
                           now - self._hb_last_rx, self._hb_consumer_timeout)
            self._hb_last_rx = None
            self._connection_lost(EmcyCode.HEARTBEAT)
            self._communication_error()

    def _communication_error(self) -> None:
        """0x1029 sub 1 error behaviour on a communication error (absent: no change)."""
        if not self._has_object(ErrorBehaviour.INDEX, ErrorBehaviour.COMMUNICATION_ERROR_SUB):
            return
        behaviour = self._read(ErrorBehaviour.INDEX, ErrorBehaviour.COMMUNICATION_ERROR_SUB)
        if behaviour == ErrorBehaviour.PRE_OPERATIONAL and self._nmt == NmtState.OPERATIONAL:
            self._set_nmt(NmtState.PRE_OPERATIONAL)
        elif behaviour == ErrorBehaviour.STOPPED:
            self._set_nmt(NmtState.STOPPED)

    def _rx_backlog(self) -> int:
        """Frames that arrived on this process's end of the bus and wait for the notifier (python-can's
        ``virtual`` interface shows them; other interfaces 0: not known). A drive's firmware takes each frame
        as it arrives, so a deadline judged while frames that arrived in time still wait in this process's
        queue (its threads stalled) would fault on a SYNC or RPDO that did come: judged once they are taken."""
        queue = getattr(getattr(self.network, "bus", None), "queue", None)
        try:
            return queue.qsize() if queue is not None else 0
        except (AttributeError, TypeError):
            return 0

    def _check_sync(self, now: float) -> None:
        window = self.sync_loss_window()
        if not window or self._sync_watched_since is None:
            return
        silent = now - self._last_sync_time  # set by that first SYNC at the latest
        if silent > window and not self._rx_backlog():
            logger.warning("%s: SYNC lost (%.3f s without one > %.3f s)", self.name, silent, window)
            self._sync_watched_since = None
            self._fault(EmcyCode.SYNC_LOST)

    def _check_rpdo_deadlines(self, now: float) -> None:
        for cfg in self._rpdos.values():
            last = self._rpdo_last.get(cfg.number)
            if last is None or not cfg.event_timer_ms:
                continue
            if now - last > cfg.event_timer_ms / 1000.0 and not self._rx_backlog():
                logger.warning("%s: RPDO%d timeout (%.3f s without one > %d ms)", self.name, cfg.number,
                               now - last, cfg.event_timer_ms)
                self._rpdo_last = {}
                self._fault(EmcyCode.RPDO_TIMEOUT)
                return

    @frame_handler
    def _on_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        self._hb_last_rx = self._arrived(timestamp)[1]
