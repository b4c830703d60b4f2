"""Recording of executions and reading recordings (and plan files) back into setpoints.

A recording is two files with the same stem in a recordings directory:

``<stem>.log``
    every CAN frame the streamer sent (direction ``T``) and received during
    the run (direction ``R``), in the candump ``-L`` text format
    (``(1765560000.123456) vsgate 201#0F00A0860100 T``), written and read with
    python-can's ``can.Logger`` / ``can.LogReader``. Why candump ``.log``: it
    is one line per frame (a truncated file loses whole lines, not a block, and
    the reader can say which line is bad), it keeps the direction of each frame
    (``T``/``R``) which is what separates setpoints from feedback, it is what
    ``candump -L``/``canplayer``/``log2asc`` of can-utils read and write, and
    it needs no binary container (BLF) or dialect (ASC) of one vendor's tool.
``<stem>.json``
    the sidecar (:data:`SIDECAR_FORMAT`): profile name, servo period, node
    ids, joint names and count, the counts mapping of every drive, the
    number of trajectory samples and settle cycles, an optional plan summary,
    start/end time (UTC) and, written when the run has ended, the result,
    frame counts and the SHA-256 of the log. A sidecar without ``complete``
    means the recorder never finished (process killed): refused on replay.

Stems sort by start time (``20261212T191500.123456Z-ur10-replay``), so the
retention policy (:class:`RecordingStore`, default keep the newest
:data:`DEFAULT_KEEP`) deletes the oldest pairs first, and only files that
follow this naming.

Decoding (:func:`decode_cycles`): a servo cycle is the RPDO1 frames the
streamer sends (controlword + 0x607A target position, one per drive) followed
by the SYNC that makes the drives latch them; TPDO1 frames (statusword +
0x6064 position actual value) after that SYNC are the drives' answer to it
(a drive's second answer while the next cycle's RPDO1 are pending belongs to
the next SYNC: the notifier thread can log it before the streamer has logged
its copy of that SYNC). Counts become rad with the profile's
:class:`vsgate.profile.DriveMapping`. Sent frames are stamped by the streamer,
received ones by the bus backend, so timestamps are checked per direction.
Every inconsistency (unknown node, two RPDO1 to one node in a cycle, a SYNC
without every drive's RPDO1, timestamps going back, RPDO1 after the last SYNC,
a count of cycles or a checksum different from the sidecar's) is a
:class:`vsgate.errors.RequestError` naming the file, line and node.

Plan files written by ``vsgate plan --out`` are setpoints too
(:func:`read_plan_file`, through :mod:`vsgate.planner.trajectory_io`): NPZ or CSV of
joint positions (rad) at the servo period.
"""
from __future__ import annotations

import copy
import datetime as _dt
import hashlib
import json
import logging
import math
import os
import queue
import re
import threading
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import can
import numpy as np

from drivers.cia402_objects import (RPDO1_STRUCT, TPDO1_STRUCT, Controlword, Sync, rpdo1_cob_id,
                                    tpdo1_cob_id)
from vsgate.errors import RequestError
from vsgate.profile import DriveMapping, Profile
from vsgate.planner.samples import SampledTrajectory

log = logging.getLogger(__name__)

SIDECAR_FORMAT = "vsgate-recording/1"
LOG_SUFFIX = ".log"
SIDECAR_SUFFIX = ".json"
#: recordings kept by default (newest first)
DEFAULT_KEEP = 20
ENV_DIR = "VSGATE_RECORDINGS"
ENV_KEEP = "VSGATE_RECORDINGS_KEEP"
#: the channel name written into the log's lines
LOG_CHANNEL = "vsgate"

_STEM_RE = re.compile(r"^\d{8}T\d{6}\.\d{6}Z-[A-Za-z0-9_.-]+$")


# --------------------------------------------------------------------------- sidecar

def mapping_dict(mapping: DriveMapping) -> dict:
    return {"node_id": mapping.node_id, "counts_per_rev": mapping.counts_per_rev, "gear_ratio": mapping.gear_ratio,
            "direction": mapping.direction, "zero_offset": mapping.zero_offset}


def _utc(ts: float) -> str:
    return _dt.datetime.fromtimestamp(ts, _dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def new_sidecar(profile: Profile, *, n_samples: int, settle_cycles: int, start_time: float, log_name: str,
                label: str = "", plan_summary: dict | None = None) -> dict:
    """The sidecar of a recording that is starting (start_time: Unix time, s)."""
    return {
        "format": SIDECAR_FORMAT,
        "profile": profile.name,
        "servo_period": profile.servo_period,
        "joint_count": profile.dof,
        "joint_names": list(profile.joint_names),
        "node_ids": [d.node_id for d in profile.drives],
        "counts_mapping": [mapping_dict(d) for d in profile.drives],
        "n_samples": int(n_samples),
        "settle_cycles": int(settle_cycles),
        "label": label,
        "plan_summary": plan_summary,
        "start_time": _utc(start_time),
        "start_unix": start_time,
        "log_file": log_name,
    }


def _write_json_atomic(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return str(obj)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 16), b""):
            h.update(block)
    return h.hexdigest()


# --------------------------------------------------------------------------- recorder

def _log_channel(name: str) -> str:
    """An interface name a candump line can carry (no whitespace, ':' or '/'), e.g. ``can0``, ``vsgate``."""
    clean = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(name)).strip("_")
    return clean or LOG_CHANNEL


class Recorder(can.Listener):
    """Writes every frame it gets to a candump log and, on :meth:`finish`, completes the sidecar.

    Hand it to :class:`vsgate.streaming.streamer.Streamer` as ``recorder`` (``streamer.recorder = rec``): the
    streamer passes the frames it sends (streaming thread) and the master's notifier the frames received
    (notifier thread); both only enqueue, in arrival order, and a writer thread of the recorder does the
    file I/O. A write error (disk full) never reaches the
    streamer: it is counted, logged and written to the sidecar (``write_errors``, ``write_error``).
    """

    def __init__(self, log_path: Path, sidecar_path: Path, sidecar: dict, channel: str = LOG_CHANNEL):
        self.log_path = Path(log_path)
        self.sidecar_path = Path(sidecar_path)
        self.sidecar = dict(sidecar)
        #: the interface name written on every line (one name for both directions, as candump writes it)
        self.channel = _log_channel(channel)
        self._lock = threading.Lock()
        self._writer = can.Logger(str(self.log_path), channel=self.channel)
        self.frames_sent = 0
        self.frames_received = 0
        self.syncs_sent = 0
        self.write_errors = 0
        self.first_write_error = ""
        self.finished = False
        _write_json_atomic(self.sidecar_path, self.sidecar)
        # the streaming thread only enqueues; the disk is written by this thread (no file I/O, and no lock
        # held during I/O, in the real-time cycle or the notifier thread)
        self._queue: "queue.SimpleQueue[can.Message | None]" = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._write_loop, name=f"vsgate-recorder-{self.log_path.stem}",
                                        daemon=True)
        self._thread.start()

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:  # held only to order the frame against finish(); no I/O here
            if self.finished:
                self.write_errors += 1
                self.first_write_error = self.first_write_error or "frame after the recording was finished"
                return
            self._queue.put(msg)

    def _write_loop(self) -> None:
        while True:
            msg = self._queue.get()
            if msg is None:
                return
            if msg.channel is not None and msg.channel != self.channel:
                msg = copy.copy(msg)  # received frames are shared with the other listeners: never modify them
                msg.channel = self.channel
            try:
                self._writer.on_message_received(msg)
            except (OSError, ValueError) as exc:
                self.write_errors += 1
                if not self.first_write_error:
                    self.first_write_error = f"{type(exc).__name__}: {exc}"
                    log.error("recording %s: frame not written: %s", self.log_path.name, exc)
                continue
            if msg.is_rx:
                self.frames_received += 1
            else:
                self.frames_sent += 1
                if msg.arbitration_id == Sync.COB_ID:
                    self.syncs_sent += 1

    def __call__(self, msg: can.Message) -> None:
        self.on_message_received(msg)

    def stop(self) -> None:
        """Called by a stopping ``can.Notifier``; the recording ends with :meth:`finish`, not here."""

    def finish(self, result: Any = None, end_time: float | None = None) -> dict:
        """Close the log and complete the sidecar (result: an ``ExecutionResult`` or a dict). Idempotent."""
        with self._lock:
            if self.finished:
                return self.sidecar
            self.finished = True
            self._queue.put(None)
        self._thread.join()  # every frame enqueued before finish() is written
        with self._lock:
            try:
                self._writer.stop()
            except OSError as exc:  # pragma: no cover - flush failure (disk full)
                self.write_errors += 1
                self.first_write_error = self.first_write_error or f"{type(exc).__name__}: {exc}"
        end = time.time() if end_time is None else end_time
        res = result.to_dict() if hasattr(result, "to_dict") else result
        self.sidecar.update({
            "complete": True,
            "end_time": _utc(end),
            "frames_sent": self.frames_sent,
            "frames_received": self.frames_received,
            "syncs_sent": self.syncs_sent,
            "write_errors": self.write_errors,
            "write_error": self.first_write_error,
            "result": res,
            "log_sha256": file_sha256(self.log_path),
        })
        _write_json_atomic(self.sidecar_path, self.sidecar)
        return self.sidecar

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.finish()


# --------------------------------------------------------------------------- store and retention

def default_directory() -> Path:
    """``$VSGATE_RECORDINGS`` or ``recordings/`` under the working directory."""
    env = os.environ.get(ENV_DIR)
    return Path(env) if env else Path.cwd() / "recordings"


def default_keep() -> int:
    env = os.environ.get(ENV_KEEP)
    if env is None or env == "":
        return DEFAULT_KEEP
    try:
        keep = int(env)
    except ValueError:
        raise RequestError(f"${ENV_KEEP}: {env!r} is not an integer (recordings to keep)") from None
    if keep < 1:
        raise RequestError(f"${ENV_KEEP}: {keep} must be >= 1")
    return keep


def _slug(text: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-.")
    return s[:40] or "run"


class RecordingStore:
    """A recordings directory with retention: at most ``keep`` recordings, the oldest deleted first.

    directory: default :func:`default_directory`; keep: default :func:`default_keep` (20).
    ``wall_clock`` (Unix time, s) names and stamps recordings; inject it for reproducible names.
    ``protect``: files never deleted by retention (the replay tool protects the recording it replays).
    """

    def __init__(self, directory: str | os.PathLike | None = None, keep: int | None = None,
                 wall_clock: Callable[[], float] = time.time, protect: Iterable[str | os.PathLike] = ()):
        self.directory = Path(directory) if directory is not None else default_directory()
        #: files retention never deletes (e.g. the recording being replayed); they still count towards keep
        self.protected = {Path(p).resolve() for p in protect}
        self.keep = default_keep() if keep is None else int(keep)
        if self.keep < 1:
            raise RequestError(f"recordings to keep: {self.keep} must be >= 1")
        self.wall_clock = wall_clock

    def recordings(self) -> list[Path]:
        """Sidecars of the recordings in the directory, oldest first."""
        if not self.directory.is_dir():
            return []
        return sorted(p for p in self.directory.glob(f"*{SIDECAR_SUFFIX}") if _STEM_RE.match(p.stem))

    def new(self, profile: Profile, *, n_samples: int, settle_cycles: int, label: str = "",
            plan_summary: dict | None = None, bus: str = "", channel: str = LOG_CHANNEL) -> Recorder:
        """Start a recording (creates the directory), then apply retention.
        bus: the ``INTERFACE:CHANNEL`` selection, kept in the sidecar; channel: interface name for the log lines."""
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RequestError(f"recordings directory {self.directory}: cannot create it: {exc}") from None
        now = self.wall_clock()
        stamp = _dt.datetime.fromtimestamp(now, _dt.timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
        stem = f"{stamp}-{_slug(profile.name)}" + (f"-{_slug(label)}" if label else "")
        n = 1
        while (self.directory / f"{stem}{SIDECAR_SUFFIX}").exists():
            n += 1
            stem = f"{stamp}-{_slug(profile.name)}-{n}" + (f"-{_slug(label)}" if label else "")
        log_path = self.directory / f"{stem}{LOG_SUFFIX}"
        side_path = self.directory / f"{stem}{SIDECAR_SUFFIX}"
        sidecar = new_sidecar(profile, n_samples=n_samples, settle_cycles=settle_cycles, start_time=now,
                              log_name=log_path.name, label=label, plan_summary=plan_summary)
        sidecar["bus"] = bus
        try:
            rec = Recorder(log_path, side_path, sidecar, channel=channel)
        except OSError as exc:
            raise RequestError(f"recordings directory {self.directory}: cannot write {log_path.name}: {exc}") from None
        self.apply_retention()
        return rec

    def apply_retention(self) -> list[Path]:
        """Delete the oldest recordings beyond ``keep``; returns the deleted sidecars."""
        items = self.recordings()
        doomed = [side for side in items[: max(0, len(items) - self.keep)]
                  if not ({side.resolve(), side.with_suffix(LOG_SUFFIX).resolve()} & self.protected)]
        for side in doomed:
            for p in (side, side.with_suffix(LOG_SUFFIX)):
                try:
                    p.unlink(missing_ok=True)
                except OSError as exc:
                    log.warning("retention: cannot delete %s: %s", p, exc)
        return doomed


# --------------------------------------------------------------------------- decoding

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


def decode_cycles(messages: Iterable[tuple[int | None, can.Message]], profile: Profile,
                  source: str = "frames") -> DecodedCycles:
    """Cycles from ``(line number, message)`` pairs (see module docstring). Raises :class:`RequestError`."""
    node_ids = [d.node_id for d in profile.drives]
    rpdo_col = {rpdo1_cob_id(n): j for j, n in enumerate(node_ids)}
    tpdo_col = {tpdo1_cob_id(n): j for j, n in enumerate(node_ids)}
    dof = len(node_ids)
    targets: list[list[int]] = []
    cws: list[list[int]] = []
    fb: list[list[float]] = []
    sws: list[list[int]] = []
    pending_t: list[int | None] = [None] * dof
    pending_cw: list[int] = [0] * dof
    pending_line: int | None = None
    pending_fb: list[float] = [math.nan] * dof
    pending_sw: list[int] = [-1] * dof
    last_ts: dict[bool, float] = {}
    for line, msg in messages:
        where = _where(source, line)
        ts = msg.timestamp
        # sent frames are stamped by the streamer, received ones by the bus: each direction is monotonic,
        # the two interleave with small inversions
        prev = last_ts.get(msg.is_rx)
        if prev is not None and ts is not None and ts < prev - 1e-9:
            kind = "received" if msg.is_rx else "sent"
            raise RequestError(f"{where}: frames out of order: {kind} frame stamped {ts:.6f} s, earlier than the "
                               f"previous {kind} frame ({prev:.6f} s)")
        if ts is not None:
            last_ts[msg.is_rx] = ts
        if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            continue
        cob = msg.arbitration_id
        if not msg.is_rx:
            if cob == Sync.COB_ID:
                missing = [node_ids[j] for j in range(dof) if pending_t[j] is None]
                if missing:
                    raise RequestError(f"{where}: frames out of order: SYNC of cycle {len(targets)} without an "
                                       f"RPDO1 for node(s) {missing} before it")
                targets.append([int(t) for t in pending_t])  # type: ignore[arg-type]
                cws.append(list(pending_cw))
                fb.append(pending_fb)
                sws.append(pending_sw)
                pending_t = [None] * dof
                pending_fb, pending_sw = [math.nan] * dof, [-1] * dof
                pending_line = None
            elif 0x201 <= cob <= 0x27F:
                j = rpdo_col.get(cob)
                if j is None:
                    raise RequestError(f"{where}: RPDO1 to node {cob - 0x200}, which is not a drive of profile "
                                       f"{profile.name} (node ids {node_ids}): a log from another profile?")
                if len(msg.data) != RPDO1_STRUCT.size:
                    raise RequestError(f"{where}: corrupt RPDO1 to node {node_ids[j]}: {len(msg.data)} data bytes, "
                                       f"expected {RPDO1_STRUCT.size} (controlword + 0x607A target position)")
                if pending_t[j] is not None:
                    raise RequestError(f"{where}: frames out of order: a second RPDO1 to node {node_ids[j]} before "
                                       f"the SYNC of cycle {len(targets)}")
                cw, target = RPDO1_STRUCT.unpack(bytes(msg.data))
                pending_t[j] = target
                pending_cw[j] = cw
                pending_line = pending_line if pending_line is not None else line
        else:
            j = tpdo_col.get(cob)
            if j is not None and targets:
                if len(msg.data) != TPDO1_STRUCT.size:
                    raise RequestError(f"{where}: corrupt TPDO1 from node {node_ids[j]}: {len(msg.data)} data bytes, "
                                       f"expected {TPDO1_STRUCT.size} (statusword + 0x6064 position actual value)")
                sw, pos = TPDO1_STRUCT.unpack(bytes(msg.data))
                if not math.isnan(fb[-1][j]) and any(t is not None for t in pending_t):
                    # the answer to the SYNC about to be logged (the notifier thread logged it before the
                    # streamer logged its copy of that SYNC)
                    pending_fb[j], pending_sw[j] = float(pos), sw
                else:
                    fb[-1][j], sws[-1][j] = float(pos), sw
    if any(t is not None for t in pending_t):
        nodes = [node_ids[j] for j in range(dof) if pending_t[j] is not None]
        raise RequestError(f"{_where(source, pending_line)}: RPDO1 to node(s) {nodes} after the last SYNC (cycle "
                           f"{len(targets)} incomplete): the file is truncated")
    return DecodedCycles(
        targets=np.array(targets, dtype=np.int64).reshape(-1, dof),
        controlwords=np.array(cws, dtype=np.int64).reshape(-1, dof),
        feedback=np.array(fb, dtype=float).reshape(-1, dof),
        statuswords=np.array(sws, dtype=np.int64).reshape(-1, dof),
    )


def _numbered_log(path: Path) -> Iterator[tuple[int, can.Message]]:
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


# --------------------------------------------------------------------------- reading recordings

@dataclass
class Setpoints:
    """Setpoints read from a file, ready to replay.

    trajectory: joint positions (rad) at the profile's servo period (the samples to stream).
    source: the file; kind: 'recording' or 'plan'; sidecar: the recording's sidecar (None for plans).
    cycles: every decoded cycle of a recording (incl. settle and quick-stop cycles), None for plans.
    notes: things the user should know (e.g. recorded under another profile name).
    """

    trajectory: SampledTrajectory
    source: Path
    kind: str
    sidecar: dict | None = None
    cycles: DecodedCycles | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def recorded_feedback(self) -> np.ndarray | None:
        """(n_samples, dof) position actual (counts, NaN if missing) answering each setpoint's SYNC."""
        if self.cycles is None:
            return None
        return self.cycles.feedback[: self.trajectory.n_samples]


def read_sidecar(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise RequestError(f"{path.name}: sidecar not found next to the log; a vsgate recording is a .log with a "
                           f".json sidecar of the same name (profile, node ids, counts mapping)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RequestError(f"{path.name}: sidecar is not valid JSON: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != SIDECAR_FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise RequestError(f"{path.name}: not a vsgate recording sidecar (format {got!r}, expected {SIDECAR_FORMAT!r})")
    return data


def _sidecar_field(side: dict, key: str, name: str, kind: type | tuple):
    if key not in side:
        raise RequestError(f"{name}: sidecar field {key!r} missing")
    v = side[key]
    if not isinstance(v, kind) or isinstance(v, bool):
        raise RequestError(f"{name}: sidecar field {key!r} has the wrong type ({type(v).__name__})")
    return v


def check_sidecar_matches(side: dict, profile: Profile, name: str) -> list[str]:
    """Refuse a recording of another arm: joint count, node ids, counts mapping, servo period.
    Returns notes (e.g. a different profile name with identical drives)."""
    notes = []
    joints = _sidecar_field(side, "joint_count", name, int)
    if joints != profile.dof:
        raise RequestError(f"{name}: recorded with {joints} joints (profile {side.get('profile')!r}), "
                           f"but profile {profile.name} has {profile.dof}")
    nodes = _sidecar_field(side, "node_ids", name, list)
    mine = [d.node_id for d in profile.drives]
    if nodes != mine:
        raise RequestError(f"{name}: recorded for node ids {nodes} (profile {side.get('profile')!r}), "
                           f"but profile {profile.name} has node ids {mine}")
    mapping = _sidecar_field(side, "counts_mapping", name, list)
    for j, d in enumerate(profile.drives):
        rec = mapping[j] if j < len(mapping) else None
        if rec != mapping_dict(d):
            raise RequestError(f"{name}: joint {j} ({profile.joint_names[j]}): recorded counts mapping {rec} differs "
                               f"from profile {profile.name}'s {mapping_dict(d)}; its counts would mean other angles")
    period = _sidecar_field(side, "servo_period", name, (int, float))
    if not math.isclose(period, profile.servo_period, rel_tol=1e-9):
        raise RequestError(f"{name}: recorded at a servo period of {period * 1e3:g} ms, profile {profile.name} "
                           f"streams at {profile.servo_period * 1e3:g} ms")
    if side.get("profile") != profile.name:
        notes.append(f"recorded under profile {side.get('profile')!r}; node ids and counts mapping equal "
                     f"{profile.name}'s")
    return notes


def read_recording(log_path: str | os.PathLike, profile: Profile) -> Setpoints:
    """A recording (``.log`` + ``.json`` sidecar) as setpoints for ``profile`` (see module docstring)."""
    path = Path(log_path)
    if not path.is_file():
        raise RequestError(f"{path}: file not found")
    side_path = path.with_suffix(SIDECAR_SUFFIX)
    side = read_sidecar(side_path)
    notes = check_sidecar_matches(side, profile, path.name)
    cycles = decode_cycles(_numbered_log(path), profile, path.name)
    if not side.get("complete"):
        raise RequestError(f"{path.name}: the recording was never finished (sidecar has no 'complete'; the "
                           f"recording process was killed?); it may be truncated")
    syncs = side.get("syncs_sent")
    if isinstance(syncs, int) and syncs != cycles.n_cycles:
        raise RequestError(f"{path.name}: {cycles.n_cycles} complete cycles in the log, the sidecar recorded "
                           f"{syncs}: the file is truncated or was edited")
    digest = side.get("log_sha256")
    if digest and digest != file_sha256(path):
        raise RequestError(f"{path.name}: SHA-256 of the log differs from the sidecar's: the file was modified "
                           f"or damaged after recording")
    if side.get("write_errors"):
        raise RequestError(f"{path.name}: {side['write_errors']} frame(s) could not be written while recording "
                           f"({side.get('write_error')}); the log is incomplete")
    n_samples = _sidecar_field(side, "n_samples", path.name, int)
    if cycles.n_cycles == 0:
        raise RequestError(f"{path.name}: no setpoint cycles (RPDO1 + SYNC sent by vsgate) in the log")
    enabled = np.all(cycles.controlwords == Controlword.ENABLE_OPERATION, axis=1)
    stop_at = int(np.argmin(enabled)) if not enabled.all() else cycles.n_cycles
    n = min(n_samples, stop_at)
    if n < n_samples:
        notes.append(f"the recorded run was stopped after {n} of {n_samples} samples (quick stop in cycle {stop_at}); "
                     f"replaying those {n}")
    if n < 1:
        raise RequestError(f"{path.name}: the recorded run sent no setpoint before it was stopped")
    counts = cycles.targets[:n]
    q = np.stack([d.to_rad(counts[:, j]) for j, d in enumerate(profile.drives)], axis=1)
    traj = SampledTrajectory(q=q, period=profile.servo_period)
    return Setpoints(traj, path, "recording", side, cycles, notes)


# --------------------------------------------------------------------------- plan files

def read_plan_file(path: str | os.PathLike, profile: Profile) -> Setpoints:
    """A ``vsgate plan --out`` file (``.npz`` or ``.csv``, read by :func:`vsgate.planner.trajectory_io.read_samples`)
    as setpoints for ``profile``: joint count and servo period must match."""
    from vsgate.planner.trajectory_io import read_samples

    p = Path(path)
    if not p.is_file():
        raise RequestError(f"{p}: file not found")
    if p.suffix not in (".npz", ".csv"):
        raise RequestError(f"{p.name}: unknown file type {p.suffix!r}: replay reads a recording (.log with its .json "
                           f"sidecar) or a plan file (.npz, .csv)")
    try:
        samples, planned_for = read_samples(p)
    except (zipfile.BadZipFile, EOFError) as exc:
        raise RequestError(f"{p.name}: cannot read trajectory: {exc}") from None
    q = np.asarray(samples.q, dtype=float)
    period = float(samples.period)
    if q.ndim != 2 or q.shape[1] != profile.dof or q.shape[0] < 1:
        raise RequestError(f"{p.name}: q has shape {q.shape}, profile {profile.name} needs (n, {profile.dof})")
    if not np.all(np.isfinite(q)):  # pragma: no cover - read_samples refuses these already
        raise RequestError(f"{p.name}: q contains non-finite values")
    if not math.isclose(period, profile.servo_period, rel_tol=1e-6):
        raise RequestError(f"{p.name}: sampled every {period * 1e3:g} ms, profile {profile.name} streams at "
                           f"{profile.servo_period * 1e3:g} ms; plan it with \"servo_period\": {profile.servo_period}")
    notes = []
    if planned_for is not None and planned_for != profile.name:
        notes.append(f"planned for profile {planned_for!r}; checked against {profile.name}'s limits")
    return Setpoints(SampledTrajectory(q=q, period=profile.servo_period), p, "plan", notes=notes)


def load_setpoints(path: str | os.PathLike, profile: Profile) -> Setpoints:
    """A recording (``.log``) or a plan file (``.npz``/``.csv``) as setpoints for ``profile``."""
    p = Path(path)
    if p.suffix == LOG_SUFFIX:
        return read_recording(p, profile)
    if p.suffix == SIDECAR_SUFFIX:
        return read_recording(p.with_suffix(LOG_SUFFIX), profile)
    return read_plan_file(p, profile)


def write_plan_npz(path: str | os.PathLike, q: np.ndarray, period: float, profile_name: str = "") -> Path:
    """Write joint positions (rad) sampled every ``period`` s as a plan NPZ in the ``vsgate plan --out``
    layout (:mod:`vsgate.planner.trajectory_io`; qd by finite differences, qdd and tau zero)."""
    from vsgate.planner.trajectory_io import write_samples

    q = np.asarray(q, dtype=float)
    n = q.shape[0]
    qd = np.gradient(q, period, axis=0) if n > 1 else np.zeros_like(q)
    samples = SampledTrajectory(q=q, period=period, qd=qd, qdd=np.zeros_like(q), tau=np.zeros_like(q))
    names = [f"joint{j + 1}" for j in range(q.shape[1] if q.ndim == 2 else 0)]
    files = write_samples(samples, path, profile_name, names)
    return next(f for f in files if f.suffix == ".npz")
