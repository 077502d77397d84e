"""What the traffic of a road looks like, per backend: the statistics that compare the
lane-change models (numpy MOBIL, highway-env's MOBIL, SUMO's LC2013) on one scenario.

``python -m carp_bench.experiments.lanes`` prints them for carp/RingTwoLane-v0 on every
backend that can simulate it here (the README's table).
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np

__all__ = ["traffic_statistics", "STATISTICS", "format_statistics"]

#: Name -> what it is, of each statistic :func:`traffic_statistics` returns.
STATISTICS: dict[str, str] = {
    "end_mean": "mean speed at the end of the warm-up [m/s]",
    "end_spread": "speed spread (std across vehicles) at the end of the warm-up [m/s]",
    "end_stopped": "share of vehicles below 0.5 m/s at the end of the warm-up",
    "warm_lc_rate": "lane changes per vehicle and minute over the warm-up",
    "mean": "mean speed over the horizon [m/s]",
    "spread": "speed spread over the horizon [m/s]",
    "stopped": "share of vehicles below 0.5 m/s over the horizon",
    "lc_rate": "lane changes per vehicle and minute over the horizon",
}


def traffic_statistics(scenario, backend: str, seeds: Sequence[int], horizon_steps: int = 300,
                       advice_mps: float = 9.0) -> dict[str, np.ndarray]:
    """Per seed, the :data:`STATISTICS` of ``scenario`` on ``backend``: at the end of the
    warm-up, and as means over ``horizon_steps`` steps after it with one advised vehicle
    held at ``advice_mps``. Also ``"wall_s"``: the seconds it took (all seeds)."""
    from carp_bench.envs.core import RingCore
    from carp_bench.scenarios import get_scenario

    from carp_bench.world import backend_class

    sc = get_scenario(scenario)
    seeds = np.asarray(seeds)
    start = time.perf_counter()
    per_world = backend_class(backend).max_batch_size or len(seeds)  # libsumo: one ring
    parts = [_statistics(RingCore(sc, batch_size=len(chunk), backend=backend), chunk,
                         horizon_steps, advice_mps)
             for chunk in np.array_split(seeds, -(-len(seeds) // per_world))]
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out["wall_s"] = np.asarray(time.perf_counter() - start)
    return out


def _statistics(core, seeds: np.ndarray, horizon_steps: int,
                advice_mps: float) -> dict[str, np.ndarray]:
    sc, w = core.scenario, core.world
    try:
        core.reset(np.arange(len(seeds)), seeds)
        v = w.speeds_mps
        stats = {"end_mean": v.mean(1), "end_spread": v.std(1),
                 "end_stopped": (v < 0.5).mean(1),
                 "warm_lc_rate": w.lane_changes / sc.num_vehicles
                 / (sc.warmup_steps * sc.step_s / 60)}
        warm_changes = w.lane_changes.copy()
        mean, spread, stopped = [], [], []
        for _ in range(horizon_steps):
            core.step(np.full((len(seeds), 1), advice_mps))
            v = w.speeds_mps
            mean.append(v.mean(1))
            spread.append(v.std(1))
            stopped.append((v < 0.5).mean(1))
        if core.collided.any():
            raise RuntimeError(f"collisions on backend={core.backend!r} in seeds "
                               f"{list(seeds[core.collided])}")
        stats.update(mean=np.mean(mean, 0), spread=np.mean(spread, 0),
                     stopped=np.mean(stopped, 0),
                     lc_rate=(w.lane_changes - warm_changes) / sc.num_vehicles
                     / (horizon_steps * sc.step_s / 60))
    finally:
        core.close()
    return {k: np.asarray(v, dtype=float) for k, v in stats.items()}


def format_statistics(per_backend: dict[str, dict[str, np.ndarray]]) -> str:
    """A table: a row per statistic (mean over seeds), a column per backend."""
    from carp_bench.tables import format_table

    names = list(per_backend)
    rows = [{"what": what, **{b: f"{per_backend[b][k].mean():.3f}" for b in names}}
            for k, what in STATISTICS.items()]
    return format_table(rows, [("what", "statistic (mean over seeds)")] + [(b, b) for b in names])


def main() -> None:
    from carp_bench.world import scenario_backends

    sid, seeds = "carp/RingTwoLane-v0", range(8)
    results = {}
    for backend in scenario_backends(sid):
        if backend == "traci":
            continue  # the same SUMO as "sumo", over a socket
        results[backend] = traffic_statistics(sid, backend, seeds)
        print(f"{backend}: {float(results[backend]['wall_s']):.1f} s", flush=True)
    print(f"\n{sid}, seeds 0-7, 300 horizon steps with one advised vehicle at 9 m/s\n")
    print(format_statistics(results))


if __name__ == "__main__":
    main()
