"""One log format for every console command: a timestamp on every line, the command named.

    2026-12-22 04:35:02,239 vsgate replay: WARNING vsgate.streaming.loop_cycle: ...

Commands that log call :func:`configure` first (``vsgate serve`` and ``vsgate sim-drives`` configure
their own, with the same timestamp). WARNING by default: faults, lost heartbeats, a simulator behind real
time; ``verbose`` INFO.
"""
from __future__ import annotations

import logging

#: the format of every command's log lines (stderr)
FORMAT = "%(asctime)s {command}: %(levelname)s %(name)s: %(message)s"


def configure(command: str, verbose: bool = False) -> None:
    """Timestamped log lines on stderr for ``command`` (e.g. "vsgate replay"), unless logging is
    configured already (a caller embedding the command keeps its own)."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format=FORMAT.format(command=command))
