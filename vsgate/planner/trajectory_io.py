"""Writing and reading sampled trajectories (``vsgate plan --out``): CSV and NPZ.

CSV columns: ``t`` (s), then ``q<j>`` (rad), ``qd<j>`` (rad/s), ``qdd<j>`` (rad/s²), ``tau<j>`` (N·m) for
j = 1..dof, one row per servo sample. NPZ arrays: ``t`` (n,), ``q``, ``qd``, ``qdd``, ``tau`` (n, dof),
``period`` (), ``profile`` (str), ``joint_names`` (dof,).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vsgate.errors import RequestError
from vsgate.planner.samples import SampledTrajectory

FIELDS = ("q", "qd", "qdd", "tau")


def write_samples(samples: SampledTrajectory, out: str | Path, profile_name: str, joint_names) -> list[Path]:
    """Write ``out`` as NPZ and CSV (``out`` with its suffix replaced); returns the files written."""
    out = Path(out)
    base = out.with_suffix("") if out.suffix in (".npz", ".csv") else out
    npz, csv = base.with_suffix(".npz"), base.with_suffix(".csv")
    base.parent.mkdir(parents=True, exist_ok=True)
    np.savez(npz, t=samples.t, q=samples.q, qd=samples.qd, qdd=samples.qdd, tau=samples.tau,
             period=np.float64(samples.period), profile=np.str_(profile_name),
             joint_names=np.array(list(joint_names), dtype=str))
    dof = samples.q.shape[1]
    header = ",".join(["t"] + [f"{f}{j + 1}" for f in FIELDS for j in range(dof)])
    table = np.column_stack([samples.t] + [getattr(samples, f) for f in FIELDS])
    np.savetxt(csv, table, delimiter=",", header=header, comments="", fmt="%.12g")
    return [npz, csv]


def read_samples(path: str | Path) -> tuple[SampledTrajectory, str | None]:
    """Read a file written by :func:`write_samples` (NPZ or CSV) -> (samples, profile name or None)."""
    path = Path(path)
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                t, q = z["t"], z["q"]
                qd = z["qd"] if "qd" in z else np.gradient(q, t, axis=0)
                qdd = z["qdd"] if "qdd" in z else np.zeros_like(q)
                tau = z["tau"] if "tau" in z else np.zeros_like(q)
                period = float(z["period"]) if "period" in z else float(np.median(np.diff(t)))
                profile = str(z["profile"]) if "profile" in z else None
        elif path.suffix == ".csv":
            with open(path) as f:
                header = f.readline().strip().split(",")
            data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
            if header[0] != "t" or (len(header) - 1) % 4 or data.shape[1] != len(header):
                raise RequestError(f"{path.name}: not a vsgate trajectory CSV (header {header[:3]}...)")
            dof = (len(header) - 1) // 4
            t = data[:, 0]
            q, qd, qdd, tau = (data[:, 1 + k * dof: 1 + (k + 1) * dof] for k in range(4))
            period = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
            profile = None
        else:
            raise RequestError(f"{path.name}: unknown trajectory format (want .npz or .csv)")
    except (OSError, ValueError, KeyError) as exc:
        raise RequestError(f"{path.name}: cannot read trajectory: {exc}") from None
    if q.ndim != 2 or len(t) != len(q) or len(t) < 2:
        raise RequestError(f"{path.name}: trajectory arrays have inconsistent shapes t{t.shape} q{q.shape}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise RequestError(f"{path.name}: trajectory contains non-finite values")
    dt = np.diff(t)
    if np.any(dt <= 0) or np.max(np.abs(dt - period)) > 1e-6 * max(period, 1e-9) + 1e-9:
        raise RequestError(f"{path.name}: samples are not evenly spaced at {period} s")
    return SampledTrajectory(q=q, period=period, qd=qd, qdd=qdd, tau=tau), profile
