"""Statistics of SPEC section 8 as pure functions over arrays (no I/O, no plotting).

* :func:`iqm` - interquartile mean: the mean of the middle 50 % of the values (the lowest
  and highest ``floor(n / 4)`` dropped), as in Agarwal et al. (2021), "Deep RL at the
  edge of the statistical precipice".
* :func:`stratified_bootstrap_ci` - percentile confidence interval of a statistic, the
  resamples drawn with replacement *within* each stratum (here: each (reaction time,
  offset) pair of the protocol), so every resample keeps the protocol's trait design.
* :func:`t_interval` - the Student t confidence interval of a mean over a few values
  (here: the training seeds of a recipe), with the sample std (ddof 1).
* :func:`aggregate` - every figure of one (submission, hold length): mean and population
  std over episodes, IQM with its CI, per-trait rows, collisions and advice smoothness;
  which metric gets which statistic is the metrics table's
  (:data:`carp_bench.scoring.metrics.METRICS`).

Everything is deterministic: the bootstrap draws from ``PCG64(seed)``; the same inputs
give the same floats.
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np

from carp_bench.scoring.metrics import metric, summary_metrics

__all__ = ["iqm", "mean_std", "point_summary", "stratified_bootstrap_ci", "t_quantile", "t_interval", "aggregate"]


def iqm(values, axis: int = -1) -> np.ndarray | float:
    """Interquartile mean along ``axis``: mean after dropping ``floor(n/4)`` from each end."""
    x = np.sort(np.asarray(values, dtype=float), axis=axis)
    n = x.shape[axis]
    if n == 0:
        raise ValueError("iqm of no values; allowed: one or more values")
    cut = n // 4
    middle = np.take(x, np.arange(cut, n - cut), axis=axis)
    out = middle.mean(axis=axis)
    return float(out) if np.ndim(out) == 0 else out


def mean_std(values) -> dict[str, float]:
    """``{"mean", "std"}`` with the population std (ddof 0), as the paper reports."""
    x = np.asarray(values, dtype=float)
    return {"mean": float(x.mean()), "std": float(x.std())}


def stratified_bootstrap_ci(values, strata, statistic: Callable = iqm, reps: int = 2000,
                            confidence: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile CI of ``statistic`` with resampling within each stratum.

    ``values`` ``(n,)``; ``strata`` ``(n,)`` labels; ``statistic`` maps ``(reps, n)`` to
    ``(reps,)`` along the last axis. Strata are visited in sorted label order, so the
    result does not depend on the order of the episodes within a stratum's label set.
    """
    x = np.asarray(values, dtype=float)
    labels = np.asarray(strata)
    if x.ndim != 1 or labels.shape != x.shape:
        raise ValueError("values and strata must be 1-d and of the same length")
    if x.size == 0:
        raise ValueError("no values to bootstrap")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence={confidence!r} is invalid; allowed: in (0, 1)")
    rng = np.random.Generator(np.random.PCG64(seed))
    columns = []
    for label in sorted(set(labels.tolist())):
        members = x[labels == label]
        pick = rng.integers(0, members.size, size=(reps, members.size))
        columns.append(members[pick])
    resampled = np.concatenate(columns, axis=1)
    stats = np.asarray(statistic(resampled, axis=-1), dtype=float)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def t_quantile(p: float, df: int) -> float:
    """The ``p``-quantile of Student's t distribution with ``df`` degrees of freedom.

    The CDF is the integral of the density from 0 (Simpson's rule on 4001 points of
    ``u = atan(t / sqrt(df))``, where the integrand is smooth and bounded) plus 1/2, and
    the quantile its root by bisection: within 1e-11 of the exact value for ``df >= 1``,
    ``p`` in ``(0, 1)``.
    """
    import math

    if not 0 < p < 1:
        raise ValueError(f"p={p!r} is invalid; allowed: in (0, 1)")
    if int(df) != df or df < 1:
        raise ValueError(f"df={df!r} is invalid; allowed: an integer >= 1")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    nu = float(df)
    # With t = sqrt(nu) tan(u), f(t) dt = c cos(u)^(nu - 1) du on u in (-pi/2, pi/2).
    c = math.exp(math.lgamma((nu + 1) / 2) - math.lgamma(nu / 2)) / math.sqrt(math.pi)

    def cdf(t: float) -> float:
        u = np.linspace(0.0, math.atan(t / math.sqrt(nu)), 4001)
        f = np.cos(u) ** (nu - 1)
        h = u[1] - u[0]
        return 0.5 + c * h / 3 * (f[0] + f[-1] + 4 * f[1:-1:2].sum() + 2 * f[2:-1:2].sum())

    lo, hi = 0.0, 1.0
    while cdf(hi) < p:
        hi *= 2.0
    for _ in range(100):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
        if hi - lo < 1e-12:
            break
    return (lo + hi) / 2


def t_interval(values, confidence: float = 0.95) -> dict:
    """``{"n", "mean", "std", "low", "high"}`` of ``values`` ``(n,)``: the mean, the sample
    std (ddof 1) and the Student t interval ``mean ± t(n - 1) std / sqrt(n)``; ``std``,
    ``low`` and ``high`` are ``None`` for fewer than 2 values (no spread to speak of)."""
    x = np.asarray(values, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ValueError("values must be 1-d with at least one value")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence={confidence!r} is invalid; allowed: in (0, 1)")
    mean = float(x.mean())
    if x.size < 2:
        return {"n": 1, "mean": mean, "std": None, "low": None, "high": None}
    std = float(x.std(ddof=1))
    half = t_quantile(0.5 + confidence / 2, x.size - 1) * std / np.sqrt(x.size)
    return {"n": int(x.size), "mean": mean, "std": std, "low": mean - float(half),
            "high": mean + float(half)}


def point_summary(values) -> dict[str, float]:
    """``{"mean", "std", "iqm", "median"}`` of ``values``: an ``"iqm_ci"`` metric's
    aggregates but its bootstrap CI."""
    x = np.asarray(values, dtype=float)
    return {**mean_std(x), "iqm": iqm(x), "median": float(np.median(x))}


def _summary(x: np.ndarray, strata: np.ndarray, reps: int, confidence: float, seed: int) -> dict:
    out = point_summary(x)
    lo, hi = stratified_bootstrap_ci(x, strata, iqm, reps, confidence, seed)
    out["iqm_ci"] = [lo, hi]
    return out


def aggregate(records: Sequence[Mapping], *, reps: int = 2000, confidence: float = 0.95,
              seed: int = 0, extra: Sequence[str] = ()) -> dict:
    """The aggregates of one hold length from its per-episode records.

    A record has ``status`` ("ok" or "failed"), ``traits`` (``reaction_time_s``,
    ``offset_mps``) and, when ok, every summary metric of the metrics table
    (:func:`~carp_bench.scoring.metrics.summary_metrics`). Only ok episodes enter the
    statistics; failed ones are counted. Per metric, by its aggregation: ``"iqm_ci"`` mean,
    std, median, IQM and its CI (the ``i``-th such metric bootstrapped with seed
    ``seed + i``); ``"mean_std"`` mean and std (and ``total``, the sum, where the metric
    asks for it); ``"count"`` the number of true values. ``extra``: names of further
    metrics (not summary ones, e.g. a protocol's derived score ``system_cf``) aggregated
    the same way after them, bootstrapped with the seeds that follow.
    """
    ok = [r for r in records if r["status"] == "ok"]
    out: dict = {"episodes": len(records), "episodes_ok": len(ok),
                 "episodes_failed": len(records) - len(ok),
                 "complete": len(ok) == len(records) and len(records) > 0,
                 "confidence": confidence, "bootstrap_reps": reps}
    if not ok:
        return out
    strata = np.array([f"{r['traits']['reaction_time_s']:g}/{r['traits']['offset_mps']:g}"
                       for r in ok])
    bootstrapped = 0
    for m in summary_metrics() + tuple(metric(name) for name in extra):
        key = m.aggregate_key
        if m.aggregation == "iqm_ci":
            x = np.array([m.value(r) for r in ok], dtype=float)
            # A distinct stream per metric, derived from the protocol's seed.
            out[key] = _summary(x, strata, reps, confidence, seed + bootstrapped)
            bootstrapped += 1
        elif m.aggregation == "mean_std":
            out[key] = mean_std([r[m.name] for r in ok])
            if m.total:
                out[key]["total"] = int(sum(r[m.name] for r in ok))
        else:
            out[key] = int(sum(bool(r[m.name]) for r in ok))
    out["per_trait"] = {name: _per_trait(ok, name) for name in ("reaction_time_s", "offset_mps")}
    return out


def _per_trait(ok: Sequence[Mapping], trait: str) -> list[dict]:
    values = sorted({float(r["traits"][trait]) for r in ok})
    shown = [m for m in summary_metrics() if m.per_trait]
    rows = []
    for v in values:
        group = [r for r in ok if float(r["traits"][trait]) == v]
        row: dict = {trait: v, "episodes": len(group)}
        for m in shown:
            if m.aggregation == "iqm_ci":
                x = np.array([r[m.name] for r in group], dtype=float)
                row[m.aggregate_key] = {**mean_std(x), "iqm": iqm(x)}
            elif m.aggregation == "mean_std":
                row[m.aggregate_key] = mean_std([r[m.name] for r in group])
            else:
                row[m.aggregate_key] = int(sum(bool(r[m.name]) for r in group))
        rows.append(row)
    return rows
