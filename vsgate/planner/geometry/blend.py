"""G2 corner blends: a quintic Hermite curve between a point on each neighbour of a corner.

At a corner with blend radius r each neighbour is cut where it is at distance r from the corner, the
cut nearest the corner (``distance_cut``; Euclidean distance of the tool point in m for Cartesian
moves, of the joint vector in rad for joint moves). The blend y(u), u ∈ [0, ℓ] with ℓ = the chord between
the cut points (or a fraction of it, see ``corner_blend``), is the quintic whose value, first and second derivative at both ends equal the
neighbours' (y, y', y'') at their cut points: the program path is C2 in its path coordinate there, so
joint velocities and accelerations are continuous through the blend (G2 in the tool path: tangent and
curvature match). Cartesian blends are solved by IK like every Cartesian move (reachability, joint
limits, singularities); joint blends are checked against the position limits. A blend that leaves the
ball of radius r about its corner is refused (``BlendError``).
"""
from __future__ import annotations

import numpy as np

from vsgate.planner.geometry.paths import Path

#: samples per blend for the within-radius and joint-limit checks
CHECK_SAMPLES = 200
#: samples along a move to find where it leaves the blend radius
CUT_SAMPLES = 401
#: blend parameter lengths tried, as fractions of the chord between the cut points
LENGTH_FACTORS = (1.0, 0.85, 0.7, 0.55, 0.4)


class BlendError(ValueError):
    """A blend that cannot be built; the message says why (the program builder adds the move and field)."""


class QuinticHermite:
    """y(u) on [0, ℓ] with y, y', y'' given at both ends (each (d,)); ``eval(us, order)`` for order 0…3."""

    def __init__(self, y0, d0, a0, y1, d1, a1, length: float):
        if not length > 0:
            raise BlendError("the blend's ends coincide (the moves reverse at the corner)")
        h = float(length)
        y0, y1 = np.asarray(y0, float), np.asarray(y1, float)
        d0, d1 = np.asarray(d0, float) * h, np.asarray(d1, float) * h
        a0, a1 = np.asarray(a0, float) * h * h, np.asarray(a1, float) * h * h
        self.length = h
        self.c = np.array([y0, d0, 0.5 * a0,
                           -10 * y0 - 6 * d0 - 1.5 * a0 + 10 * y1 - 4 * d1 + 0.5 * a1,
                           15 * y0 + 8 * d0 + 1.5 * a0 - 15 * y1 + 7 * d1 - a1,
                           -6 * y0 - 3 * d0 - 0.5 * a0 + 6 * y1 - 3 * d1 + 0.5 * a1])  # (6, d) in t = u/ℓ

    def eval(self, us, order: int = 0) -> np.ndarray:
        t = np.clip(np.atleast_1d(np.asarray(us, float)) / self.length, 0.0, 1.0)[:, None]
        c, h = self.c, self.length
        if order == 0:
            return c[0] + t * (c[1] + t * (c[2] + t * (c[3] + t * (c[4] + t * c[5]))))
        if order == 1:
            return (c[1] + t * (2 * c[2] + t * (3 * c[3] + t * (4 * c[4] + t * 5 * c[5])))) / h
        if order == 2:
            return (2 * c[2] + t * (6 * c[3] + t * (12 * c[4] + t * 20 * c[5]))) / h ** 2
        return (6 * c[3] + t * (24 * c[4] + t * 60 * c[5])) / h ** 3


def distance_cut(position, corner, a: float, b: float, radius: float) -> float | None:
    """The s between a and b nearest a (a may be > b) where ‖position(s) − corner‖ first reaches
    ``radius``; None if it never does. ``position(ss)`` gives (len(ss), d)."""
    corner = np.asarray(corner, float)

    def dist(ss):
        return np.linalg.norm(position(np.asarray(ss, float)) - corner, axis=1)

    ss = np.linspace(a, b, CUT_SAMPLES)
    d = dist(ss)
    hit = np.nonzero(d >= radius)[0]
    if not hit.size:
        return None
    i = int(hit[0])
    if i == 0:
        return float(a)
    lo, hi = ss[i - 1], ss[i]  # dist(lo) < radius ≤ dist(hi)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if dist([mid])[0] < radius:
            lo = mid
        else:
            hi = mid
    return float(hi)


def max_distance(position, corner, a: float, b: float) -> float:
    """Largest ‖position(s) − corner‖ over s ∈ [a, b] (sampled): the largest radius a cut can have there."""
    ss = np.linspace(a, b, CUT_SAMPLES)
    return float(np.linalg.norm(position(ss) - np.asarray(corner, float), axis=1).max())


def corner_blend(path_in, s_in: float, path_out, s_out: float, corner, radius: float,
                 evaluate=None) -> QuinticHermite:
    """The quintic between ``path_in`` at ``s_in`` and ``path_out`` at ``s_out`` (``evaluate(path, s, order)``
    gives y, y', y''; default ``path(s, order)``) that stays within ``radius`` of ``corner``.

    The parameter length ℓ scales the end tangents (y' is per unit u, so every ℓ is C2 at the ends);
    ℓ = the chord is tried first, shorter ones (``LENGTH_FACTORS``) where that one bulges out of the ball.
    """
    ev = evaluate or (lambda p, s, k: p(s, k))
    ends = [[np.asarray(ev(p, s, k), float).reshape(-1) for k in (0, 1, 2)] for p, s in ((path_in, s_in),
                                                                                           (path_out, s_out))]
    (y0, d0, a0), (y1, d1, a1) = ends
    chord = float(np.linalg.norm(y1 - y0))
    worst = 0.0
    for factor in LENGTH_FACTORS:
        q = QuinticHermite(y0, d0, a0, y1, d1, a1, factor * chord)
        dist = np.linalg.norm(q.eval(np.linspace(0.0, q.length, CHECK_SAMPLES)) - np.asarray(corner, float), axis=1)
        if dist.max() <= radius * (1 + 1e-9) + 1e-12:
            return q
        worst = dist.max() if factor == LENGTH_FACTORS[0] else worst
    raise BlendError(f"the blend curve passes {worst:.6g} from the corner, outside the radius "
                     f"{radius:.6g} (the neighbours turn too sharply inside the blend zone)")


class QuinticCurve:
    """A Cartesian blend as a curve for ``CurvePath``: p(u) = the quintic, u ∈ [0, ℓ] (m, close to arc length)."""

    def __init__(self, quintic: QuinticHermite):
        self.quintic = quintic
        self.length = quintic.length

    def points(self, ss):
        return self.quintic.eval(ss, 0), self.quintic.eval(ss, 1), self.quintic.eval(ss, 2)


class JointBlendPath(Path):
    """A joint-space blend q(u) = the quintic (rad), u ∈ [0, ℓ] (rad of joint-space chord)."""

    def __init__(self, quintic: QuinticHermite, position_limits: np.ndarray):
        self.quintic = quintic
        self.dof = quintic.c.shape[1]
        self.path_interval = np.array([0.0, quintic.length])
        q = quintic.eval(np.linspace(0.0, quintic.length, CHECK_SAMPLES))
        bad = (q < position_limits[:, 0]) | (q > position_limits[:, 1])
        if bad.any():
            k, j = np.argwhere(bad)[0]
            raise BlendError(f"the blend takes joint {j + 1} to {q[k, j]:.6g} rad, outside its limits "
                             f"[{position_limits[j, 0]:.6g}, {position_limits[j, 1]:.6g}]")

    def _eval(self, ss: np.ndarray, order: int) -> np.ndarray:
        return self.quintic.eval(ss, order)
