"""Scoring as pure functions over arrays (SPEC sections 5 and 8); no I/O.

The package: this module holds the ego metric functions below;
:mod:`~carp_bench.scoring.metrics` the metrics table (name, unit, how each aggregates) and
``summarise``; :mod:`~carp_bench.scoring.accumulator` the per-episode running sums that
:class:`~carp_bench.envs.core.RingCore` feeds step by step; :mod:`~carp_bench.scoring.stats`
IQM, the stratified bootstrap and the leaderboard's aggregates.

Ego metrics over the scored horizon: ``mu`` (mean speed), ``sigma`` (population standard
deviation of speed) and ``CF = mu - log10(max(sigma, SIGMA_FLOOR))`` (Decision 3: CF is
unbounded as sigma -> 0, so sigma is floored at 0.01 m/s and the episode flagged).
Advice smoothness: mean ``|delta advice|`` between consecutive holds and the number of
jumps above 4 m/s (drivers in the paper's user study disliked large jumps).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "SIGMA_FLOOR_MPS",
    "ADVICE_JUMP_MPS",
    "mean_speed",
    "speed_std",
    "congestion_factor",
    "advice_smoothness",
    "ego_metrics",
]

SIGMA_FLOOR_MPS = 0.01
ADVICE_JUMP_MPS = 4.0


def mean_speed(speeds_mps) -> float:
    """``mu``: mean of the speeds [m/s]."""
    v = np.asarray(speeds_mps, dtype=float)
    if v.size == 0:
        raise ValueError("speeds_mps is empty; allowed: one or more speeds")
    return float(v.mean())


def speed_std(speeds_mps) -> float:
    """``sigma``: population standard deviation of the speeds [m/s]."""
    v = np.asarray(speeds_mps, dtype=float)
    if v.size == 0:
        raise ValueError("speeds_mps is empty; allowed: one or more speeds")
    return float(v.std())


def congestion_factor(mu_mps: float, sigma_mps: float) -> tuple[float, bool]:
    """``(CF, floored)``: ``mu - log10(max(sigma, 0.01))`` and whether the floor was hit."""
    floored = sigma_mps < SIGMA_FLOOR_MPS
    return float(mu_mps - math.log10(max(sigma_mps, SIGMA_FLOOR_MPS))), bool(floored)


def advice_smoothness(advice_per_hold_mps) -> dict[str, float]:
    """Mean ``|delta advice|`` between consecutive holds [m/s] and jumps above 4 m/s.

    Holds without advice (NaN) are skipped; fewer than two advised holds give 0.
    """
    a = np.asarray(advice_per_hold_mps, dtype=float)
    a = a[~np.isnan(a)]
    if a.size < 2:
        return {"advice_mean_abs_change_mps": 0.0, "advice_jumps": 0}
    d = np.abs(np.diff(a))
    return {"advice_mean_abs_change_mps": float(d.mean()),
            "advice_jumps": int((d > ADVICE_JUMP_MPS).sum())}


def ego_metrics(ego_speeds_mps, advice_per_hold_mps=()) -> dict[str, float]:
    """All per-episode ego figures: ``cf``, ``mu``, ``sigma``, ``sigma_floored`` and smoothness."""
    mu = mean_speed(ego_speeds_mps)
    sigma = speed_std(ego_speeds_mps)
    cf, floored = congestion_factor(mu, sigma)
    return {"cf": cf, "mu": mu, "sigma": sigma, "sigma_floored": floored,
            **advice_smoothness(advice_per_hold_mps)}
