"""What the traffic of a road looks like, per backend: the statistics that compare the
lane-change models (numpy MOBIL, highway-env's MOBIL, SUMO's LC2013) on roads of several
lanes.

``python -m carp_bench.experiments.lanes [SCENARIO ...]`` prints a table per scenario
(default :data:`DEFAULT_SCENARIOS`: carp/RingTwoLane-v0, carp/Highway-v0 and the
version-1 roads) with a column per backend that can simulate it here
(:func:`carp_bench.world.scenario_backends`; ``traci`` is left out, the same SUMO as
``sumo``): the docs' tables of the roads page.
"""

from __future__ import annotations

import argparse
import time
from typing import Sequence

import numpy as np

__all__ = ["traffic_statistics", "STATISTICS", "DEFAULT_SCENARIOS", "format_statistics",
           "main"]

#: Name -> what it is, of each statistic :func:`traffic_statistics` returns.
STATISTICS: dict[str, str] = {
    "end_mean": "mean speed at the end of the warm-up [m/s]",
    "end_spread": "speed spread (std across vehicles) at the end of the warm-up [m/s]",
    "end_stopped": "share of vehicles below 0.5 m/s at the end of the warm-up",
    "warm_lc_rate": "lane changes per vehicle and minute over the warm-up",
    "warm_advised_moved": "share of advised vehicles in another lane after the warm-up",
    "mean": "mean speed over the horizon [m/s]",
    "spread": "speed spread over the horizon [m/s]",
    "stopped": "share of vehicles below 0.5 m/s over the horizon",
    "lc_rate": "lane changes per vehicle and minute over the horizon",
    "advised_lc_rate": "lane changes per advised vehicle and minute over the horizon",
}

#: The scenarios ``main`` measures: version 0's two- and three-lane roads, and version 1
#: of every road of several lanes (the penetration tasks; on carp/Merge-v1 only numpy and
#: numba, the backends with a merge lane).
DEFAULT_SCENARIOS = ("carp/RingTwoLane-v0", "carp/Highway-v0", "carp/RingTwoLane-v1",
                     "carp/Highway-v1", "carp/Merge-v1")


def traffic_statistics(scenario, backend: str, seeds: Sequence[int], horizon_steps: int = 300,
                       advice_mps: float = 9.0) -> dict[str, np.ndarray]:
    """Per seed, the :data:`STATISTICS` of ``scenario`` on ``backend``: at the end of the
    warm-up, and as means over ``horizon_steps`` steps after it with every advised
    vehicle (the scenario's ``num_advised``) held at the constant advice ``advice_mps``
    [m/s]. Each array has shape ``(len(seeds),)``; also ``"wall_s"``: the seconds it took
    (all seeds, a 0-d array).

    Where the advised vehicles change lanes (``Scenario.advised_change_lanes``, version 1
    of a road of several lanes) ``warm_advised_moved`` and ``advised_lc_rate`` show that
    they do; elsewhere both are 0. The lanes the advised vehicles start the warm-up in
    are those of the same seed's reset without a warm-up (on the numpy backend: the
    placement is the core's, the same on every backend).
    """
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


def _start_lanes(sc, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lanes ``(R, N)`` and advised indices ``(R, k)`` of the seeds' resets before
    any warm-up step."""
    from carp_bench.envs.core import RingCore

    core = RingCore(sc.replace(warmup_steps=0), batch_size=len(seeds), backend="numpy")
    try:
        core.reset(np.arange(len(seeds)), seeds)
        return core.world.lanes.copy(), core.ego_idx.copy()
    finally:
        core.close()


def _lane_changes(world) -> np.ndarray:
    """Each ring's lane changes since its reset ``(B,)`` (none on one lane)."""
    if not world.multilane:
        return np.zeros(world.batch_size, dtype=np.int64)
    return world.lane_changes.copy()


def _statistics(core, seeds: np.ndarray, horizon_steps: int,
                advice_mps: float) -> dict[str, np.ndarray]:
    sc, w, k = core.scenario, core.world, core.num_advised
    rows = np.arange(len(seeds))[:, None]
    try:
        start_lanes, start_ego = _start_lanes(sc, seeds)
        core.reset(np.arange(len(seeds)), seeds)
        if not np.array_equal(core.ego_idx, start_ego):
            raise RuntimeError("the advised vehicles of a reset without a warm-up are "
                               "not those of the reset with one")
        ego = core.ego_idx
        v = w.speeds_mps
        stats = {"end_mean": v.mean(1), "end_spread": v.std(1),
                 "end_stopped": (v < 0.5).mean(1),
                 "warm_lc_rate": _lane_changes(w) / sc.num_vehicles
                 / (sc.warmup_steps * sc.step_s / 60),
                 "warm_advised_moved": (w.lanes[rows, ego] != start_lanes[rows, ego]).mean(1)}
        warm_changes = _lane_changes(w)
        advised_lanes = w.lanes[rows, ego].copy()
        advised_changes = np.zeros(len(seeds))
        commands = np.full((len(seeds), k), advice_mps)
        mean, spread, stopped = [], [], []
        for _ in range(horizon_steps):
            core.step(commands)
            v = w.speeds_mps
            mean.append(v.mean(1))
            spread.append(v.std(1))
            stopped.append((v < 0.5).mean(1))
            now = w.lanes[rows, ego]
            advised_changes += (now != advised_lanes).sum(1)
            advised_lanes[...] = now
        if core.collided.any():
            raise RuntimeError(f"collisions on backend={core.backend!r} in seeds "
                               f"{list(seeds[core.collided])}")
        minutes = horizon_steps * sc.step_s / 60
        stats.update(mean=np.mean(mean, 0), spread=np.mean(spread, 0),
                     stopped=np.mean(stopped, 0),
                     lc_rate=(_lane_changes(w) - warm_changes) / sc.num_vehicles / minutes,
                     advised_lc_rate=advised_changes / k / minutes)
    finally:
        core.close()
    return {name: np.asarray(value, dtype=float) for name, value in stats.items()}


def format_statistics(per_backend: dict[str, dict[str, np.ndarray]]) -> str:
    """A table: a row per statistic (mean over seeds), a column per backend."""
    from carp_bench.tables import format_table

    names = list(per_backend)
    rows = [{"what": what, **{b: f"{per_backend[b][k].mean():.3f}" for b in names}}
            for k, what in STATISTICS.items()]
    return format_table(rows, [("what", "statistic (mean over seeds)")] + [(b, b) for b in names])


def main(argv: Sequence[str] | None = None) -> None:
    """Print a table of :func:`traffic_statistics` per scenario, a column per backend
    that simulates it (``traci`` left out), with the seconds each backend took. A backend
    whose extra is not installed is left out too, with a line that says how to add it."""
    from carp_bench.extras import MissingExtraError, require_backend
    from carp_bench.scenarios import get_scenario
    from carp_bench.validation import positive_int
    from carp_bench.world import scenario_backends

    parser = argparse.ArgumentParser(prog="python -m carp_bench.experiments.lanes",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("scenarios", nargs="*", default=list(DEFAULT_SCENARIOS),
                        help="scenario ids (default: %(default)s)")
    parser.add_argument("--seeds", type=int, default=8, help="seeds 0..N-1 (default 8)")
    parser.add_argument("--horizon-steps", type=int, default=300,
                        help="steps after the warm-up (default 300)")
    parser.add_argument("--advice", type=float, default=9.0,
                        help="the constant advice of every advised vehicle [m/s] (default 9)")
    args = parser.parse_args(argv)
    seeds = range(positive_int(args.seeds, "seeds"))
    horizon = positive_int(args.horizon_steps, "horizon_steps")
    for sid in args.scenarios:
        sc = get_scenario(sid)
        results = {}
        for backend in scenario_backends(sc):
            if backend == "traci":
                continue  # the same SUMO as "sumo", over a socket
            try:
                require_backend(backend)
            except MissingExtraError as exc:
                print(f"{sc.id} on {backend}: left out ({exc})", flush=True)
                continue
            results[backend] = traffic_statistics(sc, backend, seeds, horizon, args.advice)
            print(f"{sc.id} on {backend}: {float(results[backend]['wall_s']):.1f} s", flush=True)
        k = sc.num_advised
        print(f"\n{sc.id}, seeds 0-{len(seeds) - 1}, {horizon} horizon steps with "
              f"{k} advised vehicle{'s' if k > 1 else ''} at {args.advice:g} m/s\n")
        print(format_statistics(results) + "\n", flush=True)


if __name__ == "__main__":
    main()
