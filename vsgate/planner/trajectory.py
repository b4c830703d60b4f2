"""From a grid profile to a timed trajectory, and its resampling at the servo period.

On segment i the path acceleration s̈ = u_i is constant, so with τ = t − t_i:
s(t) = s_i + ṡ_i τ + ½ u_i τ², ṡ(t) = ṡ_i + u_i τ. Joint quantities follow from the
path: q = q(s), q̇ = q'(s) ṡ, q̈ = q'(s) s̈ + q''(s) ṡ² (rad, rad/s, rad/s²) and
τ = inverse dynamics + friction (N·m).

Servo resampling: the drive needs samples every ``period`` seconds and the motion must
end exactly on the final waypoint at rest, on a sample. The grid duration T is rounded up
to T' = ceil(T / period)·period by uniform time scaling with λ = T / T' ≤ 1 (ṡ → λṡ,
s̈ → λ²s̈). Every limit row holds at λ = 1 and at rest, and the rows are linear in (s̈, ṡ²),
so they hold for the scaled motion too (viscous friction, linear in ṡ, is the exception the
planner's sample check covers); the slow-down is less than one period.
"""
from __future__ import annotations

import numpy as np

from vsgate.errors import InfeasibleError
from vsgate.planner.samples import SampledTrajectory
from vsgate.planner.vs.sinking import segment_durations

#: longest trajectory resample() produces (10^7 samples: 11 h at 4 ms)
MAX_SAMPLES = 10_000_000


class TimedProfile:
    """A grid profile x = ṡ² on grid s with constant s̈ per segment, as a function of time."""

    def __init__(self, s: np.ndarray, x: np.ndarray):
        self.s = np.asarray(s, dtype=float)
        self.x = np.maximum(np.asarray(x, dtype=float), 0.0)
        dt = segment_durations(self.s, self.x)
        if not np.all(np.isfinite(dt)):
            i = int(np.argmin(np.isfinite(dt)))
            raise ValueError(f"the profile stops between s = {self.s[i]:.6g} and s = {self.s[i + 1]:.6g}")
        self.t = np.concatenate([[0.0], np.cumsum(dt)])
        self.sd = np.sqrt(self.x)
        self.u = np.diff(self.x) / (2.0 * np.diff(self.s))

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def scaled(self, lam: float) -> "TimedProfile":
        """The same path traversed with time scaled so ṡ → λ·ṡ (duration / λ)."""
        return TimedProfile(self.s, self.x * lam * lam)

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, ṡ, s̈) at times t (clipped to [0, duration])."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.u) - 1)
        tau = t - self.t[i]
        u = self.u[i]
        sd = np.maximum(self.sd[i] + u * tau, 0.0)
        s = np.clip(self.s[i] + self.sd[i] * tau + 0.5 * u * tau * tau, self.s[i], self.s[i + 1])
        return s, sd, u

    def state_at_s(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(segment index, ṡ², s̈) at path coordinates s; x is linear in s on each segment."""
        s = np.asarray(s, dtype=float)
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.u) - 1)
        x = np.maximum(self.x[i] + 2.0 * self.u[i] * (s - self.s[i]), 0.0)
        return i, x, self.u[i]


def resample(profile: TimedProfile, path, period: float, torque_fn=None) -> SampledTrajectory:
    """Sample at t_k = k·period, k = 0..K, with t_K = K·period the (rounded-up) end at rest."""
    n = profile.duration / period
    if not np.isfinite(n) or n > MAX_SAMPLES:
        raise InfeasibleError(f"the motion would take {profile.duration:.4g} s, over {MAX_SAMPLES} servo samples "
                              f"of {period:g} s; check the limits and the grid")
    K = max(1, int(np.ceil(n - 1e-9)))
    lam = profile.duration / (K * period)
    scaled = profile.scaled(lam)
    t = np.arange(K + 1) * period
    s, sd, sdd = scaled.at(t)
    s[-1], sd[-1] = profile.s[-1], 0.0
    s[0], sd[0] = profile.s[0], 0.0
    q, dq, ddq = path(s, 0), path(s, 1), path(s, 2)
    qd = dq * sd[:, None]
    qdd = dq * sdd[:, None] + ddq * (sd * sd)[:, None]
    tau = torque_fn(q, qd, qdd) if torque_fn is not None else np.zeros_like(q)
    return SampledTrajectory(q=q, period=period, qd=qd, qdd=qdd, tau=tau, s=s, sd=sd, sdd=sdd)
