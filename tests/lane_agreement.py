"""Traffic statistics of a multi-lane scenario on one backend, for the tests that hold a
backend's lane changes to the numpy world's (``tests/test_highway_world.py``,
``tests/test_sumo.py``; no tests here)."""

from __future__ import annotations

import numpy as np

from carp_bench.envs.core import RingCore

#: Mean speed, spread and standstill fraction, at the end of the warm-up and over the
#: horizon: the largest difference of seed means two backends may show [m/s, m/s, -].
TRAFFIC_TOLERANCES = (("end_mean", 1.0), ("mean", 1.0), ("end_spread", 1.5),
                      ("spread", 1.5), ("end_stopped", 0.12), ("stopped", 0.12))


def lane_statistics(backend: str, scenario, seeds, horizon: int = 300,
                    rings_per_world: int | None = None) -> dict[str, np.ndarray]:
    """Per seed: at the end of the warm-up and as means over ``horizon`` steps (one
    advised vehicle held at 9 m/s), the mean speed, the speed spread (std across the
    vehicles), the fraction of vehicles below 0.5 m/s, and lane changes per vehicle and
    minute (warm-up and horizon separately). The seeds run ``rings_per_world`` at a time
    (all at once by default; 1 for a backend of one ring per world)."""
    sc, seeds = scenario, np.asarray(seeds)
    step = len(seeds) if rings_per_world is None else rings_per_world
    parts = []
    for first in range(0, len(seeds), step):
        batch = seeds[first:first + step]
        core = RingCore(sc, batch_size=len(batch), backend=backend)
        try:
            parts.append(_run(core, batch, horizon))
        finally:
            core.close()
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _run(core: RingCore, seeds: np.ndarray, horizon: int) -> dict[str, np.ndarray]:
    sc, B = core.scenario, len(seeds)
    core.reset(np.arange(B), seeds)
    w = core.world
    minutes_warm = sc.warmup_steps * sc.step_s / 60
    stats = {"end_mean": w.speeds_mps.mean(1), "end_spread": w.speeds_mps.std(1),
             "end_stopped": (w.speeds_mps < 0.5).mean(1),
             "warm_lc_rate": w.lane_changes / sc.num_vehicles / minutes_warm}
    warm_changes = w.lane_changes.copy()
    mean, spread, stopped = [], [], []
    for _ in range(horizon):
        core.step(np.full((B, 1), 9.0))
        mean.append(w.speeds_mps.mean(1))
        spread.append(w.speeds_mps.std(1))
        stopped.append((w.speeds_mps < 0.5).mean(1))
    assert not core.collided.any()
    stats.update(mean=np.mean(mean, 0), spread=np.mean(spread, 0),
                 stopped=np.mean(stopped, 0),
                 lc_rate=(w.lane_changes - warm_changes) / sc.num_vehicles
                 / (horizon * sc.step_s / 60))
    return {k: np.asarray(v, dtype=float) for k, v in stats.items()}


def seed_means(ref: dict, other: dict) -> dict[str, tuple[float, float]]:
    """``{statistic: (mean over ref's seeds, mean over other's seeds)}``."""
    return {k: (float(ref[k].mean()), float(other[k].mean())) for k in ref}


def assert_same_traffic(m: dict[str, tuple[float, float]]) -> None:
    """The seed means of :data:`TRAFFIC_TOLERANCES` agree, and after the warm-up both
    backends change lanes rarely (below 0.3 changes per vehicle and minute)."""
    for key, tol in TRAFFIC_TOLERANCES:
        assert abs(m[key][0] - m[key][1]) <= tol, (key, m)
    assert m["lc_rate"][0] < 0.3 and m["lc_rate"][1] < 0.3, m


def step_the_env_a_little(env, seed: int = 3, steps: int = 4) -> None:
    """Reset a Gymnasium env and take ``steps`` random actions: observations in the space
    and finite, rewards finite, no termination; the env is closed afterwards."""
    try:
        obs, _ = env.reset(seed=seed)
        assert env.observation_space.contains(obs) and np.isfinite(obs).all()
        for _ in range(steps):
            obs, reward, terminated, _truncated, _ = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs) and np.isfinite(obs).all()
            assert np.isfinite(reward) and not terminated
    finally:
        env.close()
