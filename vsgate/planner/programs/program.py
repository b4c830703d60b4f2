"""A robot program as one path: its pieces (trimmed moves and blends) laid end to end in s.

The program's path coordinate s runs over every piece in order; on each piece it is that piece's own
coordinate plus the piece's offset (m on Cartesian pieces, rad of joint-space chord on joint pieces: s
is a parameter, the planner needs no common unit). At a piece boundary the piece that starts there is
evaluated (pieces are half-open [start, end), the last one closed). Boundaries between a move and its
blend are C2; ``stops`` are the exact stops (s where q' may jump; the plan is at rest there).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vsgate.planner.geometry.paths import Path


class SubPath(Path):
    """path restricted to [a, b] of its coordinate, re-based to start at 0."""

    def __init__(self, path, a: float, b: float):
        self.base, self.a = path, float(a)
        self.dof = path.dof
        self.path_interval = np.array([0.0, float(b) - float(a)])

    def _eval(self, ss: np.ndarray, order: int) -> np.ndarray:
        return self.base(np.clip(ss, 0.0, self.path_interval[1]) + self.a, order)


@dataclass
class Piece:
    """One piece of a program: ``kind`` "move" or "blend"; ``move`` the index of its move (for a blend the
    move whose end it rounds); ``limits`` the scales on it (a blend takes the smaller of its two moves');
    ``grid`` its number of grid segments; ``start`` its offset in the program's s."""

    kind: str
    move: int
    path: Path
    limits: dict
    grid: int
    start: float = 0.0

    @property
    def length(self) -> float:
        return float(self.path.path_interval[1])

    @property
    def end(self) -> float:
        return self.start + self.length


class ProgramPath(Path):
    """The pieces end to end; ``stops`` the s of the exact stops inside the program (ascending)."""

    def __init__(self, pieces: list[Piece], stops: list[float] | None = None):
        self.pieces, self.stops = pieces, list(stops or [])
        offset = 0.0
        for p in self.pieces:
            p.start = offset
            offset += p.length
        self.dof = self.pieces[0].path.dof
        self.path_interval = np.array([0.0, offset])
        self._starts = np.array([p.start for p in self.pieces])

    def piece_index(self, ss) -> np.ndarray:
        """Index of the piece each s falls in (the one starting there at a boundary)."""
        return np.clip(np.searchsorted(self._starts, np.asarray(ss, float), side="right") - 1,
                       0, len(self.pieces) - 1)

    def _eval(self, ss: np.ndarray, order: int) -> np.ndarray:
        idx = self.piece_index(ss)
        out = np.empty((len(ss), self.dof))
        for k in np.unique(idx):
            sel = idx == k
            piece = self.pieces[k]
            out[sel] = piece.path(np.clip(ss[sel] - piece.start, 0.0, piece.length), order)
        return out
