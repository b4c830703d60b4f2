"""Drives that reboot under a running gateway: reported, configured again, so that ``enable`` works.

A drive that reboots (power cycle, watchdog, a restarted ``vsgate sim-drives``) loses what the master
configured at boot: PDO mapping, supervision, units, producer heartbeat; NMT start then gets no heartbeat
back and ``enable`` failed until the gateway was restarted. :class:`RebootWatch` polls the master's
:meth:`~drivers.master.Cia402Master.rebooted_nodes` (a boot-up message, or the heartbeat back after
silence in a state other than operational) every ``period`` s of real time and

1. publishes ``{"event": "drive_rebooted", "node": N, "joint": NAME, "message": ...}`` once per reboot,
2. configures that node again (:meth:`~drivers.master.Cia402Master.reconfigure`: the whole boot
   configuration of that node, then NMT start) as soon as no SDO user can collide with it: the servo loop
   ``stopped`` (a drive rebooting while the loop holds or moves is a fault like any other: the loop's
   supervision quick-stops every drive, ``kind`` ``drive_rebooted``), no motion, no stop clean-up, no
   ``enable`` running; then ``drive_reconfigured`` (``node``, ``joint``, ``message``) or, once per reboot,
   ``drive_reconfigure_failed`` (tried again every period and by ``enable``).

:meth:`LoopMotion.enable <vsgate.gateway.motion_control.loop_motion.LoopMotion.enable>` also configures every node still
pending first, under the same lock, so an ``enable`` sent right after the reboot works too.
"""
from __future__ import annotations

import logging
import threading
from typing import Any, Callable

from vsgate.errors import VsgateError
from vsgate.streaming.servo_loop import LoopState

log = logging.getLogger(__name__)


class RebootWatch:
    """Watches the drives of ``session`` (a :class:`vsgate.streaming.session.DriveSession`, whose master
    may be replaced by a reopen) and reports to ``sink`` (the gateway's event sink, never blocking).
    ``sdo_lock``: held by whoever uses SDO on the drives outside the servo loop (``enable``)."""

    def __init__(self, session, sink: Callable[[dict], None], sdo_lock: threading.RLock,
                 quiet: Callable[[], bool], period: float = 0.05):
        self.session = session
        self.sink = sink
        self.sdo_lock = sdo_lock
        self.quiet = quiet
        self.period = period
        self._reported: set[tuple[int, int, int]] = set()  # (master id, node, restart count) published
        self._failed: set[tuple[int, int, int]] = set()
        #: boot-ups counted per node when last looked at, per master (tells a boot-up from a heartbeat's return)
        self._bootups: dict[int, dict[int, int]] = {}
        self._closed = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "RebootWatch":
        master = self.session.master
        if master is not None:
            self._bootups[id(master)] = {n: h.bootups for n, h in master.monitor.heartbeats.items()}
        self._thread = threading.Thread(target=self._run, name="vsgate-reboot-watch", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._closed.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)

    def _run(self) -> None:
        while not self._closed.wait(self.period):
            try:
                self.poll()
            except Exception:  # noqa: BLE001 - keep watching; the next poll tries again
                log.exception("watching for rebooted drives failed")

    def _key(self, master, node: int) -> tuple[int, int, int]:
        return id(master), node, master.monitor.heartbeats[node].restarts

    def poll(self) -> None:
        """Report new reboots; configure the rebooted nodes again if nothing else uses the drives now."""
        master = self.session.master
        if master is None:
            return
        heartbeats = master.monitor.heartbeats
        seen = self._bootups.setdefault(id(master), {n: h.bootups for n, h in heartbeats.items()})
        rebooted = master.rebooted_nodes()
        for node in rebooted:
            key = self._key(master, node)
            if key not in self._reported:
                self._reported.add(key)
                bootups = heartbeats[node].bootups
                how = "boot-up message" if bootups > seen.get(node, 0) else "heartbeat back after silence"
                seen[node] = bootups
                self.sink({"event": "drive_rebooted", "node": node, "joint": self._joint(master, node), "how": how,
                           "message": f"node {node} ({self._joint(master, node)}) rebooted ({how}): its "
                                      "configuration is lost; the gateway configures it again"})
        if rebooted and self.quiet() and self.sdo_lock.acquire(blocking=False):
            try:
                if self.quiet():
                    self.reconfigure(master)
            finally:
                self.sdo_lock.release()

    def reconfigure(self, master, raise_errors: bool = False) -> None:
        """Configure every rebooted node of ``master`` again (caller holds the SDO lock), one event each."""
        for node in master.rebooted_nodes():
            key = self._key(master, node)
            joint = self._joint(master, node)
            try:
                master.reconfigure(node)
            except VsgateError as exc:
                if key not in self._failed:
                    self._failed.add(key)
                    self.sink({"event": "drive_reconfigure_failed", "node": node, "joint": joint,
                               "message": f"configuring node {node} ({joint}) again failed: {exc}"})
                if raise_errors:
                    raise
                continue
            self.sink({"event": "drive_reconfigured", "node": node, "joint": joint,
                       "message": f"node {node} ({joint}) configured again (PDO mapping, supervision, units; "
                                  "NMT operational); send enable"})

    def pending(self) -> list[int]:
        master = self.session.master
        return [] if master is None else master.rebooted_nodes()

    @staticmethod
    def _joint(master, node: int) -> str:
        return str(master.monitor.names.get(node, node))


def loop_quiet(loop: Any, run: Any) -> bool:
    """True when no SDO user of the servo loop can be at the drives: loop ``stopped`` (SYNC only), no motion
    queued or running, the last run ended (its result in), no stop clean-up thread alive."""
    if loop is None or loop.state is not LoopState.STOPPED or loop.busy:
        return False
    if run is not None and not run.done:
        return False
    # the quick stop by SDO to drives that did not confirm a stop runs in its own thread (servo_loop.py)
    cleanup = getattr(loop, "_cleanup", None)
    return cleanup is None or not cleanup.is_alive()
