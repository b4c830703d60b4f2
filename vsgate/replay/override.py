"""Speed override of a replay: the recorded motion played back along a time-warp (pure functions, no bus).

A recording knows only its positions q_k at recorded times k·p. Playing it at a speed override means
sending, every servo period p, the recording at a *recorded time* τ that advances by r·p per period,
where r (recorded seconds per real second) is the playback rate: r = 1 sends the recorded samples, a
constant r = f plays the motion f × as fast (f < 1: slower) along the same path.

* **Interpolation** between the recorded samples: a cubic spline through them (scipy ``CubicSpline``,
  clamped to zero velocity at an end at rest, i.e. whose first step from a standstill is within the
  acceleration limits, not-a-knot otherwise); on the recorded grid (τ a multiple of p) the recorded sample
  itself, so a factor of 1 reproduces the recording exactly.
* **Transition** (a change of factor during a run): q̇ = r·q̇_rec and q̈ = r²·q̈_rec + ṙ·q̇_rec, so r
  ramps from its current value to the new one, one step per period, each step as large as the
  acceleration limits allow. The room is taken on the samples that would be sent: with the rate
  unchanged, the next sample gives the finite-difference acceleration A0 (≈ r²·q̈_rec), and changing
  the rate by Δr changes it by Δr·q̇_rec/p (q̇_rec of the spline, by finite differences in effect), so per
  joint Δr may use the room a_max ∓ A0 on the side its sign pushes to; the step toward the target is
  the largest one every joint allows (checked once more on the exact sample and corrected). Where no
  joint leaves room (a recording braking at its limit at r = 1), the step is a floor of
  :data:`FLOOR_FRACTION` of the slowest ramp rate a_max / max|q̇_rec|, which moves the acceleration by at
  most that fraction of its limit, so a ramp always finishes; it also ends at the recording's end.
* **Landing:** the run must end exactly at the recording's last sample at rest. The ramp aims at the
  landing rate r_land = R / (m·p) ≤ f, R the recorded time left, m = ceil(R / (f·p)) periods, and once
  there, the rest is sent at that constant rate and reaches τ = T on a sample. Where that constant rest
  would exceed an acceleration limit (a factor near 1 off the recorded grid, where the spline overshoots
  the recorded accelerations by a few per cent), the per-step rule runs to the end instead.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from vsgate.errors import RequestError
from vsgate.planner.samples import SampledTrajectory

MIN_FACTOR = 0.01
MAX_FACTOR = 1.0
#: the floor of a ramp step, as a fraction of the slowest ramp rate a_max / max|q̇_rec| (see the module doc)
FLOOR_FRACTION = 5e-4
_GRID = 1e-9  # τ within this many periods of a recorded sample is that sample


def check_factor(factor: float, what: str = "--override") -> float:
    """``factor`` if 0.01 <= factor <= 1, else a RequestError naming it and ``what``."""
    f = float(factor)
    if not (math.isfinite(f) and MIN_FACTOR <= f <= MAX_FACTOR):
        raise RequestError(f"{what}: {factor!r} is not a speed override between {MIN_FACTOR:g} and "
                           f"{MAX_FACTOR:g} (1 % to 100 % of the recorded speed)")
    return f


def parse_factor(text: str) -> float:
    """An override typed by the operator: ``"50%"`` or ``"50"`` (a number above 1: percent) or ``"0.5"``
    (a fraction); 1 is 100 %. Raises RequestError naming the text when it is no factor in [0.01, 1]."""
    s = text.strip()
    percent = s.endswith("%")
    try:
        v = float(s[:-1] if percent else s)
    except ValueError:
        raise RequestError(f"override: {text.strip()!r} is not a number (type 50, 50% or 0.5)") from None
    if percent or v > 1.0:
        v /= 100.0
    return check_factor(v, f"override {text.strip()!r}")


def step_factor(factor: float, up: bool) -> float:
    """Halving (down) or doubling (up), clipped to [0.01, 1]."""
    return float(min(MAX_FACTOR, max(MIN_FACTOR, factor * (2.0 if up else 0.5))))


class Recorded:
    """The motion being replayed, as a function of recorded time τ (s): positions on the spline, and the
    per-joint acceleration limits (rad/s²) a warp of it must respect."""

    def __init__(self, traj: SampledTrajectory, acceleration_limits: np.ndarray):
        self.traj = traj
        self.q = np.asarray(traj.q, dtype=float)
        self.period = float(traj.period)
        self.n = traj.n_samples
        self.T = (self.n - 1) * self.period
        self.a_max = np.asarray(acceleration_limits, dtype=float)
        self.spline = _spline(self.q, self.period, self.a_max)
        v = np.abs(np.diff(self.q, axis=0)).max(axis=0) / self.period if self.n > 1 else np.zeros(self.q.shape[1])
        #: the floor of a ramp step (1/s): FLOOR_FRACTION of the slowest ramp a_max / max|q̇_rec| over the joints
        self.rate_floor = FLOOR_FRACTION * float(np.min(self.a_max / np.maximum(v, 1e-9)))

    def at(self, tau) -> np.ndarray:
        """Positions at recorded time(s) ``tau`` (s): the recorded sample on the grid, the spline between."""
        tau = np.clip(np.asarray(tau, dtype=float), 0.0, self.T)
        out = np.array(self.spline(tau))
        k = np.rint(tau / self.period).astype(int)
        on = np.abs(tau / self.period - k) < _GRID
        if tau.ndim == 0:
            return self.q[int(k)].copy() if on else out
        out[on] = self.q[k[on]]
        return out

    def velocity(self, tau: float) -> np.ndarray:
        return np.asarray(self.spline(min(max(tau, 0.0), self.T), 1))


def _spline(q: np.ndarray, p: float, a_max: np.ndarray):
    """The cubic spline through the samples, clamped to zero velocity at an end at rest: one whose first
    step stays within the acceleration limits from (or to) a standstill, as the replay's checks require."""
    n = q.shape[0]
    if n < 2:
        return lambda tau, nu=0: np.broadcast_to(q[0] * (nu == 0), np.shape(tau) + q.shape[1:])
    t = np.arange(n) * p
    rest = (1, np.zeros(q.shape[1]))
    at_rest = lambda d: bool(np.all(np.abs(d) <= a_max * p * p * (1 + 1e-3)))  # noqa: E731
    start = rest if at_rest(q[1] - q[0]) else "not-a-knot"
    end = rest if at_rest(q[-1] - q[-2]) else "not-a-knot"
    try:
        return CubicSpline(t, q, axis=0, bc_type=(start, end))
    except ValueError:  # too few samples for those end conditions
        return CubicSpline(t, q, axis=0)


@dataclass
class Warp:
    """A played-back motion: sample k sends ``q[k]``, the recording at recorded time ``tau[k]`` (s)."""

    tau: np.ndarray
    q: np.ndarray
    period: float

    @property
    def n_samples(self) -> int:
        return int(self.tau.shape[0])

    def trajectory(self) -> SampledTrajectory:
        return SampledTrajectory(q=self.q, period=self.period)

    def rate(self, k: int) -> float:
        """Playback rate of the step into sample k (recorded s per real s)."""
        return float((self.tau[k] - self.tau[k - 1]) / self.period) if k > 0 else 0.0

    def spliced(self, after: int, tail: "Warp") -> "Warp":
        """Samples up to ``after``, then ``tail`` (what the servo loop does with ServoLoop.splice)."""
        return Warp(np.concatenate([self.tau[:after + 1], tail.tau]), np.vstack([self.q[:after + 1], tail.q]),
                    self.period)


def identity(rec: Recorded) -> Warp:
    """Factor 1 from the start: the recorded samples."""
    return Warp(np.arange(rec.n) * rec.period, rec.q.copy(), rec.period)


def landing_rate(remaining: float, factor: float, period: float) -> float:
    """The rate <= ``factor`` that covers ``remaining`` recorded s in a whole number of periods."""
    if remaining <= 0:
        return factor
    m = max(1, math.ceil(remaining / (factor * period) - 1e-9))
    return remaining / (m * period)


def fd_acceleration(q: np.ndarray, period: float) -> np.ndarray:
    """(n, dof) finite-difference accelerations of samples ``q``, at rest before the first and after the last."""
    padded = np.vstack([q[:1], q, q[-1:]])
    return np.diff(padded, 2, axis=0) / period ** 2


def warp_start(rec: Recorded, factor: float) -> Warp:
    """The whole recording at ``factor`` from rest (a run started with the override already set)."""
    factor = check_factor(factor)
    if factor == 1.0 or rec.n < 2:
        return identity(rec)
    tail = warp_tail(rec, 0.0, 0.0, factor, at_rest=True)
    return Warp(np.concatenate([[0.0], tail.tau]), np.vstack([rec.q[:1], tail.q]), rec.period)


def warp_tail(rec: Recorded, tau_prev: float, tau_cur: float, factor: float, at_rest: bool = False) -> Warp:
    """The samples after one sent at recorded time ``tau_cur`` (the one before it at ``tau_prev``) to the
    end of the recording at rest, the rate ramping to ``factor`` (see the module doc). ``at_rest``: the
    arm stands still at ``tau_cur`` (a start), so the rate may start at the factor."""
    p = rec.period
    factor = check_factor(factor)
    r = landing_rate(rec.T - tau_cur, factor, p) if at_rest else (tau_cur - tau_prev) / p
    q_prev, q_cur = (rec.at(tau_cur),) * 2 if at_rest else (rec.at(tau_prev), rec.at(tau_cur))
    taus: list[float] = []
    qs: list[np.ndarray] = []
    tau = tau_cur
    while tau < rec.T - 1e-12:
        target = landing_rate(rec.T - tau, factor, p)
        if abs(r - target) <= 1e-12 * max(1.0, target):
            rest = _constant_rest(rec, tau, target, q_prev, q_cur)
            if rest is not None:
                taus.extend(rest.tau.tolist())
                qs.extend(rest.q)
                break
        r = _next_rate(rec, tau, r, target, q_prev, q_cur)
        tau = min(rec.T, tau + r * p)
        if rec.T - tau < 1e-9 * p:
            tau = rec.T
        q_next = rec.at(tau)
        taus.append(tau)
        qs.append(q_next)
        q_prev, q_cur = q_cur, q_next
    if not taus:  # already at the end: hold the last sample once
        taus, qs = [rec.T], [rec.q[-1].copy()]
    q = np.array(qs)
    q[-1] = rec.q[-1]
    return Warp(np.array(taus), q, p)


def _constant_rest(rec: Recorded, tau: float, rate: float, q_prev: np.ndarray, q_cur: np.ndarray) -> Warp | None:
    """The rest at a constant ``rate`` landing on τ = T, if its accelerations (the two samples before
    included, at rest after the end) stay within the limits; else None."""
    p = rec.period
    m = max(1, int(round((rec.T - tau) / (rate * p))))
    taus = tau + np.arange(1, m + 1) * (rec.T - tau) / m
    taus[-1] = rec.T
    q = rec.at(taus)
    q[-1] = rec.q[-1]
    acc = fd_acceleration(np.vstack([q_prev, q_cur, q]), p)[1:]  # from the sample at q_cur on
    if np.any(np.abs(acc) > rec.a_max):
        return None
    return Warp(taus, q, p)


def _next_rate(rec: Recorded, tau: float, r: float, target: float, q_prev: np.ndarray, q_cur: np.ndarray) -> float:
    """The rate of the next step: toward ``target`` as far as every joint's acceleration room allows."""
    r_new = _toward(rec, tau, r, target, q_prev, q_cur)
    for _ in range(2):  # the room is linear in the rate only to first order: check the exact sample
        if np.all(np.abs(_acceleration(rec, tau, r_new, q_prev, q_cur)) <= rec.a_max):
            break
        r_new = _toward(rec, tau, r_new, target, q_prev, q_cur)  # re-linearised where it overshot
    return r_new


def _acceleration(rec: Recorded, tau: float, r: float, q_prev: np.ndarray, q_cur: np.ndarray) -> np.ndarray:
    return (rec.at(min(rec.T, tau + r * rec.period)) - 2.0 * q_cur + q_prev) / rec.period ** 2


def _toward(rec: Recorded, tau: float, r0: float, target: float, q_prev: np.ndarray, q_cur: np.ndarray) -> float:
    """From rate ``r0``, the rate closest to ``target`` inside every joint's room, linearised at r0:
    A(r) ≈ A(r0) + (r − r0)·q̇_rec/p must stay in [−a_max, a_max] (a step away from the target where
    A(r0) is already over a limit; the floor step toward it where the room is smaller)."""
    p = rec.period
    a0 = _acceleration(rec, tau, r0, q_prev, q_cur)
    g = rec.velocity(tau + r0 * p) / p  # dA/dr
    lo, hi = -np.inf, np.inf
    for j in np.flatnonzero(np.abs(g) > 1e-12):
        b1, b2 = (-rec.a_max[j] - a0[j]) / g[j], (rec.a_max[j] - a0[j]) / g[j]
        lo, hi = max(lo, min(b1, b2)), min(hi, max(b1, b2))
    dr = target - r0
    floor = min(abs(dr), rec.rate_floor * p)
    if lo > hi:  # no rate keeps every joint within its limit: the floor step
        step = math.copysign(floor, dr)
    else:
        step = min(max(dr, lo), hi)
        if abs(step) < floor and step * dr >= 0:
            step = math.copysign(floor, dr)
    return float(max(1e-6, min(MAX_FACTOR, r0 + step)))
