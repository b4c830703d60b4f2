"""Files to setpoints: recordings (:func:`read_recording`, checked against the profile) and plan files
(:func:`read_plan_file`); :func:`load_setpoints` picks by suffix.

A recording's targets (counts) become rad with the profile's :class:`vsgate.profile.DriveMapping`; its
sidecar must match the profile (joint count, node ids, counts mapping, servo period), its log must be
complete (cycle count and SHA-256 as in the sidecar). Plan files written by ``vsgate plan --out`` are
setpoints too (through :mod:`vsgate.planner.trajectory_io`): NPZ or CSV of joint positions (rad) at the
servo period. Every refusal is a :class:`vsgate.errors.RequestError` naming the file.
"""
from __future__ import annotations

import json
import math
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.cia402_objects import Controlword
from vsgate.errors import RequestError
from vsgate.planner.samples import SampledTrajectory
from vsgate.profile import Profile
from vsgate.recording.decode import DecodedCycles, decode_cycles, numbered_log
from vsgate.recording.format import LOG_SUFFIX, SIDECAR_FORMAT, SIDECAR_SUFFIX, file_sha256, mapping_dict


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
    """A recording's sidecar (:data:`SIDECAR_FORMAT`); a missing, unreadable or foreign file is a RequestError."""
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
    cycles = decode_cycles(numbered_log(path), profile, path.name)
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
