"""The timing of a jerk-limited grid profile: s(t), ṡ(t), s̈(t) in closed form on every segment.

Representation (``JerkTimedProfile``): x_i = ṡ² (s-units²/s²) and u_i = s̈ (s-units/s²) at the grid
points, u_0 = u_N = 0 (rest to rest with zero acceleration). Between grid points:

* **interior segments**: s̈ is linear in s, s̈ = u_i + k_i·σ with σ = s − s_i and
  k_i = (u_{i+1} − u_i) / Δ_i, so ṡ² = x_i + 2u_i·σ + k_i·σ² and x_{i+1} = x_i + Δ_i·(u_i + u_{i+1}).
  The linear ODE σ̈ = u_i + k_i·σ has the closed-form solution σ(τ) = ṡ_i·S(τ) + u_i·C(τ)
  (sinh/cosh for k > 0, sin/cos for k < 0, a series where k·τ² is small); the path jerk is
  s⃛ = k_i·ṡ, continuous inside the segment.
* **the first and the last segment**: constant path jerk j from rest until s̈ = u_1, then constant
  s̈ = u_1 to the segment's end (mirrored at the end of the path). A linear s̈ in s would never leave
  rest (ṡ ∝ σ). The ramp covers σ_1 = u³/(6j²), so x_1 = 2u_1·Δ_0 − u_1⁴/(12j²): given (u_1, x_1)
  with 1.5·Δ_0·u_1 ≤ x_1 < 2·Δ_0·u_1 that fixes j = u_1² / √(12·(2u_1·Δ_0 − x_1)); the lower end is
  a segment that is all ramp.

So s̈ is continuous everywhere, and with a C2 path q̈ = q'·s̈ + q''·ṡ² is continuous too. The interface
(``s``, ``duration``, ``scaled``, ``at``) is ``TimedProfile``'s, so ``trajectory.resample`` samples both.
"""
from __future__ import annotations

import numpy as np

#: below this |k·τ²| the series of S, C, S' replace sinh/cosh (no cancellation in cosh − 1)
_SERIES = 1e-4


def _segment_state(sd0: np.ndarray, u0: np.ndarray, k: np.ndarray, tau: np.ndarray):
    """(σ, ṡ, s̈) after τ s on interior segments starting at (0, ṡ_0) with s̈ = u_0 + k·σ."""
    z = k * tau * tau
    w = np.sqrt(np.abs(k))
    wt = w * tau
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        pos = k > 0
        S = np.where(pos, np.sinh(wt), np.sin(wt)) / np.where(w > 0, w, 1.0)
        C = np.where(pos, np.cosh(wt) - 1.0, 1.0 - np.cos(wt)) / np.where(w > 0, w * w, 1.0)
        Sp = np.where(pos, np.cosh(wt), np.cos(wt))
    small = np.abs(z) < _SERIES
    S = np.where(small, tau * (1.0 + z / 6.0 + z * z / 120.0), S)
    C = np.where(small, tau * tau * (0.5 + z / 24.0 + z * z / 720.0), C)
    Sp = np.where(small, 1.0 + z / 2.0 + z * z / 24.0, Sp)
    sigma = sd0 * S + u0 * C
    return sigma, sd0 * Sp + u0 * S, u0 + k * sigma


class _EndSegment:
    """From rest: path jerk j until s̈ = u, then s̈ = u until σ = Δ, where ṡ² = x."""

    def __init__(self, u: float, x: float, h: float):
        self.u, self.h = u, h
        x = min(max(x, 1.5 * h * u), 2.0 * h * u)  # the LP's rows keep it inside up to its tolerance
        rest = 2.0 * u * h - x
        self.j = u * u / np.sqrt(12.0 * rest) if rest > 0 else np.inf
        self.t1 = u / self.j
        self.sigma1 = self.j * self.t1 ** 3 / 6.0
        self.sd1 = 0.5 * self.j * self.t1 ** 2
        # constant s̈ = u from (σ_1, ṡ_1) to Δ: ṡ_1·τ + u·τ²/2 = Δ − σ_1
        d = h - self.sigma1
        self.duration = self.t1 + 2.0 * d / (self.sd1 + np.sqrt(self.sd1 ** 2 + 2.0 * u * d))

    def state(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(σ, ṡ, s̈) τ s after leaving rest."""
        tau = np.clip(tau, 0.0, self.duration)
        ramp = tau < self.t1
        r = tau - self.t1
        sigma = np.where(ramp, self.j * tau ** 3 / 6.0, self.sigma1 + self.sd1 * r + 0.5 * self.u * r * r)
        sd = np.where(ramp, 0.5 * self.j * tau * tau, self.sd1 + self.u * r)
        return sigma, sd, np.where(ramp, self.j * tau, self.u)


class JerkTimedProfile:
    """A grid profile with continuous s̈ (see the module docstring) as a function of time."""

    def __init__(self, s: np.ndarray, x: np.ndarray, u: np.ndarray):
        self.s = np.asarray(s, dtype=float)
        self.x = np.maximum(np.asarray(x, dtype=float), 0.0)
        self.u = np.asarray(u, dtype=float)
        h = np.diff(self.s)
        if len(h) < 3 or not (self.u[1] > 0 and self.u[-2] < 0):
            raise ValueError("a jerk-limited profile needs ≥ 3 segments and s̈ > 0 after the start, < 0 before the end")
        self.h = h
        self.k = np.diff(self.u) / h
        self.sd = np.sqrt(self.x)
        self.ends = [_EndSegment(self.u[1], self.x[1], h[0]), _EndSegment(-self.u[-2], self.x[-2], h[-1])]
        dt = np.empty(len(h))
        dt[0], dt[-1] = self.ends[0].duration, self.ends[1].duration
        dt[1:-1] = self._interior_durations()
        if not np.all(np.isfinite(dt) & (dt > 0)):
            i = int(np.argmin(np.isfinite(dt) & (dt > 0)))
            raise ValueError(f"the profile stops between s = {self.s[i]:.6g} and s = {self.s[i + 1]:.6g}")
        self.t = np.concatenate([[0.0], np.cumsum(dt)])

    def _interior_durations(self) -> np.ndarray:
        """Newton on σ(τ) = Δ_i from the constant-s̈ estimate; σ' = ṡ > 0 inside the path."""
        sl = slice(1, len(self.h) - 1)
        sd0, u0, k, h = self.sd[sl], self.u[sl], self.k[sl], self.h[sl]
        tau = 2.0 * h / (sd0 + self.sd[2:-1])
        for _ in range(8):
            sigma, sd, _ = _segment_state(sd0, u0, k, tau)
            step = (sigma - h) / sd
            tau = tau - step
            if np.all(np.abs(step) <= 1e-9 * tau):  # quadratic convergence: the next step would be ~1e-16 relative
                break
        return tau

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def scaled(self, lam: float) -> "JerkTimedProfile":
        """The same path with time scaled so ṡ → λ·ṡ, s̈ → λ²·s̈ (jerk → λ³·jerk)."""
        return JerkTimedProfile(self.s, self.x * lam * lam, self.u * lam * lam)

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, ṡ, s̈) at times t (clipped to [0, duration])."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        n = len(self.h)
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, n - 1)
        tau = t - self.t[i]
        sigma, sd, sdd = _segment_state(self.sd[i], self.u[i], self.k[i], tau)
        first, last = i == 0, i == n - 1
        e_sigma, e_sd, e_sdd = self.ends[0].state(tau)
        sigma, sd, sdd = np.where(first, e_sigma, sigma), np.where(first, e_sd, sd), np.where(first, e_sdd, sdd)
        e_sigma, e_sd, e_sdd = self.ends[1].state(self.t[-1] - t)  # time-reversed: s̈ negated
        sigma, sd, sdd = (np.where(last, self.h[-1] - e_sigma, sigma), np.where(last, e_sd, sd),
                          np.where(last, -e_sdd, sdd))
        s = np.clip(self.s[i] + sigma, self.s[i], self.s[i + 1])
        return s, np.maximum(sd, 0.0), sdd
