"""backend="highway": highway-env's road, vehicles and MOBIL under RingCore, and its
agreement with the numpy backend (the point of a reference backend)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import carp_bench  # noqa: F401  (registers the Gymnasium ids)
from carp_bench.envs.core import RingCore
from carp_bench.scenarios import get_scenario
from carp_bench.world import backend_class, scenario_backends, make_world
from lane_agreement import (assert_advised_change_lanes, assert_advised_keep_lanes,
                            assert_ratios, assert_same_traffic, lane_statistics, seed_means,
                            step_the_env_a_little)

pytestmark = pytest.mark.needs("highway")

TWO_LANE = get_scenario("carp/RingTwoLane-v0")


def test_the_gymnasium_env_runs_on_highway_env():
    step_the_env_a_little(gym.make("carp/RingTwoLane-v0", backend="highway",
                                   scenario=TWO_LANE.replace(warmup_steps=100,
                                                             horizon_steps=200)))
    assert backend_class("highway").max_lanes is None and "highway" in scenario_backends("carp/Highway-v0")
    assert "highway" not in scenario_backends("carp/Merge-v0")  # no merge lane there


def _trajectory(seed: int, steps: int):
    sc = TWO_LANE.replace(warmup_steps=0, horizon_steps=steps)
    core = RingCore(sc, backend="highway", num_advised=2)
    core.reset(np.arange(1), np.array([seed]))
    out = []
    for _ in range(steps):
        core.step(np.full((1, 2), 9.0))
        w = core.world
        out.append((w.positions_m.copy(), w.speeds_mps.copy(), w.lanes.copy()))
    return out, int(core.world.lane_changes[0])


def test_the_same_seed_gives_the_same_episode():
    # 100 steps from the initial queues: the released queues change lanes (37 times here)
    (a, changes), (b, _) = _trajectory(5, 100), _trajectory(5, 100)
    assert changes > 0  # the comparison covers lane changes
    for (xa, va, la), (xb, vb, lb) in zip(a, b):
        np.testing.assert_array_equal(xa, xb)
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_array_equal(la, lb)


def test_advised_vehicles_keep_their_lane_humans_change_and_nobody_collides():
    # a 20 s warm-up: the released queues change lanes in their first 10 s
    core = RingCore(TWO_LANE.replace(warmup_steps=200), batch_size=3, num_advised=4,
                    backend="highway")
    rings = np.arange(3)
    core.reset(rings, rings)
    start = core.world.lanes[rings[:, None], core.ego_idx].copy()
    assert (core.world.lane_changes > 0).all()
    for _ in range(300):
        core.step(np.full((3, 4), 9.0))
        assert (core.world.gaps_m > 0).all()
    np.testing.assert_array_equal(core.world.lanes[rings[:, None], core.ego_idx], start)
    assert not core.collided.any()
    roads = core.world._roads
    for b in rings:  # the lane highway-env steers to is the reported one
        assert [v.target_lane_index[2] for v in roads[b].vehicles] == list(core.world.lanes[b])


def test_a_ring_that_is_not_active_does_not_move_and_bad_lanes_are_refused():
    N = TWO_LANE.num_vehicles
    world = make_world("highway", TWO_LANE, batch_size=2)
    x = np.tile(np.arange(N) * 7.0, (2, 1))
    world.reset(np.arange(2), x, np.full((2, N), 5.0), lanes=np.tile(np.arange(N) % 2, (2, 1)))
    world.step(np.full((2, N), 5.0), active=np.array([True, False]))
    np.testing.assert_allclose(world.positions_m[0], (x[0] + 0.5) % TWO_LANE.ring_length_m)
    np.testing.assert_array_equal(world.positions_m[1], x[1])
    with pytest.raises(ValueError, match=r"lanes=\[2\] \(some of them\) is invalid; "
                                         r"allowed: ints in \[0, 2\)"):
        world.reset(np.arange(1), x[:1], np.zeros((1, N)), lanes=np.full((1, N), 2))
    with pytest.raises(ValueError, match=r"batch_size=33 is invalid for backend='highway'; "
                                         r"allowed: an int in \[1, 32\] \(each ring"):
        make_world("highway", TWO_LANE, batch_size=33)


SEEDS = np.arange(4)


def _assert_agree(ref: dict, hw: dict) -> None:
    """Seed means of the two backends: mean speeds within 1 m/s, spreads within 1.5 m/s,
    standstill fractions within 0.12, warm-up lane-change rates within a factor 2, and
    the horizon's lane-change rates both below 0.3 per vehicle and minute (after the
    warm-up hardly anyone changes lanes on either)."""
    m = seed_means(ref, hw)
    assert_same_traffic(m)
    assert 0.5 <= m["warm_lc_rate"][1] / m["warm_lc_rate"][0] <= 2.0, m


@pytest.fixture(scope="module")
def highway_stats():
    return lane_statistics("highway", TWO_LANE, SEEDS)


@pytest.mark.slow
def test_highway_env_agrees_with_the_numpy_backend(highway_stats):
    """highway-env's MOBIL and the numpy world's give the same traffic on
    carp/RingTwoLane-v0, within the tolerances of :func:`_assert_agree`. The one rule the
    numpy world first lacked, highway-env's "no lane change below 1 m/s"
    (``LaneChangeParams.min_speed_mps``), made them disagree badly: the released queues
    swapped lanes about twice per vehicle in the first 10 s and the waves came late. The
    remaining differences: highway-env takes the last acceptable side lane, not the better
    one, and a vehicle decides again only when its (continuous) change is done."""
    _assert_agree(lane_statistics("numpy", TWO_LANE, SEEDS), highway_stats)


HIGHWAY = get_scenario("carp/Highway-v0")
RING_V1 = get_scenario("carp/RingTwoLane-v1")
#: Shares the module fixtures of carp/RingTwoLane-v1 (one worker computes them).
SHARES_RING_V1 = pytest.mark.xdist_group("highway-ring-v1")


@pytest.mark.slow
def test_highway_env_agrees_with_the_numpy_backend_on_three_lanes():
    """carp/Highway-v0 (180 vehicles, 3 lanes, 1000 m), seeds 0-3: the tolerances of the
    two-lane ring hold on three lanes too (measured: mean speeds 8.27 vs 8.42 m/s over
    the horizon, spreads 5.09 vs 4.85, standstill 0.097 vs 0.078; warm-up lane changes
    0.488 vs 0.509 per vehicle and minute), and the one advised vehicle of version 0
    keeps its lane on both."""
    ref, hw = (lane_statistics(b, HIGHWAY, SEEDS) for b in ("numpy", "highway"))
    _assert_agree(ref, hw)
    assert_advised_keep_lanes(ref)
    assert_advised_keep_lanes(hw)


RING_V1_SEEDS = np.arange(6)


@pytest.fixture(scope="module")
def ring_v1_stats():
    """``{backend: statistics}`` of carp/RingTwoLane-v1 (18 advised vehicles, held at
    9 m/s), seeds 0-5, on numpy and highway-env."""
    return {b: lane_statistics(b, RING_V1, RING_V1_SEEDS) for b in ("numpy", "highway")}


@pytest.mark.slow
@SHARES_RING_V1
def test_highway_env_agrees_with_the_numpy_backend_on_version_1(ring_v1_stats):
    """carp/RingTwoLane-v1 (advised vehicles drive the humans' IDM and change lanes by
    MOBIL): the speeds, spreads and standstill agree within the tolerances, and so do the
    lane-change rates, in the warm-up and over the horizon (within a factor 2; measured
    0.366 vs 0.359 and 0.311 vs 0.337 per vehicle and minute). The horizon's rate is not
    "rare" as on version 0: the 18 advised vehicles drive IDM toward the advice, 9 m/s,
    instead of the humans' 30 m/s, and the humans behind them overtake (on numpy, 8 seeds:
    0.295 changes per vehicle and minute; 0.011 with the advice at 30 m/s)."""
    m = seed_means(ring_v1_stats["numpy"], ring_v1_stats["highway"])
    assert_same_traffic(m, horizon_lc_below=None)
    assert_ratios(m, warm_lc_rate=(0.5, 2.0), lc_rate=(0.5, 2.0))


@pytest.mark.slow
@SHARES_RING_V1
def test_advised_vehicles_change_lanes_on_version_1_in_highway_env(ring_v1_stats):
    """The core's all-False ``lane_keeping`` of version 1 reaches highway-env: advised
    vehicles are built with ``enable_lane_change=True`` and its MOBIL moves them, about
    as often as numpy's (measured: 35 % vs 41 % of them in another lane after the
    warm-up)."""
    assert_advised_change_lanes(ring_v1_stats["numpy"], ring_v1_stats["highway"], (0.5, 2.0))


def test_version_1_on_highway_env_is_the_numpy_backends_ring():
    # the version-1 rule lives in the core; on one lane highway-env moves the vehicles to
    # the core's speeds, so the ring is numpy's to the bit (400 steps, commands given)
    sc = get_scenario("carp/Ring-v1").replace(warmup_steps=100, horizon_steps=300)
    states = {}
    for backend in ("numpy", "highway"):
        core = RingCore(sc, backend=backend)
        core.reset(np.arange(1), np.array([7]))
        for _ in range(300):
            core.step(np.full((1, 1), 12.0))
        states[backend] = core.world.positions_m.copy(), core.world.speeds_mps.copy()
    np.testing.assert_array_equal(states["numpy"][0], states["highway"][0])
    np.testing.assert_array_equal(states["numpy"][1], states["highway"][1])
    assert np.ptp(states["numpy"][1]) > 1.0  # the traffic is not trivially uniform
