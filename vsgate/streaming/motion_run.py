"""One motion on the servo loop: its handle (progress, events, stop, wait) and its figures.

The loop thread advances :class:`MotionRun` cycle by cycle; the caller's thread only reads
``progress`` and waits. A run ends in one :class:`ExecutionResult`: completed (every sample sent,
then at least ``settle`` cycles holding the last one until every joint is in position, or handed over to
the next motion) or stopped by a
fault or a stop request (the cause, and which drives confirmed the quick stop).
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import can
import numpy as np

from drivers.cia402_monitor import DriveFault
from vsgate.streaming.prepared import PreparedMotion
from vsgate.streaming.stats import ExecutionResult, Progress, RunStats, StreamEvent, lateness_percentiles

log = logging.getLogger(__name__)

Recorder = can.Listener | Callable[[can.Message], None]


@dataclass
class SpliceRequest:
    """Samples after ``after`` replaced by those of ``prepared`` (which holds the run's samples up to ``after``
    unchanged); ``accepted`` tells whether the loop took it before sending sample ``after`` + 1."""

    after: int
    prepared: PreparedMotion | None
    done: threading.Event = field(default_factory=threading.Event)
    accepted: bool = False
    reason: str = ""
    #: a path stop chosen in the loop thread when the request is taken (``vsgate.gateway.motion_control.stop_table``):
    #: pick(run) sets ``after`` and ``prepared`` and answers True, or answers False (no stop at hand: the loop
    #: quick-stops in that same cycle, ``reason`` saying why) or None (nothing to do: at the end)
    pick: Callable[["MotionRun"], bool | None] | None = None


class MotionRun:
    """A motion handed to the loop. ``events`` gets 'started', 'fault' / 'stopped', 'finished' (the last
    carries the result, after the loop is ready for the next motion)."""

    def __init__(self, prepared: PreparedMotion, settle: int, stop: Callable[[str], bool],
                 recorder: Recorder | None = None):
        self.prepared = prepared
        self.settle = settle
        self.recorder = recorder
        self.recorder_errors = 0
        self.events: "queue.Queue[StreamEvent]" = queue.Queue()
        self.result: ExecutionResult | None = None
        self._stop = stop
        self._done = threading.Event()
        self.first = 0  # 1 when handed over from a motion that ended exactly on sample 0
        self.sample = -1  # index of the sample latched by the last SYNC of this run
        self.cycles = 0
        self.frames_sent = 0
        self.overruns = 0
        self.lateness: list[float] = []
        self.rx_before = 0
        self.send_errors_before = 0
        #: number (1-based, over the loop's life) of the first SYNC of this run; 0 until it starts
        self.first_sync = 0
        self.started = False
        #: a re-timed rest handed over by :meth:`ServoLoop.splice`, taken by the loop at the start of a cycle
        self.splice_request: SpliceRequest | None = None
        #: how many re-timed rests replaced this run's samples
        self.splices = 0

    # ------------------------------------------------------------------ caller side
    @property
    def total(self) -> int:
        """Cycles of a complete run: samples sent plus the settle cycles."""
        return self.prepared.n_samples - self.first + self.settle

    @property
    def progress(self) -> Progress:
        return Progress(cycle=self.cycles, total=self.total, running=self.started and not self._done.is_set())

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def stop(self, reason: str = "stop requested") -> None:
        self._stop(reason)

    def wait(self, timeout: float | None = None) -> ExecutionResult | None:
        """The result once the run has ended (None if still running after ``timeout`` s)."""
        if not self._done.wait(timeout):
            return None
        return self.result

    # ------------------------------------------------------------------ loop side
    def follow_on(self, held: list[int]) -> None:
        """This run follows another one that ended at ``held``: where sample 0 is exactly there, it is not
        sent again (no gap cycle, no extra SYNC between the two)."""
        if self.prepared.n_samples > 1 and self.prepared.counts[0].tolist() == list(held):
            self.first, self.sample = 1, 0

    @property
    def last_sample_sent(self) -> bool:
        return self.sample >= self.prepared.n_samples - 1

    def next_sample(self) -> int:
        """Advance to the sample of this cycle (the last one repeats while settling)."""
        self.sample = min(self.sample + 1, self.prepared.n_samples - 1)
        return self.sample

    def record(self, msg: can.Message) -> None:
        """Hand one frame to the recorder; a failing recorder stops neither frames nor quick stop."""
        rec = self.recorder
        if rec is None:
            return
        try:
            (rec.on_message_received if hasattr(rec, "on_message_received") else rec)(msg)
        except Exception:
            self.recorder_errors += 1
            if self.recorder_errors == 1:
                log.exception("frame recorder failed (further failures not logged)")

    def record_sent(self, msg: can.Message) -> None:
        if self.recorder is not None:
            self.record(can.Message(timestamp=time.time(), arbitration_id=msg.arbitration_id,
                                    data=bytes(msg.data), is_extended_id=False, is_rx=False))

    def finish(self, **figures) -> ExecutionResult:
        """The run's result (see :meth:`outcome`), kept as :attr:`result`."""
        self.result = self.outcome(**figures)
        return self.result

    def outcome(self, *, cause: DriveFault | None, rx_after: int, peak: list[float], final: tuple[float, ...],
                realtime: tuple[bool, str], stopped: tuple[int, ...] = (), unconfirmed: tuple[int, ...] = (),
                send_errors: int = 0, drive_peak: list[float] | None = None,
                final_error: list[float] | None = None) -> ExecutionResult:
        """How the run stands: figures so far, cause, which drives confirmed a stop."""
        n = self.prepared.n_samples - self.first
        p50, p90, p99, pmax = lateness_percentiles(np.asarray(self.lateness))
        stats = RunStats(
            cycles=self.cycles, samples_sent=min(self.cycles, n), n_samples=self.prepared.n_samples,
            overruns=self.overruns, lateness_p50=p50, lateness_p90=p90, lateness_p99=p99, lateness_max=pmax,
            frames_sent=self.frames_sent, frames_received=rx_after - self.rx_before, send_errors=send_errors,
            peak_following_error=tuple(peak), peak_drive_following_error=None if drive_peak is None else tuple(drive_peak),
            final_following_error=None if final_error is None else tuple(final_error), final_positions=final,
            realtime=realtime[0],
            realtime_note=realtime[1], period=self.prepared.trajectory.period,
            stop_cause=None if cause is None else cause.to_dict())
        return ExecutionResult(completed=cause is None and self.last_sample_sent, stats=stats, cause=cause,
                               stopped_nodes=stopped, unconfirmed_nodes=unconfirmed)

    def close(self) -> None:
        self._done.set()
