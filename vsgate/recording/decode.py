"""Frames to servo cycles: :func:`decode_cycles` and the numbered candump reader :func:`numbered_log`.

A servo cycle is the RPDO1 frames the servo loop sends (controlword + 0x607A target position, one per
drive) followed by the SYNC that makes the drives latch them; TPDO1 frames (statusword + 0x6064
position actual value) after that SYNC are the drives' answer to it (a drive's second answer while the
next cycle's RPDO1 are pending belongs to the next SYNC: the notifier thread can log it before the
servo loop has logged its copy of that SYNC). Sent frames are stamped by the servo loop, received ones by
the bus backend, so timestamps are checked per direction. Every inconsistency (unknown node, two RPDO1
to one node in a cycle, a SYNC without every drive's RPDO1, timestamps going back, RPDO1 after the last
SYNC) is a :class:`vsgate.errors.RequestError` naming the file, line and node.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import can
import numpy as np

from drivers.cia402_objects import RPDO1_STRUCT, TPDO1_STRUCT, Sync, rpdo1_cob_id, tpdo1_cob_id
from vsgate.errors import RequestError
from vsgate.profile import Profile


@dataclass
class DecodedCycles:
    """Servo cycles found in a frame sequence, in joint order of the profile.

    targets (n, dof) int64: 0x607A counts sent for the SYNC of each cycle; controlwords (n, dof);
    feedback (n, dof) float: 0x6064 counts of the TPDO1 answering that SYNC (NaN if none);
    statuswords (n, dof) int (-1 if none).
    """

    targets: np.ndarray
    controlwords: np.ndarray
    feedback: np.ndarray
    statuswords: np.ndarray

    @property
    def n_cycles(self) -> int:
        return int(self.targets.shape[0])


def _where(source: str, line: int | None) -> str:
    return f"{source}: line {line}" if line is not None else source


class _CycleDecoder:
    """The state of :func:`decode_cycles` between frames: the completed cycles and the pending one."""

    def __init__(self, profile: Profile, source: str):
        self.profile = profile
        self.source = source
        self.node_ids = [d.node_id for d in profile.drives]
        self.dof = len(self.node_ids)
        self.rpdo_col = {rpdo1_cob_id(n): j for j, n in enumerate(self.node_ids)}
        self.tpdo_col = {tpdo1_cob_id(n): j for j, n in enumerate(self.node_ids)}
        self.targets: list[list[int]] = []
        self.cws: list[list[int]] = []
        self.fb: list[list[float]] = []
        self.sws: list[list[int]] = []
        self.pending_cw: list[int] = [0] * self.dof
        self.last_ts: dict[bool, float] = {}
        self._clear_pending()

    def _clear_pending(self) -> None:
        self.pending_t: list[int | None] = [None] * self.dof
        self.pending_fb: list[float] = [math.nan] * self.dof
        self.pending_sw: list[int] = [-1] * self.dof
        self.pending_line: int | None = None

    def check_order(self, msg: can.Message, where: str) -> None:
        """Sent frames are stamped by the servo loop, received ones by the bus: each direction is monotonic,
        the two interleave with small inversions."""
        ts = msg.timestamp
        prev = self.last_ts.get(msg.is_rx)
        if prev is not None and ts is not None and ts < prev - 1e-9:
            kind = "received" if msg.is_rx else "sent"
            raise RequestError(f"{where}: frames out of order: {kind} frame stamped {ts:.6f} s, earlier than the "
                               f"previous {kind} frame ({prev:.6f} s)")
        if ts is not None:
            self.last_ts[msg.is_rx] = ts

    def on_sync(self, where: str) -> None:
        """A SYNC sent: the pending RPDO1 of every drive become a cycle."""
        missing = [self.node_ids[j] for j in range(self.dof) if self.pending_t[j] is None]
        if missing:
            raise RequestError(f"{where}: frames out of order: SYNC of cycle {len(self.targets)} without an "
                               f"RPDO1 for node(s) {missing} before it")
        self.targets.append([int(t) for t in self.pending_t])  # type: ignore[arg-type]
        self.cws.append(list(self.pending_cw))
        self.fb.append(self.pending_fb)
        self.sws.append(self.pending_sw)
        self._clear_pending()

    def on_rpdo(self, msg: can.Message, line: int | None, where: str) -> None:
        """An RPDO1 sent (controlword + target): pending until the next SYNC, one per drive."""
        cob = msg.arbitration_id
        j = self.rpdo_col.get(cob)
        if j is None:
            raise RequestError(f"{where}: RPDO1 to node {cob - 0x200}, which is not a drive of profile "
                               f"{self.profile.name} (node ids {self.node_ids}): a log from another profile?")
        node = self.node_ids[j]
        if len(msg.data) != RPDO1_STRUCT.size:
            raise RequestError(f"{where}: corrupt RPDO1 to node {node}: {len(msg.data)} data bytes, "
                               f"expected {RPDO1_STRUCT.size} (controlword + 0x607A target position)")
        if self.pending_t[j] is not None:
            raise RequestError(f"{where}: frames out of order: a second RPDO1 to node {node} before "
                               f"the SYNC of cycle {len(self.targets)}")
        self.pending_cw[j], self.pending_t[j] = RPDO1_STRUCT.unpack(bytes(msg.data))
        self.pending_line = self.pending_line if self.pending_line is not None else line

    def on_tpdo(self, msg: can.Message, where: str) -> None:
        """A TPDO1 received (statusword + position actual): the answer to the last SYNC (or the next one)."""
        j = self.tpdo_col.get(msg.arbitration_id)
        if j is None or not self.targets:
            return
        if len(msg.data) != TPDO1_STRUCT.size:
            raise RequestError(f"{where}: corrupt TPDO1 from node {self.node_ids[j]}: {len(msg.data)} data bytes, "
                               f"expected {TPDO1_STRUCT.size} (statusword + 0x6064 position actual value)")
        sw, pos = TPDO1_STRUCT.unpack(bytes(msg.data))
        if not math.isnan(self.fb[-1][j]) and any(t is not None for t in self.pending_t):
            # the answer to the SYNC about to be logged (the notifier thread logged it before the
            # servo loop logged its copy of that SYNC)
            self.pending_fb[j], self.pending_sw[j] = float(pos), sw
        else:
            self.fb[-1][j], self.sws[-1][j] = float(pos), sw

    def result(self) -> DecodedCycles:
        """The cycles; RPDO1 left pending after the last SYNC mean a truncated file."""
        if any(t is not None for t in self.pending_t):
            nodes = [self.node_ids[j] for j in range(self.dof) if self.pending_t[j] is not None]
            raise RequestError(f"{_where(self.source, self.pending_line)}: RPDO1 to node(s) {nodes} after the last "
                               f"SYNC (cycle {len(self.targets)} incomplete): the file is truncated")
        dof = self.dof
        return DecodedCycles(
            targets=np.array(self.targets, dtype=np.int64).reshape(-1, dof),
            controlwords=np.array(self.cws, dtype=np.int64).reshape(-1, dof),
            feedback=np.array(self.fb, dtype=float).reshape(-1, dof),
            statuswords=np.array(self.sws, dtype=np.int64).reshape(-1, dof),
        )


def decode_cycles(messages: Iterable[tuple[int | None, can.Message]], profile: Profile,
                  source: str = "frames") -> DecodedCycles:
    """Cycles from ``(line number, message)`` pairs (see module docstring). Raises :class:`RequestError`."""
    decoder = _CycleDecoder(profile, source)
    for line, msg in messages:
        where = _where(source, line)
        decoder.check_order(msg, where)
        if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            continue
        cob = msg.arbitration_id
        if msg.is_rx:
            decoder.on_tpdo(msg, where)
        elif cob == Sync.COB_ID:
            decoder.on_sync(where)
        elif 0x201 <= cob <= 0x27F:
            decoder.on_rpdo(msg, line, where)
    return decoder.result()


def numbered_log(path: Path) -> Iterator[tuple[int, can.Message]]:
    """Messages of a candump log with their line numbers, read by python-can's ``can.LogReader`` (a second
    handle on the file follows along to number the lines). A line python-can cannot parse, or a last line
    without its newline (cut off), raises :class:`RequestError` naming it."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        if size:
            f.seek(size - 1)
            if f.read(1) != b"\n":
                lines = sum(1 for _ in open(path, "rb"))
                raise RequestError(f"{path.name}: line {lines}: the last line is not terminated: the file is "
                                   f"truncated")
    reader = can.LogReader(str(path))
    numbers = open(path, "r", errors="replace")
    line_no = 0
    text = ""

    def next_line() -> tuple[int, str]:
        nonlocal line_no
        for raw in numbers:
            line_no += 1
            if raw.strip():
                return line_no, raw.strip()
        return line_no, ""

    try:
        it = iter(reader)
        while True:
            number, text = next_line()
            try:
                msg = next(it)
            except StopIteration:
                return
            except (ValueError, IndexError) as exc:
                raise RequestError(f"{path.name}: line {number}: not a candump log line ({exc}): "
                                   f"{text[:80]!r}") from None
            yield number, msg
    finally:
        numbers.close()
        reader.stop()
