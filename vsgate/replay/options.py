"""What a replay is asked to do (:class:`ReplayOptions`) and the checks on it that need no file."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from vsgate.errors import RequestError
from vsgate.replay.override import check_factor


@dataclass
class ReplayOptions:
    """One replay. Times in s; loops None = forever; rate: time scale (0.5 = half speed); override: the
    speed override at start, 0.01..1 of the (re-timed) recorded speed, changed live by
    :class:`vsgate.replay.live.OverrideControl` (:mod:`vsgate.replay.override`);
    sim_initial: with sim_drives, where the simulated axes stand (``"Q1,...,QN"``, rad; None: the first
    setpoint); record_dir / keep: None for the recording defaults."""

    file: Path
    profile: str
    can: str | None = None
    loops: int | None = 1
    rate: float = 1.0
    override: float = 1.0
    t_from: float | None = None
    t_to: float | None = None
    dry_run: bool = False
    verify: bool = False
    sim_drives: bool = False
    sim_initial: str | None = None
    return_move: bool = False
    record: bool = True
    record_dir: Path | None = None
    keep: int | None = None

    def check(self) -> "ReplayOptions":
        """Refuse values no file could make sense of (errors name the command-line flag); returns self."""
        if self.loops is not None and self.loops < 1:
            raise RequestError(f"--loop: {self.loops} must be >= 1")
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise RequestError(f"--rate: {self.rate} must be a positive number")
        check_factor(self.override, "--override")
        for name, v in (("--from", self.t_from), ("--to", self.t_to)):
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise RequestError(f"{name}: {v} must be a time >= 0 s")
        if self.t_from is not None and self.t_to is not None and not self.t_from < self.t_to:
            raise RequestError(f"--from {self.t_from} must be before --to {self.t_to}")
        if self.sim_initial is not None and not self.sim_drives:
            raise RequestError("--sim-initial needs --sim-drives")
        if self.keep is not None and self.keep < 1:
            raise RequestError(f"--keep: {self.keep} must be >= 1")
        return self


