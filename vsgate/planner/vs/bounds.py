"""The closed-form bound of one inequality in ṡ: the largest x = ṡ² below which it holds.

Every stage of velocity sinking (limit curves, passes, sinking) reduces to one question on a
row ρ − δ·ṡ − γ·ṡ² ≥ 0 (dimensionless after the caller's scaling; x in s-units²/s²):
how far can ṡ rise from rest before it fails. ``max_x`` answers it, vectorised.
"""
from __future__ import annotations

import numpy as np


def max_x(rho: np.ndarray, gamma: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Largest x = y² ≥ 0 such that ρ − δ·y − γ·y² ≥ 0 holds for all y in [0, √x].

    Requires ρ ≥ 0 (the condition holds at rest); returns +inf where it holds for every y.
    """
    rho, gamma, delta = np.broadcast_arrays(np.asarray(rho, float), np.asarray(gamma, float), np.asarray(delta, float))
    if not delta.any():  # no viscous term: ρ − γ·x ≥ 0
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(gamma > 0, np.where(rho > 0, rho / np.where(gamma > 0, gamma, 1.0), 0.0), np.inf)
    y = np.full(rho.shape, np.inf)
    disc = delta * delta + 4.0 * gamma * rho
    sq = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        # gamma > 0: one non-negative root (the larger one)
        pos = gamma > 0
        stable = 2.0 * rho / (delta + sq)  # used where delta >= 0 (no cancellation)
        direct = (sq - delta) / (2.0 * gamma)  # used where delta < 0
        y = np.where(pos & (delta >= 0), np.where(rho > 0, stable, 0.0), y)
        y = np.where(pos & (delta < 0), direct, y)
        # gamma < 0: h is convex; the first positive root exists only if delta > 0 and disc >= 0
        neg = (gamma < 0) & (delta > 0) & (disc >= 0)
        y = np.where(neg, stable, y)
        # gamma == 0: linear
        lin = (gamma == 0) & (delta > 0)
        y = np.where(lin, rho / np.where(lin, delta, 1.0), y)
    return y * y
