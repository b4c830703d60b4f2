"""Cartesian tool paths (fixed orientation, or an orientation law along s), as joint paths q(s) for toppra.

The path coordinate s is the arc length of the tool point (origin of the profile's ``tool_frame``) in
metres, s ∈ [0, L]. Positions are in the robot base frame (URDF root) in metres; the tool orientation is
constant along the path, a unit quaternion (x, y, z, w) of the tool frame in the base frame.

Construction (:class:`CartesianPath`):

1. Dense samples s_k, evenly spaced, at most ``max_sample_spacing`` (default 0.01 m) apart and at least
   :data:`MIN_SAMPLES` of them.
2. IK at each sample (:mod:`vsgate.planner.geometry.ik`, tolerance 1e-10 m / 1e-10 rad), the first seeded with ``seed``
   (default ``profile.home``), every next one with the Taylor prediction q_k + h q'_k + h²/2 q''_k from
   the previous solution, so the solution follows one branch.
3. Exact derivatives from the Jacobian: J q' = (p'(s), 0) and J q'' = (p''(s), 0) − J̇ q'.
4. Checks at every sample, each failing with :class:`~vsgate.errors.PathError` naming s (m), the tool
   point (m) and, where it applies, the joint: IK not converged (point unreachable with that orientation),
   branch jump (a joint moved more than :data:`BRANCH_JUMP_TOLERANCE` rad away from the prediction),
   singularity (σ_min of the Jacobian below ``IKOptions.min_singular_value``, see :mod:`vsgate.planner.geometry.ik`),
   joint position limit exceeded (also checked at interval midpoints of the interpolant).
5. Between samples q(s) is the piecewise quintic Hermite interpolant of (q, q', q'') at both ends of each
   interval, so the path is C2 and ``path(ss, 1)``, ``path(ss, 2)`` are the exact derivatives of
   ``path(ss, 0)``; ``path(ss, 3)`` is q''' of the interpolant, which jumps at the IK samples
   (``samples_s``). The interpolation error in tool pose is far below the IK tolerance-scale of 1e-6.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import pinocchio as pin

from vsgate.errors import PathError
from vsgate.planner.geometry.ik import IKOptions, ToolKinematics
from vsgate.planner.geometry.orientation import FixedOrientation
from vsgate.planner.geometry.paths import Path, quintic_eval as _quintic_eval
from vsgate.planner.geometry.shortest import MIN_CARTESIAN_LENGTH, short_arc, short_line
from vsgate.profile import Profile

#: fewest IK samples on any Cartesian path
MIN_SAMPLES = 20
#: default largest distance between IK samples along the path (m)
MAX_SAMPLE_SPACING = 0.01
#: largest |q_k − predicted q_k| on any joint between consecutive samples before it counts as a branch jump (rad)
BRANCH_JUMP_TOLERANCE = 0.05
#: s outside [0, L] by at most this much (m) is clipped to the interval; further out is an error
S_TOLERANCE = 1e-9


def _finite_vector(value, n: int, name: str, unit: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise PathError(f"{name}: must be {n} numbers ({unit}), got {value!r}") from None
    if arr.shape != (n,):
        raise PathError(f"{name}: must be {n} numbers ({unit}), got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise PathError(f"{name}: must be finite numbers ({unit}), got {arr.tolist()}")
    return arr


def quaternion_to_rotation(quat_xyzw) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> 3×3 rotation matrix. Raises PathError if not of unit norm."""
    q = _finite_vector(quat_xyzw, 4, "orientation", "quaternion x, y, z, w")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-6:
        raise PathError(f"orientation: quaternion (x, y, z, w) must have unit norm, got |q| = {norm:.6g}")
    x, y, z, w = q / norm
    return pin.Quaternion(w, x, y, z).toRotationMatrix()


def _sample_points(length: float, spacing: float, breaks=()) -> np.ndarray:
    """IK sample coordinates: at least MIN_SAMPLES, at most ``spacing`` apart, and every s in ``breaks``
    among them (where the third derivative jumps, e.g. where a slerp starts, or where a program cuts the
    path for a blend: the interpolant equals the IK solution exactly there)."""
    inner = sorted(float(b) for b in breaks if 1e-9 < b < length - 1e-9)
    knots = [0.0, *inner, float(length)]
    n_total = max(MIN_SAMPLES, int(math.ceil(length / spacing)) + 1)
    parts = []
    for a, b in zip(knots[:-1], knots[1:]):
        n = max(2, int(math.ceil((b - a) / length * (n_total - 1))) + 1)
        parts.append(np.linspace(a, b, n)[:-1])
    return np.concatenate([*parts, [float(length)]])


def _fmt_point(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:.4f}" for v in p) + ") m"


class CartesianPath(Path):
    """Base class: a tool-point curve p(s) (arc length s in m) at fixed orientation, solved by IK.

    ``orientation_law`` (``vsgate.planner.geometry.orientation``) replaces the fixed orientation: R(s) with its
    angular rate ω(s) and ω'(s), which enter the twist of the exact derivatives (J q' = (p', ω)).

    Subclasses define ``length`` before calling ``__init__`` and implement :meth:`points`
    (p, p', p'' for an array of s). Attributes after construction: ``samples_s`` (n,), ``samples_q``,
    ``samples_dq``, ``samples_ddq`` (n, dof) in rad, rad/m, rad/m²; ``min_singular_value`` (smallest σ_min
    at the samples); ``rotation`` (3×3, base frame); ``profile``.
    """

    length: float

    def __init__(self, profile: Profile, orientation=None, seed=None, *, ik_options: IKOptions | None = None,
                 max_sample_spacing: float = MAX_SAMPLE_SPACING, orientation_law=None, breaks=()):
        self.profile = profile
        self.dof = profile.dof
        if self.dof != 6:
            raise PathError(f"Cartesian paths need a 6-joint arm; profile {profile.name} has {self.dof} joints")
        if not (self.length > 1e-9):
            raise PathError(f"path length must be > 0 m, got {self.length!r} m")
        if not (max_sample_spacing > 0):
            raise PathError(f"max_sample_spacing must be > 0 m, got {max_sample_spacing!r}")
        # orientation_law (vsgate.planner.geometry.orientation) turns the tool along the path; else it stays fixed
        if orientation_law is None:
            orientation_law = FixedOrientation(
                quaternion_to_rotation(profile.tool_orientation if orientation is None else orientation))
        self.orientation_law = orientation_law
        self.rotation = orientation_law.at(np.zeros(1))[0][0]  # at s = 0
        seed_q = profile.home if seed is None else _finite_vector(seed, self.dof, "seed", "rad")
        self.ik_options = ik_options or IKOptions()
        self.path_interval = np.array([0.0, float(self.length)])
        self.samples_s = _sample_points(self.length, max_sample_spacing, breaks)
        self._kin = ToolKinematics(profile.model, profile.tool_frame)
        self._solve_samples(np.asarray(seed_q, dtype=float))
        self._build_interpolant()
        self._check_limits_between_samples()

    # ------------------------------------------------------------------ geometry (subclasses)
    def points(self, ss) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tool point p(s) (m), p'(s) (unit tangent) and p''(s) (1/m), each (len(ss), 3), base frame."""
        raise NotImplementedError

    def target_pose(self, s: float) -> pin.SE3:
        """Commanded tool pose at path coordinate s (m), base frame."""
        p, _, _ = self.points(np.array([float(s)]))
        return pin.SE3(np.array(self.orientation_law.at(np.array([float(s)]))[0][0]), p[0])

    # ------------------------------------------------------------------ construction
    def _fail(self, s: float, point: np.ndarray, msg: str):
        raise PathError(f"{type(self).__name__} on {self.profile.name} at s = {s:.4f} m "
                        f"(tool point {_fmt_point(point)}): {msg}")

    def _solve_samples(self, seed: np.ndarray) -> None:
        opts = self.ik_options
        ss = self.samples_s
        pts, dpts, ddpts = self.points(ss)
        rots, omega, domega = self.orientation_law.at(ss)
        n, dof = len(ss), self.dof
        qs, dqs, ddqs = np.empty((n, dof)), np.empty((n, dof)), np.empty((n, dof))
        sigma_min = np.empty(n)
        lower, upper = self.profile.position_limits[:, 0], self.profile.position_limits[:, 1]
        names = self.profile.joint_names
        for k in range(n):
            s, p = float(ss[k]), pts[k]
            if k == 0:
                guess = seed
            else:
                h = ss[k] - ss[k - 1]
                guess = qs[k - 1] + h * dqs[k - 1] + 0.5 * h * h * ddqs[k - 1]
            res = self._kin.solve(pin.SE3(np.array(rots[k]), p), guess, opts)
            if not res.converged:
                where = "from the seed" if k == 0 else f"continuing from s = {ss[k - 1]:.4f} m"
                self._fail(s, p, f"IK did not converge {where} (position error {res.position_error:.3g} m, "
                                 f"orientation error {res.orientation_error:.3g} rad after {res.iterations} "
                                 f"iterations): the pose is out of reach or the seed is on another branch")
            q = res.q
            if k > 0:
                jump = np.abs(q - guess)
                j = int(np.argmax(jump))
                if jump[j] > BRANCH_JUMP_TOLERANCE:
                    self._fail(s, p, f"branch jump: joint {names[j]} moved {q[j] - qs[k - 1][j]:+.4f} rad from "
                                     f"s = {ss[k - 1]:.4f} m, {jump[j]:.3g} rad off the continuous prediction "
                                     f"(tolerance {BRANCH_JUMP_TOLERANCE} rad); the path passes a singularity "
                                     f"or switches IK branch")
            dq, ddq, sigma = self._kin.path_derivatives(q, np.concatenate([dpts[k], omega[k]]),
                                                        np.concatenate([ddpts[k], domega[k]]))
            sigma_min[k] = sigma[-1]
            if sigma[-1] < opts.min_singular_value:
                self._fail(s, p, f"singular pose: smallest singular value of the tool Jacobian "
                                 f"{sigma[-1]:.3g} < {opts.min_singular_value} (q = {np.round(q, 4).tolist()} rad)")
            for j in range(dof):
                if not lower[j] <= q[j] <= upper[j]:
                    self._fail(s, p, f"joint {names[j]} needs {q[j]:.4f} rad, outside its limits "
                                     f"[{lower[j]:.4f}, {upper[j]:.4f}] rad")
            qs[k], dqs[k], ddqs[k] = q, dq, ddq
        self.samples_q, self.samples_dq, self.samples_ddq = qs, dqs, ddqs
        self.sample_singular_values = sigma_min
        self.min_singular_value = float(sigma_min.min())

    def _build_interpolant(self) -> None:
        """Quintic Hermite coefficients per interval in t = (s − s_k)/h: q = Σ c_i tⁱ, shape (n−1, 6, dof)."""
        h = np.diff(self.samples_s)[:, None]
        q0, q1 = self.samples_q[:-1], self.samples_q[1:]
        d0, d1 = self.samples_dq[:-1] * h, self.samples_dq[1:] * h
        a0, a1 = self.samples_ddq[:-1] * h * h, self.samples_ddq[1:] * h * h
        c = np.empty((len(h), 6, self.dof))
        c[:, 0] = q0
        c[:, 1] = d0
        c[:, 2] = 0.5 * a0
        c[:, 3] = -10 * q0 - 6 * d0 - 1.5 * a0 + 10 * q1 - 4 * d1 + 0.5 * a1
        c[:, 4] = 15 * q0 + 8 * d0 + 1.5 * a0 - 15 * q1 + 7 * d1 - a1
        c[:, 5] = -6 * q0 - 3 * d0 - 0.5 * a0 + 6 * q1 - 3 * d1 + 0.5 * a1
        self._h = h[:, 0]
        self._coeffs = c  # (n-1, 6, dof), C-contiguous: the kernel's quintic evaluation reads it
        # the same polynomials as coefficients of t^i for the orders 0..3 side by side, (n-1, 6, 4*dof):
        # several orders at many s are then one batched product with the powers of t (``derivatives``)
        # (a zero-length interval, where two samples coincide, gets no finite entries: no s ever falls in it)
        dof, hh = self.dof, self._h[:, None]
        e = np.zeros((len(hh), 6, 4 * dof))
        with np.errstate(divide="ignore", invalid="ignore"):
            for order in range(4):
                scale = hh ** order
                for i in range(order, 6):
                    e[:, i - order, order * dof:(order + 1) * dof] = math.perm(i, order) * c[:, i] / scale
        self._by_power = e

    def _check_limits_between_samples(self) -> None:
        mids = 0.5 * (self.samples_s[:-1] + self.samples_s[1:])
        qm = self._eval(mids, 0)
        lower, upper = self.profile.position_limits[:, 0], self.profile.position_limits[:, 1]
        bad = np.argwhere((qm < lower) | (qm > upper))
        if len(bad):
            k, j = bad[0]
            p, _, _ = self.points(mids[k:k + 1])
            self._fail(float(mids[k]), p[0], f"joint {self.profile.joint_names[j]} reaches {qm[k, j]:.4f} rad, "
                                             f"outside its limits [{lower[j]:.4f}, {upper[j]:.4f}] rad")

    # ------------------------------------------------------------------ evaluation
    def _eval(self, ss: np.ndarray, order: int) -> np.ndarray:
        return self.derivatives(ss, (order,))[0]

    def derivatives(self, ss, orders=(0, 1, 2)) -> tuple[np.ndarray, ...]:
        """``tuple(self(ss, k) for k in orders)`` for a 1-D ``ss``: each s's IK interval looked up once, and
        every order from one product of the powers of t with the interval's coefficients. The third
        derivative is continuous inside an IK sample interval and jumps at the samples."""
        ss = np.atleast_1d(np.asarray(ss, dtype=float))
        if tuple(orders) == (0, 1, 2) and _quintic_eval is not None:  # the planner's grid rows: one C call
            ss = np.ascontiguousarray(self._checked(ss))
            out = np.empty((3, len(ss), self.dof))
            at, size = out.ctypes.data, 8 * out[0].size
            _quintic_eval(len(self._h), self.dof, self._coeffs.ctypes.data, self.samples_s.ctypes.data,
                          self._h.ctypes.data, len(ss), ss.ctypes.data, at, at + size, at + 2 * size)
            return out[0], out[1], out[2]
        k, t = self._locate(ss)
        dof, lo, hi = self.dof, min(orders), max(orders) + 1
        powers = t[:, None] ** np.arange(6)
        both = np.einsum("mi,mij->mj", powers, self._by_power[k, :, lo * dof:hi * dof])
        return tuple(both[:, (o - lo) * dof:(o - lo + 1) * dof] for o in orders)

    def _checked(self, ss: np.ndarray) -> np.ndarray:
        """``ss`` clipped to the path interval; PathError for a non-finite s or one outside it (m)."""
        s_end = self.path_interval[1]
        if not np.all(np.isfinite(ss)):
            raise PathError(f"s must be finite numbers (m), got {ss[~np.isfinite(ss)][0]!r}")
        if np.any(ss < -S_TOLERANCE) or np.any(ss > s_end + S_TOLERANCE):
            bad = ss[(ss < -S_TOLERANCE) | (ss > s_end + S_TOLERANCE)][0]
            raise PathError(f"s = {float(bad)!r} m is outside the path interval [0, {s_end:.6g}] m")
        return np.clip(ss, 0.0, s_end)

    def _locate(self, ss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(IK sample interval index, t = (s - s_k) / h in it) of each s (m)."""
        ss = self._checked(ss)
        k = np.clip(np.searchsorted(self.samples_s, ss, side="right") - 1, 0, len(self._h) - 1)
        return k, (ss - self.samples_s[k]) / self._h[k]


class LinePath(CartesianPath):
    """Straight tool-point segment from ``start`` to ``end`` (base frame, m): p(s) = start + s·d, d = unit."""

    def __init__(self, profile: Profile, start: Sequence[float], end: Sequence[float], orientation=None, seed=None,
                 **kwargs):
        self.start = _finite_vector(start, 3, "start", "m")
        self.end = _finite_vector(end, 3, "end", "m")
        self.length = float(np.linalg.norm(self.end - self.start))
        if short_line(self.length):  # the validator's limit (vsgate.planner.geometry.shortest)
            raise PathError(f"line start and end coincide ({_fmt_point(self.start)}): {short_line(self.length)}")
        self.direction = (self.end - self.start) / self.length
        super().__init__(profile, orientation, seed, **kwargs)

    def points(self, ss):
        ss = np.atleast_1d(np.asarray(ss, dtype=float))
        p = self.start + ss[:, None] * self.direction
        return p, np.tile(self.direction, (len(ss), 1)), np.zeros((len(ss), 3))


class CirclePath(CartesianPath):
    """Circular arc of the tool point about ``center`` (m) with ``radius`` (m) in the plane ⟂ ``normal``.

    In-plane basis: u = normalised projection of the base x axis onto the plane (of the base y axis if the
    normal is within 1e-6 of ±x), v = n × u, with n the unit normal. The point at angle θ is
    p(θ) = c + r (cos θ u + sin θ v); θ = start_angle + sign(sweep)·s/r for s ∈ [0, r·|sweep|], so a positive
    sweep turns counter-clockwise about n (right-hand rule). Angles in rad; default a full circle.
    """

    def __init__(self, profile: Profile, center: Sequence[float], radius: float, normal: Sequence[float] = (0, 0, 1),
                 start_angle: float = 0.0, sweep: float = 2 * math.pi, orientation=None, seed=None, **kwargs):
        self.center = _finite_vector(center, 3, "center", "m")
        self.radius = float(_finite_vector([radius], 1, "radius", "m")[0])
        if not self.radius >= MIN_CARTESIAN_LENGTH:  # the validator's limits (vsgate.planner.geometry.shortest)
            raise PathError(f"radius: {short_arc(self.radius, 1.0)[1]}")
        n = _finite_vector(normal, 3, "normal", "direction")
        if np.linalg.norm(n) < 1e-9:
            raise PathError(f"normal: must be a non-zero vector, got {n.tolist()}")
        self.normal = n / np.linalg.norm(n)
        self.start_angle = float(_finite_vector([start_angle], 1, "start_angle", "rad")[0])
        self.sweep = float(_finite_vector([sweep], 1, "sweep", "rad")[0])
        if short_arc(self.radius, self.sweep):
            raise PathError("{}: {}".format(*short_arc(self.radius, self.sweep)))
        ref = np.array([1.0, 0.0, 0.0])
        u = ref - (ref @ self.normal) * self.normal
        if np.linalg.norm(u) < 1e-6:
            ref = np.array([0.0, 1.0, 0.0])
            u = ref - (ref @ self.normal) * self.normal
        self.u = u / np.linalg.norm(u)
        self.v = np.cross(self.normal, self.u)
        self.length = self.radius * abs(self.sweep)
        super().__init__(profile, orientation, seed, **kwargs)

    def points(self, ss):
        ss = np.atleast_1d(np.asarray(ss, dtype=float))
        sign = math.copysign(1.0, self.sweep)
        theta = (self.start_angle + sign * ss / self.radius)[:, None]
        cos, sin = np.cos(theta), np.sin(theta)
        radial = cos * self.u + sin * self.v
        p = self.center + self.radius * radial
        dp = sign * (-sin * self.u + cos * self.v)
        ddp = -radial / self.radius
        return p, dp, ddp
