"""The metrics table: one :class:`Metric` per per-episode figure of an episode record.

Everything that lists, aggregates or prints per-episode metrics reads :data:`METRICS`:
:func:`summarise` (``evaluate``'s summary), :func:`carp_bench.scoring.stats.aggregate`
(the leaderboard's aggregates) and the board's columns. A new metric is one entry here
(plus the code in :mod:`carp_bench.scoring.accumulator` that measures it).

How a metric aggregates over episodes (:attr:`Metric.aggregation`):

* ``"iqm_ci"`` - mean and population std, median, and the interquartile mean with its
  stratified-bootstrap confidence interval (SPEC section 8);
* ``"mean_std"`` - mean and population std (ddof 0, as the paper reports);
* ``"count"`` - the number of episodes where the (boolean) figure is true.

:attr:`Metric.summary` marks the metrics of the published aggregates (``summarise`` and
the board). The others (fuel from SUMO, the all-vehicle speed std, the step count) are
recorded per episode and aggregated only by tools that ask for them.

Order matters: the bootstrap of the ``i``-th ``"iqm_ci"`` summary metric draws from
``PCG64(seed + i)``, so the leaderboard's numbers depend on it. Append; never reorder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

from carp_bench.tables import mean_pm

__all__ = ["Metric", "METRICS", "AGGREGATIONS", "metric", "metric_names", "summary_metrics",
           "summarise"]

#: Allowed values of :attr:`Metric.aggregation`.
AGGREGATIONS = ("iqm_ci", "mean_std", "count")


@dataclass(frozen=True)
class Metric:
    """One per-episode metric.

    ``name`` is its key in an episode record; ``unit`` its SI unit (``"1"``: dimensionless,
    ``""``: a flag); ``label`` the heading of a table column (with the unit); ``aggregation``
    one of :data:`AGGREGATIONS`; ``key`` the aggregate's key where it differs from ``name``
    (``collided`` -> ``collisions``); ``total`` whether aggregates also give the sum over
    episodes; ``per_trait`` whether the board's per-trait rows show it; ``digits`` the
    decimals tables print; ``higher_is_better`` the direction (None: neither);
    ``emissions`` whether only a backend that ``measures_emissions`` records it;
    ``derive`` a function of an episode record that computes the metric from the record's
    other figures (a *derived* metric is never stored in a record, so adding one changes no
    published record; :meth:`value` reads either kind).
    """

    name: str
    unit: str
    label: str
    aggregation: str
    description: str
    summary: bool = True
    key: str | None = None
    total: bool = False
    per_trait: bool = False
    digits: int = 2
    higher_is_better: bool | None = None
    emissions: bool = False
    derive: Callable[[Mapping], float] | None = None

    def value(self, record: Mapping):
        """This metric of one episode record: the record's own figure, or :attr:`derive`'s."""
        return self.derive(record) if self.derive is not None else record[self.name]

    def in_record(self, record: Mapping) -> bool:
        """Whether ``record`` has (or can derive) this metric."""
        return all(k in record for k in self.needs) if self.derive is not None else self.name in record

    @property
    def needs(self) -> tuple[str, ...]:
        """The record keys a derived metric reads (see :data:`DERIVED_FROM`)."""
        return DERIVED_FROM.get(self.name, (self.name,))

    def __post_init__(self) -> None:
        if self.aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation={self.aggregation!r} is invalid; allowed: "
                             f"{list(AGGREGATIONS)}")

    @property
    def aggregate_key(self) -> str:
        """The key of this metric in ``summarise``'s and ``aggregate``'s output."""
        return self.key or self.name

    def format(self, stat, n: int | None = None) -> str:
        """A table cell for this metric's aggregate ``stat`` (``summarise``'s or
        ``aggregate``'s value) over ``n`` episodes (when known): ``"mean ± std"`` with
        :attr:`digits` decimals, the mean alone over one episode
        (:func:`carp_bench.tables.mean_pm`), a count as an integer, ``"–"`` when missing."""
        if stat is None or stat == {}:
            return "–"
        if isinstance(stat, dict):
            return mean_pm(stat["mean"], stat["std"], n, self.digits)
        return str(stat)


def system_cf(record: Mapping) -> float:
    """The system score: CF over every vehicle and step of the horizon, ``mu_all -
    log10(max(sigma_all, 0.01 m/s))`` with ``mu_all`` / ``sigma_all`` the mean and population
    std of all vehicles' speeds over all horizon steps [m/s]."""
    return float(record["system_mean_speed_mps"]
                 - math.log10(max(record["system_speed_std_mps"], 0.01)))


def advised_cf(record: Mapping) -> float:
    """The mean of the advised vehicles' CFs (the record's ``advised`` list with several;
    its ``cf`` with one)."""
    advised = record.get("advised")
    return float(sum(a["cf"] for a in advised) / len(advised)) if advised else float(record["cf"])


#: The record keys each derived metric reads.
DERIVED_FROM: dict[str, tuple[str, ...]] = {
    "system_cf": ("system_mean_speed_mps", "system_speed_std_mps"), "advised_cf": ("cf",)}


METRICS: tuple[Metric, ...] = (
    Metric("cf", "1", "CF", "iqm_ci", per_trait=True, higher_is_better=True,
           description="congestion factor of the advised vehicle, mu - log10(max(sigma, "
                       "0.01 m/s)) over the scored horizon (mu, sigma in m/s)"),
    Metric("mu", "m/s", "μ [m/s]", "iqm_ci", per_trait=True, higher_is_better=True,
           description="mean speed of the advised vehicle over the scored horizon"),
    Metric("sigma", "m/s", "σ [m/s]", "iqm_ci", per_trait=True, higher_is_better=False,
           description="population std of the advised vehicle's speed over the horizon"),
    Metric("system_mean_speed_mps", "m/s", "all-vehicle μ [m/s]", "mean_std",
           higher_is_better=True,
           description="mean speed of all vehicles over the scored horizon"),
    Metric("system_speed_spread_mps", "m/s", "speed spread [m/s]", "mean_std",
           higher_is_better=False,
           description="std of the speeds across the ring's vehicles, averaged over steps "
                       "(how strong the stop-and-go waves are)"),
    Metric("advice_mean_abs_change_mps", "m/s", "|Δa| [m/s]", "mean_std",
           higher_is_better=False,
           description="mean |change of advice| between consecutive holds"),
    Metric("advice_jumps", "1", "jumps > 4 m/s", "mean_std", total=True, per_trait=True,
           digits=1, higher_is_better=False,
           description="changes of advice above 4 m/s between consecutive holds"),
    Metric("collided", "", "collisions", "count", key="collisions", per_trait=True,
           higher_is_better=False,
           description="whether a vehicle ran into its leader (ends the episode)"),
    Metric("sigma_floored", "", "σ floored", "count",
           description="whether sigma was below 0.01 m/s, so CF used the floor"),
    # Recorded per episode, not part of the published aggregates.
    Metric("system_speed_std_mps", "m/s", "all-vehicle σ [m/s]", "mean_std", summary=False,
           description="population std of all vehicles' speeds over all steps of the horizon"),
    Metric("steps", "1", "steps", "mean_std", summary=False,
           description="simulation steps of the scored horizon run (less after a collision)"),
    Metric("system_fuel_mg", "mg", "fuel, all vehicles [mg]", "mean_std", summary=False,
           emissions=True, higher_is_better=False,
           description="fuel burnt by all vehicles over the horizon (SUMO's HBEFA4 model)"),
    Metric("system_co2_mg", "mg", "CO2, all vehicles [mg]", "mean_std", summary=False,
           emissions=True, higher_is_better=False,
           description="CO2 emitted by all vehicles over the horizon"),
    Metric("system_fuel_per_km_mg", "mg/km", "fuel per km, all vehicles [mg/km]", "mean_std",
           summary=False, emissions=True, higher_is_better=False,
           description="system_fuel_mg over the distance all vehicles drove"),
    Metric("ego_fuel_mg", "mg", "fuel, advised vehicle [mg]", "mean_std", summary=False,
           emissions=True, higher_is_better=False,
           description="fuel burnt by the advised vehicle over the horizon"),
    Metric("ego_co2_mg", "mg", "CO2, advised vehicle [mg]", "mean_std", summary=False,
           emissions=True, higher_is_better=False,
           description="CO2 emitted by the advised vehicle over the horizon"),
    Metric("ego_fuel_per_km_mg", "mg/km", "fuel per km, advised vehicle [mg/km]", "mean_std",
           summary=False, emissions=True, higher_is_better=False,
           description="ego_fuel_mg over the distance the advised vehicle drove"),
    # Derived from the figures above (never stored in a record); the score of the boards
    # of the penetration tasks (a protocol's ``score``).
    Metric("system_cf", "1", "system score", "iqm_ci", summary=False, higher_is_better=True,
           derive=system_cf,
           description="CF of all vehicles over the horizon: all-vehicle mean speed minus "
                       "log10 of the std of all vehicles' speeds over all steps (floored at "
                       "0.01 m/s); the score of the roads of several lanes (version 1)"),
    Metric("advised_cf", "1", "advised CF", "iqm_ci", summary=False, higher_is_better=True,
           derive=advised_cf,
           description="mean CF of the advised vehicles (each over its own speeds)"),
)

_BY_NAME = {m.name: m for m in METRICS}
assert len(_BY_NAME) == len(METRICS), "metric names must be unique"


def metric(name: str) -> Metric:
    """The metric called ``name``; ``ValueError`` naming the known ones otherwise."""
    try:
        return _BY_NAME[name]
    except (KeyError, TypeError):
        raise ValueError(f"metric={name!r} is unknown; allowed: {metric_names()}") from None


def metric_names() -> list[str]:
    """Names of all metrics, in table order."""
    return [m.name for m in METRICS]


def summary_metrics(aggregation: str | None = None) -> tuple[Metric, ...]:
    """The metrics of the published aggregates, in table order; only those aggregated as
    ``aggregation`` when it is given (one of :data:`AGGREGATIONS`)."""
    if aggregation is not None and aggregation not in AGGREGATIONS:
        raise ValueError(f"aggregation={aggregation!r} is invalid; allowed: {list(AGGREGATIONS)}")
    return tuple(m for m in METRICS if m.summary
                 and (aggregation is None or m.aggregation == aggregation))


def summarise(episodes: Sequence[Mapping]) -> dict:
    """Mean and population std of each summary metric over the episodes that did not fail,
    and the count of each ``"count"`` metric; plus ``episodes`` and ``failed`` counts.

    An episode record is failed when its ``status`` is not ``"ok"`` (the policy or the
    simulator failed, see :mod:`carp_bench.runner`); failed episodes are counted and left
    out of the statistics. A metric absent from every
    episode is left out; an ``"iqm_ci"`` metric gets mean and std here (no bootstrap).
    """
    out: dict = {"episodes": len(episodes)}
    failed = [e for e in episodes if e.get("status", "ok") != "ok"]
    episodes = [e for e in episodes if e.get("status", "ok") == "ok"]
    out["failed"] = len(failed)
    several = any("advised" in e for e in episodes)  # a penetration task: its scores too
    for m in summary_metrics() + ((metric("system_cf"), metric("advised_cf")) if several else ()):
        if m.aggregation == "count":
            out[m.aggregate_key] = int(sum(bool(e.get(m.name)) for e in episodes))
            continue
        values = np.array([m.value(e) for e in episodes if m.in_record(e)], dtype=float)
        if values.size:
            out[m.aggregate_key] = {"mean": float(values.mean()), "std": float(values.std())}
    return out
