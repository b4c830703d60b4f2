"""The recording file format: names, the sidecar's format tag, and what writer and reader share.

A recording is two files with the same stem in a recordings directory:

``<stem>.log``
    every CAN frame the servo loop sent (direction ``T``) and received during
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
retention policy (:class:`vsgate.recording.writer.RecordingStore`, default keep
the newest :data:`DEFAULT_KEEP`) deletes the oldest pairs first, and only files
that follow this naming.

Writing: :mod:`vsgate.recording.writer`; frames to cycles: :mod:`vsgate.recording.decode`;
files to setpoints: :mod:`vsgate.recording.reader`.
"""
from __future__ import annotations

import hashlib
import re
from pathlib import Path

from vsgate.profile import DriveMapping

SIDECAR_FORMAT = "vsgate-recording/1"
LOG_SUFFIX = ".log"
SIDECAR_SUFFIX = ".json"
#: recordings kept by default (newest first)
DEFAULT_KEEP = 20
#: the channel name written into the log's lines
LOG_CHANNEL = "vsgate"

#: the stem of a recording the store made (and retention may delete)
STEM_RE = re.compile(r"^\d{8}T\d{6}\.\d{6}Z-[A-Za-z0-9_.-]+$")


def mapping_dict(mapping: DriveMapping) -> dict:
    """A drive's counts mapping as the sidecar stores it (and the reader compares it)."""
    return {"node_id": mapping.node_id, "counts_per_rev": mapping.counts_per_rev, "gear_ratio": mapping.gear_ratio,
            "direction": mapping.direction, "zero_offset": mapping.zero_offset}


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file (the sidecar's ``log_sha256``), read in 64 KiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 16), b""):
            h.update(block)
    return h.hexdigest()
