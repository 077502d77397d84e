"""Per-episode running sums of a batch of rings, and the episode metrics made from them.

:class:`EpisodeAccumulator` is what the episode engine
(:class:`~carp_bench.envs.core.RingCore`) feeds every scored step: it keeps, per ring,
the sums of all vehicles' speeds, squared speeds and the across-vehicle speed spread, the
advised vehicles' speeds step by step, the advice given at each hold, and the per-vehicle
sums of a backend's extra measurements (SUMO: fuel, CO2). :meth:`episode_metrics` turns
them into the records' metrics (see :mod:`carp_bench.scoring.metrics`). Pure arithmetic
over arrays; it knows nothing of the world or the drivers.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from carp_bench.scoring import ego_metrics

__all__ = ["EpisodeAccumulator"]


class EpisodeAccumulator:
    """Running sums of ``batch_size`` rings of ``num_vehicles`` vehicles, ``num_advised``
    of them advised, over a horizon of ``horizon_steps`` steps of ``step_s`` seconds in
    ``num_holds`` holds.

    ``emissions``: the world measures emissions (its ``extra_metrics()`` gives per-vehicle
    ``fuel_mg`` and ``co2_mg`` of each step); fuel per km is then derived too.

    Arrays (read-only outside this class): ``ego_speed_log`` ``(H, B, k)`` [m/s], the
    advised vehicles' speed after each horizon step; ``advice_log`` ``(B, holds, k)``
    [m/s], the advice given at each hold (NaN: none).
    """

    def __init__(self, batch_size: int, num_vehicles: int, num_advised: int,
                 horizon_steps: int, num_holds: int, step_s: float,
                 emissions: bool = False) -> None:
        B, N, k = batch_size, num_vehicles, num_advised
        self.batch_size, self.num_vehicles, self.num_advised = B, N, k
        self.step_s = step_s
        self.emissions = bool(emissions)
        self.advice_log = np.full((B, num_holds, k), np.nan)
        self.ego_speed_log = np.zeros((horizon_steps, B, k))
        self._sum_v = np.zeros(B)
        self._sum_v2 = np.zeros(B)
        self._sum_spread = np.zeros(B)
        self._extra_sums: dict[str, np.ndarray] = {}
        self._all = np.arange(B)

    def reset(self, rings: np.ndarray) -> None:
        """Start new episodes on ``rings`` (indices)."""
        self.advice_log[rings] = np.nan
        self._sum_v[rings] = 0.0
        self._sum_v2[rings] = 0.0
        self._sum_spread[rings] = 0.0
        for v in self._extra_sums.values():
            v[rings] = 0.0

    def kernel_arrays(self) -> dict[str, np.ndarray]:
        """The live running sums by name, for the compiled execution
        (:class:`~carp_bench.envs.kernel.SumArrays`), which adds its steps in place:
        ``ego_speed_log`` ``(H, B, k)`` and ``sum_v``, ``sum_v2``, ``sum_spread``
        ``(B,)``. (A world that measures extras is never compiled.)"""
        return {"ego_speed_log": self.ego_speed_log, "sum_v": self._sum_v,
                "sum_v2": self._sum_v2, "sum_spread": self._sum_spread}

    def log_advice(self, rings: np.ndarray, holds: np.ndarray, advice_mps: np.ndarray) -> None:
        """The advice ``(len(rings), k)`` [m/s] given to ``rings`` at their holds ``holds``."""
        self.advice_log[rings, holds] = advice_mps

    def add_step(self, rows, t: np.ndarray, speeds_mps: np.ndarray, ego_speeds_mps: np.ndarray,
                 extras: Mapping[str, np.ndarray]) -> np.ndarray:
        """Add one horizon step of the rings ``rows`` (``slice(None)``: all, or indices).

        ``t`` ``(len(rows),)``: the horizon step each ring has just run (0-based);
        ``speeds_mps`` ``(B, N)`` all speeds after the step; ``ego_speeds_mps`` ``(B, k)``
        the advised vehicles'; ``extras`` the world's per-vehicle measurements of the step,
        each ``(B, N)``. Returns every ring's all-vehicle mean speed ``(B,)`` [m/s].
        """
        if isinstance(rows, slice) and (t == t[0]).all():
            self.ego_speed_log[t[0]] = ego_speeds_mps
        else:
            idx = self._all if isinstance(rows, slice) else rows
            self.ego_speed_log[t, idx] = ego_speeds_mps[idx]
        v = speeds_mps
        s1 = v.sum(axis=1)
        s2 = np.einsum("bi,bi->b", v, v)
        mean_v = s1 / self.num_vehicles
        spread = np.sqrt(np.maximum(s2 / self.num_vehicles - mean_v * mean_v, 0.0))
        if isinstance(rows, slice):  # every ring: no gathers (the same sums)
            self._sum_v += s1
            self._sum_v2 += s2
            self._sum_spread += spread
        else:
            self._sum_v[rows] += s1[rows]
            self._sum_v2[rows] += s2[rows]
            self._sum_spread[rows] += spread[rows]
        for name, value in extras.items():
            # per vehicle, so the ego's share is known (episode_metrics sums the rings)
            self._extra_sums.setdefault(
                name, np.zeros((self.batch_size, self.num_vehicles)))[rows] += value[rows]
        return mean_v

    def episode_metrics(self, b: int, steps: int, *, collided: bool, seed: int,
                        ego_vehicles: Sequence[int], traits: Sequence[dict]) -> list[dict]:
        """Metrics of ring ``b``'s episode after ``steps`` horizon steps, one dict per
        advised vehicle ``j`` (vehicle ``ego_vehicles[j]``, driver traits ``traits[j]``).

        Keys: the ego metrics (``cf``, ``mu``, ``sigma``, ``sigma_floored``, advice
        smoothness), the system figures (``system_mean_speed_mps``, ``system_speed_std_mps``,
        ``system_speed_spread_mps``), ``collided``, ``steps``, ``seed``, the extras summed
        over the horizon (``system_<name>`` over all vehicles, ``ego_<name>`` of the advised
        one; with emissions also ``*_fuel_per_km_mg``), ``traits`` and ``vehicle_index``.
        """
        t = int(steps)
        count = max(t, 1) * self.num_vehicles
        mean = self._sum_v[b] / count
        system = {
            "system_mean_speed_mps": float(mean),
            "system_speed_std_mps": float(math.sqrt(max(self._sum_v2[b] / count - mean * mean, 0.0))),
            "system_speed_spread_mps": float(self._sum_spread[b] / max(t, 1)),
            "collided": bool(collided),
            "steps": t,
            "seed": int(seed),
        }
        # Fuel per km divides by the distance driven (x' = x + v' dt, so sum of v' dt).
        dt = self.step_s
        per_km = self.emissions and "fuel_mg" in self._extra_sums
        for name, total in self._extra_sums.items():
            system[f"system_{name}"] = float(total[b].sum())
        if per_km:
            km = float(self._sum_v[b]) * dt / 1000.0
            system["system_fuel_per_km_mg"] = system["system_fuel_mg"] / km if km > 0 else math.nan
        out = []
        for j in range(self.num_advised):
            speeds = self.ego_speed_log[:t, b, j] if t else np.zeros(1)
            m = ego_metrics(speeds, self.advice_log[b, :, j])
            m.update(system)
            for name, total in self._extra_sums.items():
                m[f"ego_{name}"] = float(total[b, ego_vehicles[j]])
            if per_km:
                km = float(speeds.sum()) * dt / 1000.0
                m["ego_fuel_per_km_mg"] = m["ego_fuel_mg"] / km if km > 0 else math.nan
            m["traits"] = traits[j]
            m["vehicle_index"] = int(ego_vehicles[j])
            out.append(m)
        return out
