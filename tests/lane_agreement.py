"""Traffic statistics of a multi-lane scenario on one backend, for the tests that hold a
backend's lane changes to the numpy world's (``tests/test_highway_world.py``,
``tests/test_sumo.py``; no tests here)."""

from __future__ import annotations

import numpy as np

from carp_bench.experiments.lanes import traffic_statistics

#: Mean speed, spread and standstill fraction, at the end of the warm-up and over the
#: horizon: the largest difference of seed means two backends may show [m/s, m/s, -].
TRAFFIC_TOLERANCES = (("end_mean", 1.0), ("mean", 1.0), ("end_spread", 1.5),
                      ("spread", 1.5), ("end_stopped", 0.12), ("stopped", 0.12))


def lane_statistics(backend: str, scenario, seeds, horizon: int = 300) -> dict[str, np.ndarray]:
    """:func:`carp_bench.experiments.lanes.traffic_statistics` (per seed, at the end of the
    warm-up and over ``horizon`` steps with every advised vehicle at 9 m/s)."""
    return traffic_statistics(scenario, backend, seeds, horizon_steps=horizon)


def seed_means(ref: dict, other: dict) -> dict[str, tuple[float, float]]:
    """``{statistic: (mean over ref's seeds, mean over other's seeds)}``."""
    return {k: (float(ref[k].mean()), float(other[k].mean())) for k in ref}


def assert_same_traffic(m: dict[str, tuple[float, float]],
                        horizon_lc_below: float | None = 0.3) -> None:
    """The seed means of :data:`TRAFFIC_TOLERANCES` agree, and after the warm-up both
    backends change lanes rarely (below ``horizon_lc_below`` changes per vehicle and
    minute; ``None``: not asserted, for a road where the advice makes vehicles change
    lanes, whose test asserts its own bound on the lane-change rates)."""
    for key, tol in TRAFFIC_TOLERANCES:
        assert abs(m[key][0] - m[key][1]) <= tol, (key, m)
    if horizon_lc_below is not None:
        assert m["lc_rate"][0] < horizon_lc_below and m["lc_rate"][1] < horizon_lc_below, m


def assert_ratios(m: dict[str, tuple[float, float]], **bands: tuple[float, float]) -> None:
    """For each ``statistic=(low, high)``: the second backend's seed mean is between
    ``low`` and ``high`` times the first's (for rates that differ, as measured)."""
    for key, (low, high) in bands.items():
        assert low <= m[key][1] / m[key][0] <= high, (key, m)


def assert_advised_change_lanes(ref: dict[str, np.ndarray], other: dict[str, np.ndarray],
                                moved_ratio: tuple[float, float]) -> None:
    """On a road whose advised vehicles change lanes (version 1), on both backends: in
    every seed some advised vehicle ends the warm-up in another lane than it started in,
    and over the seeds' horizons (the advice in force) some advised vehicle changes
    lanes; the share of advised vehicles moved in the warm-up on ``other`` is within
    ``moved_ratio`` (low, high) times that on ``ref``."""
    for stats in (ref, other):
        assert (stats["warm_advised_moved"] > 0).all(), stats["warm_advised_moved"]
        assert stats["advised_lc_rate"].sum() > 0, stats["advised_lc_rate"]
    assert_ratios(seed_means(ref, other), warm_advised_moved=moved_ratio)


def assert_advised_keep_lanes(stats: dict[str, np.ndarray]) -> None:
    """On a road whose advised vehicles keep their lane (version 0): none moved, in the
    warm-up or the horizon, while the humans changed lanes."""
    assert (stats["warm_advised_moved"] == 0).all() and (stats["advised_lc_rate"] == 0).all()
    assert (stats["warm_lc_rate"] > 0).all()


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
