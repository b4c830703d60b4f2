"""Tool-point curves of program moves (base frame, m) and the Cartesian path that follows one by IK.

A curve has ``length`` (m) and ``points(ss) -> (p, p', p'')`` at path coordinates s ∈ [0, length], each
(len(ss), 3): position (m), tangent (unit for lines and arcs, whose s is arc length) and p'' (1/m).
"""
from __future__ import annotations

import math

import numpy as np

from vsgate.planner.geometry.cartesian import CartesianPath


class LineCurve:
    """p(s) = p0 + s·d from p0 to p1, d the unit direction."""

    def __init__(self, p0, p1):
        self.p0, self.p1 = np.asarray(p0, float), np.asarray(p1, float)
        self.length = float(np.linalg.norm(self.p1 - self.p0))
        self.direction = (self.p1 - self.p0) / self.length if self.length > 0 else np.zeros(3)

    def points(self, ss):
        ss = np.atleast_1d(np.asarray(ss, float))
        return self.p0 + ss[:, None] * self.direction, np.tile(self.direction, (len(ss), 1)), np.zeros((len(ss), 3))


class ArcCurve:
    """p(θ) = c + r (cos θ u + sin θ v), θ = sign(sweep)·s/r, s ∈ [0, r|sweep|]: counter-clockwise about
    n = u × v for a positive sweep. u, v orthonormal (base frame); the arc starts at c + r u."""

    def __init__(self, center, u, v, radius: float, sweep: float):
        self.center, self.u, self.v = np.asarray(center, float), np.asarray(u, float), np.asarray(v, float)
        self.radius, self.sweep = float(radius), float(sweep)
        self.length = self.radius * abs(self.sweep)

    def points(self, ss):
        ss = np.atleast_1d(np.asarray(ss, float))
        sign = math.copysign(1.0, self.sweep)
        theta = (sign * ss / self.radius)[:, None]
        radial = np.cos(theta) * self.u + np.sin(theta) * self.v
        tangent = sign * (-np.sin(theta) * self.u + np.cos(theta) * self.v)
        return self.center + self.radius * radial, tangent, -radial / self.radius


def arc_through(p0, via, end) -> ArcCurve:
    """The arc from p0 through ``via`` to ``end``; ValueError (with the reason) if they are collinear."""
    a, b, c = (np.asarray(x, float) for x in (p0, via, end))
    ab, ac = b - a, c - a
    n = np.cross(ab, ac)
    nn = float(n @ n)
    if nn < 1e-18 * max(float(ab @ ab) * float(ac @ ac), 1e-30) or nn < 1e-24:
        raise ValueError("start, via and end are collinear (or coincide): no arc through them")
    center = a + (float(ac @ ac) * np.cross(n, ab) + float(ab @ ab) * np.cross(ac, n)) / (2.0 * nn)
    radius = float(np.linalg.norm(a - center))
    u = (a - center) / radius
    normal = n / math.sqrt(nn)
    v = np.cross(normal, u)
    rel = c - center
    sweep = math.atan2(float(rel @ v), float(rel @ u)) % (2 * math.pi)  # A → B → C is counter-clockwise about n
    return ArcCurve(center, u, v, radius, sweep)


def arc_about(p0, center, normal, sweep: float) -> ArcCurve:
    """The arc from p0 about ``center`` in the plane ⟂ ``normal`` through p0; ValueError if p0 is off
    that plane (by more than 1 µm) or on the centre."""
    p0, c = np.asarray(p0, float), np.asarray(center, float)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    d = p0 - c
    off = float(d @ n)
    if abs(off) > 1e-6:
        raise ValueError(f"the move starts {off:.6g} m off the arc's plane (through the centre, normal to "
                         f"\"normal\"): the start must lie in it")
    d = d - off * n
    radius = float(np.linalg.norm(d))
    if radius < 1e-6:
        raise ValueError("the move starts on the centre (radius 0)")
    u = d / radius
    return ArcCurve(c, u, np.cross(n, u), radius, sweep)


class CurvePath(CartesianPath):
    """A curve followed by the tool point, with an orientation law (``vsgate.planner.geometry.orientation``),
    solved by IK from ``seed`` (rad): joint path q(s) with exact q', q'' (see ``vsgate.planner.geometry.cartesian``)."""

    def __init__(self, profile, curve, orientation_law, seed, breaks=(), **kwargs):
        self.curve = curve
        self.length = float(curve.length)
        breaks = (*breaks, *getattr(orientation_law, "breaks", ()))
        super().__init__(profile, seed=seed, orientation_law=orientation_law, breaks=breaks, **kwargs)

    def points(self, ss):
        return self.curve.points(ss)
