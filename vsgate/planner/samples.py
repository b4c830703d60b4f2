"""The one trajectory type: joint setpoints sampled every servo period.

The planner produces it (:func:`vsgate.planner.trajectory.resample`), the servo loop checks and sends it,
the recorder writes it and replay reads it back. Sample k is at t = k·period (s). Joint arrays are
(n_samples, dof) in URDF joint order: q rad, qd rad/s, qdd rad/s², tau N·m. Path quantities s, sd, sdd
(path coordinate and its first two time derivatives, in the path's own unit: rad of joint-space chord
or m of tool-point arc length) exist for planned trajectories only; a trajectory read back from a
recording knows only its positions.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

#: the array fields in the order :meth:`SampledTrajectory.to_bytes` writes them
ARRAY_FIELDS = ("q", "qd", "qdd", "tau", "s", "sd", "sdd")
_MAGIC = b"VST1"
#: to_bytes header: magic, period (s), bit mask of the arrays present (bit i: ARRAY_FIELDS[i])
_HEAD = struct.Struct("<4sdB")
#: per array present: ndim (1 or 2), then its shape (rows, columns; columns 0 for a 1-d array)
_SHAPE = struct.Struct("<BII")


@dataclass
class SampledTrajectory:
    """Joint positions ``q`` (n_samples, dof) in rad, one sample every ``period`` s; the rest optional.

    ``qd`` (rad/s), when given, is checked against the velocity limits before streaming too."""

    q: np.ndarray
    period: float
    qd: np.ndarray | None = None
    qdd: np.ndarray | None = None
    tau: np.ndarray | None = None
    s: np.ndarray | None = None
    sd: np.ndarray | None = None
    sdd: np.ndarray | None = None

    @property
    def n_samples(self) -> int:
        return int(np.shape(self.q)[0])

    def __len__(self) -> int:
        return self.n_samples

    @property
    def t(self) -> np.ndarray:
        """(n_samples,) sample times k·period (s)."""
        return np.arange(self.n_samples) * self.period

    @property
    def duration(self) -> float:
        """Time of the last sample (s)."""
        return (self.n_samples - 1) * self.period

    def window(self, k0: int, k1: int) -> "SampledTrajectory":
        """Samples k0..k1-1 (a copy), with every array that is present."""
        cut = {k: None if v is None else np.array(v[k0:k1]) for k, v in self._arrays().items()}
        return SampledTrajectory(period=self.period, **cut)

    def _arrays(self) -> dict[str, np.ndarray | None]:
        return {k: getattr(self, k) for k in ARRAY_FIELDS}

    def to_bytes(self) -> bytes:
        """A compact binary form (period, then every array present as little-endian float64, row-major) for
        handing a trajectory between processes: a memory copy per array where pickle walks objects.
        :meth:`from_bytes` reads it back."""
        arrays = [(i, np.asarray(v, dtype="<f8")) for i, v in enumerate(self._arrays().values()) if v is not None]
        mask = sum(1 << i for i, _ in arrays)
        shapes = b"".join(_SHAPE.pack(a.ndim, a.shape[0], a.shape[1] if a.ndim == 2 else 0) for _, a in arrays)
        return b"".join([_HEAD.pack(_MAGIC, float(self.period), mask), shapes]
                        + [np.ascontiguousarray(a).tobytes() for _, a in arrays])

    @classmethod
    def from_bytes(cls, data: bytes | bytearray | memoryview) -> "SampledTrajectory":
        """The trajectory written by :meth:`to_bytes` (every array its own writable copy)."""
        magic, period, mask = _HEAD.unpack_from(data, 0)
        if magic != _MAGIC:
            raise ValueError("not a SampledTrajectory.to_bytes() buffer")
        present = [k for i, k in enumerate(ARRAY_FIELDS) if mask >> i & 1]
        offset = _HEAD.size
        shapes = []
        for _ in present:
            ndim, rows, cols = _SHAPE.unpack_from(data, offset)
            shapes.append((rows, cols) if ndim == 2 else (rows,))
            offset += _SHAPE.size
        arrays = {}
        for key, shape in zip(present, shapes):
            count = int(np.prod(shape))
            arrays[key] = np.frombuffer(data, dtype="<f8", count=count, offset=offset).reshape(shape).astype(float)
            offset += 8 * count
        if offset != len(data):
            raise ValueError(f"SampledTrajectory buffer of {len(data)} bytes, {offset} expected")
        return cls(period=period, **arrays)

    def then(self, second: "SampledTrajectory") -> "SampledTrajectory":
        """This trajectory followed by ``second`` (same period), one period after this one's last sample.

        Arrays present in both are stacked; an array missing from either is dropped. Both are
        rest-to-rest, so the join holds still for one cycle."""
        if abs(float(self.period) - float(second.period)) > 1e-12:
            raise ValueError(f"cannot join trajectories sampled at {self.period} s and {second.period} s")
        a, b = self._arrays(), second._arrays()
        joined = {k: None if a[k] is None or b[k] is None else np.concatenate([a[k], b[k]], axis=0) for k in a}
        return SampledTrajectory(period=self.period, **joined)

    def to_dict(self) -> dict:
        """JSON-ready: period, t, every joint array present (lists of lists) and the path quantities s, sd, sdd
        where present (lists)."""
        out: dict = {"period": self.period, "t": self.t.tolist()}
        for k in ARRAY_FIELDS:
            v = getattr(self, k)
            if v is not None:
                out[k] = np.asarray(v).tolist()
        return out
