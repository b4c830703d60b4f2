"""The gateway's and the demo's recordings as the console lists them, serves them and replays them as a dry run.

A recording is a candump ``.log`` and its JSON sidecar in a recordings directory
(:class:`vsgate.recording.writer.RecordingStore`). The console reads two, each entry saying which (``source``):
``gateway``, the gateway's directory (``--record-dir``, default ``$VSGATE_RECORDINGS`` or ``./recordings``), and
``demo``, the demo's (``--demo-record-dir``, default that directory's ``demo/`` subdirectory, where ``vsgate
demo`` records with a retention of its own).
The summary per recording: start time, profile, label, duration (s: samples sent × servo period, else the
planned samples), result (``finished``, ``stopped``, ``fault`` or ``incomplete``), peak following error
(rad, the largest over the joints) and the fault or stop cause. The dry run is ``vsgate replay --dry-run``'s:
read and check the file against its profile (:func:`vsgate.replay.prepare`), nothing sent on any bus.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from vsgate.errors import VsgateError
from vsgate.profile import load_profile
from vsgate.recording.format import LOG_SUFFIX, SIDECAR_SUFFIX
from vsgate.recording.writer import RecordingStore

#: the sources listed: the gateway's directory, and the demo's (vsgate.commands.demo.DEMO_RECORDINGS, the
#: subdirectory ``vsgate demo`` records in by default; not imported: that module pulls in the planner)
GATEWAY, DEMO = "gateway", "demo"


def _result(side: dict) -> dict:
    res = side.get("result") or {}
    return res if isinstance(res, dict) else {}


def summary(sidecar_path: Path, source: str = GATEWAY) -> dict[str, Any]:
    """One recording's summary (see the module docstring); an unreadable sidecar says so in ``error``."""
    name = sidecar_path.stem
    out: dict[str, Any] = {"name": name, "log": name + LOG_SUFFIX, "sidecar": name + SIDECAR_SUFFIX,
                           "source": source, "directory": str(sidecar_path.parent)}
    try:
        side = json.loads(sidecar_path.read_text())
    except (OSError, ValueError) as exc:
        return {**out, "error": f"unreadable sidecar: {exc}"}
    res = _result(side)
    stats = res.get("stats") or {}
    period = float(side.get("servo_period") or 0.0)
    samples = stats.get("samples_sent", side.get("n_samples"))
    peaks = [p for p in (stats.get("peak_following_error") or []) if isinstance(p, (int, float))]
    cause = res.get("cause") or stats.get("stop_cause")
    out.update(start_time=side.get("start_time"), profile=side.get("profile"), label=side.get("label", ""),
               duration=None if samples is None or not period else float(samples) * period,
               result=res.get("outcome") or ("incomplete" if not side.get("complete") else "unknown"),
               peak_following_error=max(peaks) if peaks else None,
               overruns=stats.get("overruns"), cause=(cause or {}).get("message") if isinstance(cause, dict) else None)
    return out


class Recordings:
    """The gateway's recordings directory (default: the gateway's default, ``$VSGATE_RECORDINGS`` or
    ``./recordings``) and the demo's (default: its ``demo/`` subdirectory), listed together."""

    def __init__(self, directory: str | Path | None = None, demo_directory: str | Path | None = None):
        self.store = RecordingStore(directory)
        demo = Path(demo_directory) if demo_directory is not None else self.store.directory / DEMO
        #: source name -> its store, in the order a name is looked up (the demo's once, where it is the same)
        self.stores = {GATEWAY: self.store}
        if demo.resolve() != self.store.directory.resolve():
            self.stores[DEMO] = RecordingStore(demo)

    @property
    def directory(self) -> Path:
        return self.store.directory

    @property
    def directories(self) -> dict[str, str]:
        return {source: str(store.directory) for source, store in self.stores.items()}

    def _sidecars(self) -> list[tuple[str, Path]]:
        """(source, sidecar) of every recording of every source, oldest first (the names start with the UTC
        start time, so they sort across directories)."""
        items = [(source, side) for source, store in self.stores.items() for side in store.recordings()]
        return sorted(items, key=lambda item: item[1].name)

    def list(self) -> list[dict]:
        """Summaries of both sources, newest first; each says its ``source`` and ``directory``."""
        return [summary(side, source) for source, side in reversed(self._sidecars())]

    def file(self, name: str) -> Path:
        """The ``.log`` or ``.json`` file called ``name`` of a listed recording; refuses any other name."""
        for _source, side in self._sidecars():
            for path in (side, side.with_suffix(LOG_SUFFIX)):
                if path.name == name:
                    return path
        raise VsgateError(f"no recording file {name!r} in {' or '.join(self.directories.values())}")

    def dry_run(self, name: str) -> dict[str, Any]:
        """The replay dry run of recording ``name`` (its stem or its log's file name): duration, bus load and
        peaks per joint, or the refusal (``ok`` false, ``error``), as ``vsgate replay --dry-run`` prints."""
        from vsgate.replay import ReplayOptions, prepare  # here: it pulls in scipy and the CAN stack (s at start)

        log = self.file(name if name.endswith(LOG_SUFFIX) else name + LOG_SUFFIX)
        try:
            side = json.loads(log.with_suffix(SIDECAR_SUFFIX).read_text())
            profile = load_profile(side["profile"])
            plan = prepare(ReplayOptions(file=log, profile=side["profile"], dry_run=True).check(), profile)
        except (VsgateError, KeyError, OSError, ValueError) as exc:
            return {"ok": False, "name": name, "error": f"{type(exc).__name__}: {exc}"}
        joints = [{"joint": n, "peak_velocity": float(plan.peak_velocity[j]),
                   "velocity_fraction": float(plan.peak_velocity[j] / profile.velocity_limits[j]),
                   "peak_acceleration": float(plan.peak_acceleration[j]),
                   "acceleration_fraction": float(plan.peak_acceleration[j] / profile.acceleration_limits[j])}
                  for j, n in enumerate(profile.joint_names)]
        return {"ok": True, "name": name, "samples": int(plan.trajectory.n_samples),
                "period": float(plan.trajectory.period), "duration": float(plan.loop_duration),
                "bus_load": plan.bus_load.describe(), "notes": list(plan.setpoints.notes), "joints": joints,
                "verdict": "replayable: every check passed (dry run, nothing sent on the bus)"}
