"""Roads of several lanes: leaders per lane, MOBIL lane changes, the multi-lane scenarios."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import carp_bench  # noqa: F401  (registers the Gymnasium ids)
from carp_bench.envs.core import RingCore
from carp_bench.envs.placement import initial_queue
from carp_bench.scenarios import LaneChangeParams, get_scenario
from carp_bench.world import scenario_backends, make_world, ring_gaps
from carp_bench.behaviour.lanes import lane_leaders, mobil_lane_changes

MULTILANE = ("carp/RingTwoLane-v0", "carp/Highway-v0", "carp/Merge-v0")


def _brute_leaders(x, lanes, L):
    B, N = x.shape
    leader, dist = np.zeros((B, N), int), np.zeros((B, N))
    for b in range(B):
        for i in range(N):
            best, who = L, i
            for j in range(N):
                if j != i and lanes[b, j] == lanes[b, i]:
                    d = (x[b, j] - x[b, i]) % L
                    if d < best:
                        best, who = d, j
            leader[b, i], dist[b, i] = who, best
    return leader, dist


def test_lane_leaders_match_a_brute_force_search():
    rng = np.random.default_rng(3)
    L = 500.0
    x = rng.uniform(0, L, size=(6, 25))
    lanes = rng.integers(0, 3, size=(6, 25))
    lanes[0] = 1  # one ring all in one lane, one vehicle alone in its lane
    lanes[1, :] = 0
    lanes[1, 7] = 2
    leader, dist = lane_leaders(x, lanes, L)
    want_leader, want_dist = _brute_leaders(x, lanes, L)
    np.testing.assert_array_equal(leader, want_leader)
    np.testing.assert_allclose(dist, want_dist)
    assert leader[1, 7] == 7 and dist[1, 7] == L


def test_on_one_lane_the_leaders_are_the_ring_order():
    rng = np.random.default_rng(0)
    x = np.sort(rng.uniform(0, 300.0, size=(4, 12)), axis=1)
    leader, dist = lane_leaders(x, np.zeros_like(x, dtype=int), 300.0)
    np.testing.assert_array_equal(leader, np.tile((np.arange(12) + 1) % 12, (4, 1)))
    np.testing.assert_allclose(dist - 5.0, ring_gaps(x, 300.0, 5.0))


def _two_lane(**changes):
    return get_scenario("carp/RingTwoLane-v0").replace(id="test/Lanes-v0", **changes)


def test_mobil_leaves_a_queue_for_an_empty_lane_and_not_into_a_close_follower():
    sc = _two_lane(num_vehicles=4)
    # vehicle 0 at 10 m/s closes on a stopped vehicle 1 in lane 0; lane 1 is empty ahead
    x = np.array([[100.0, 115.0, 60.0, 300.0]])
    v = np.array([[10.0, 0.0, 10.0, 10.0]])
    lanes = np.array([[0, 0, 0, 0]])
    deciders = np.array([[True, False, False, False]])
    assert mobil_lane_changes(x, v, lanes, deciders, sc)[0, 0] == 1
    # the same, with a fast car close behind in lane 1: the change would make it brake
    lanes_busy = np.array([[0, 0, 1, 0]])
    x_busy = np.array([[100.0, 115.0, 92.0, 300.0]])
    v_busy = np.array([[10.0, 0.0, 20.0, 10.0]])
    assert mobil_lane_changes(x_busy, v_busy, lanes_busy, deciders, sc)[0, 0] == 0
    # a vehicle that is not deciding never moves
    assert (mobil_lane_changes(x, v, lanes, ~deciders, sc)[0, 0] == 0)


def test_a_higher_gain_threshold_means_fewer_lane_changes():
    seeds = np.arange(4)
    counts = []
    for gain in (0.2, 3.0):
        sc = _two_lane(lane_change=LaneChangeParams(min_accel_gain_mps2=gain))
        core = RingCore(sc, batch_size=len(seeds))
        core.reset(np.arange(len(seeds)), seeds)
        counts.append(core.world.lane_changes.sum())
    assert counts[0] > 50 and counts[1] < counts[0] / 5, counts


def test_advised_vehicles_keep_their_lane_and_nobody_collides():
    core = RingCore("carp/RingTwoLane-v0", batch_size=3, num_advised=4)
    core.reset(np.arange(3), np.arange(3))
    start = core.world.lanes[np.arange(3)[:, None], core.ego_idx].copy()
    for _ in range(600):
        core.step(np.full((3, 4), 9.0))
    assert core.world.lane_changes.min() > 0
    np.testing.assert_array_equal(core.world.lanes[np.arange(3)[:, None], core.ego_idx], start)
    assert not core.collided.any()
    assert (core.world.gaps_m > 0).all()


def test_initial_queue_on_one_lane_is_the_old_queue_to_the_bit():
    sc = get_scenario("carp/Ring-v0")
    rng, ref = np.random.default_rng(11), np.random.default_rng(11)
    x, lanes = initial_queue(sc, rng)
    gaps = ref.uniform(*sc.initial_gap_range_m, size=sc.num_vehicles)
    queue = np.zeros(sc.num_vehicles)
    queue[1:] = np.cumsum(gaps[:-1] + sc.vehicle_length_m)
    np.testing.assert_array_equal(x, np.roll(queue, int(ref.integers(sc.num_vehicles))))
    assert (lanes == 0).all()


@pytest.mark.parametrize("scenario_id", MULTILANE)
def test_initial_queue_fills_every_lane_without_overlap(scenario_id):
    sc = get_scenario(scenario_id)
    x, lanes = initial_queue(sc, np.random.default_rng(0))
    counts = np.bincount(lanes, minlength=sc.num_lanes)
    assert counts[:sc.start_lanes].max() - counts[:sc.start_lanes].min() <= 1
    assert counts[sc.start_lanes:].sum() == 0  # nobody starts in a merge lane
    _, dist = lane_leaders(x[None], lanes[None], sc.ring_length_m)
    assert (dist - sc.vehicle_length_m >= sc.initial_gap_range_m[0] - 1e-9).all()


def test_bad_lane_inputs_name_the_parameter_and_the_allowed_values():
    base = get_scenario("carp/Ring-v0")
    with pytest.raises(ValueError, match=r"num_lanes=0 is invalid; allowed: an int >= 1"):
        base.replace(id="test/Bad-v0", num_lanes=0)
    with pytest.raises(ValueError, match=r"politeness=2.0 is invalid; allowed: a number in"):
        LaneChangeParams(politeness=2.0)
    with pytest.raises(ValueError, match=r"num_vehicles=300 is invalid; allowed: few enough"):
        base.replace(id="test/Bad-v0", num_lanes=2, num_vehicles=300)
    with pytest.raises(ValueError, match=r"backend='sumo' is invalid for scenario "
                                         r"'carp/Merge-v0' \(num_lanes=2, merge lane "
                                         r"\(300.0, 450.0\)\); allowed: \["):
        make_world("sumo", get_scenario("carp/Merge-v0"))  # SUMO has no merge lane
    # (the compiled execution simulates every road: numba is no longer refused here)
    assert "numba" in scenario_backends("carp/Highway-v0")
    with pytest.raises(ValueError, match=r"num_advised=181 is invalid; allowed: an int in \[1, 180\]"):
        RingCore("carp/Highway-v0", num_advised=181)
    with pytest.raises(ValueError, match=r"penetration=1.5 is invalid"):
        carp_bench.parallel_env("carp/Highway-v0", penetration=1.5)
    assert "numpy" in scenario_backends("carp/Highway-v0")
    assert "sumo" in scenario_backends("carp/RingTwoLane-v0")
    assert "sumo" not in scenario_backends("carp/Merge-v0")


def test_single_lane_scenarios_hash_as_before():
    """The lane fields are left out of a one-lane scenario's simulation dict (so every
    published Ring-v0 result keeps its protocol hash) and kept on several lanes."""
    assert "num_lanes" not in get_scenario("carp/Ring-v0").simulation_dict()
    assert get_scenario("carp/Highway-v0").simulation_dict()["num_lanes"] == 3


def test_ring_frame_draws_a_circle_per_lane_and_each_vehicle_on_its_own():
    from carp_bench.envs.render import ring_frame

    road = (ring_frame(np.array([]), 1000.0, num_lanes=3) == (190, 190, 190)).all(axis=2)
    assert len(np.flatnonzero(np.diff(road[:128, 128].astype(int)) == 1)) == 3

    def dot_row(lane):  # one vehicle at the top of the ring (position 0)
        img = ring_frame(np.array([0.0]), 1000.0, speeds_mps=np.array([0.0]),
                         lanes=np.array([lane]), num_lanes=3, legend=False)
        red = (img == (214, 39, 40)).all(axis=2)  # the legend's bar starts in this red too
        return np.flatnonzero(red.any(axis=1)).mean()

    assert dot_row(2) - dot_row(0) == pytest.approx(2 * 256 / 32, abs=1.0)


@pytest.mark.parametrize("scenario_id", MULTILANE)
def test_every_view_renders_the_multilane_road(scenario_id):
    # a 100-step warm-up: the released queues have spread over the lanes (the full
    # warm-up's waves are not what is drawn differently)
    sc = get_scenario(scenario_id).replace(warmup_steps=100)
    env = gym.make(scenario_id, scenario=sc, hold_steps=50, render_mode="rgb_array")
    env.reset(seed=0)
    gym_frame = env.render()
    env.close()
    par = carp_bench.parallel_env(sc, render_mode="rgb_array")
    par.reset(seed=0)
    np.testing.assert_array_equal(par.render(), gym_frame)  # same seed, same picture
    assert gym_frame.shape == (256, 256, 3) and (gym_frame == 0).all(axis=2).any()  # advised


def test_merge_lane_users_take_it_and_every_merger_leaves_before_its_end():
    sc = get_scenario("carp/Merge-v0")
    core = RingCore(sc, batch_size=4, num_advised=2)
    core.reset(np.arange(4), np.arange(4))
    start, end = sc.merge_lane_m
    seen_in_ramp = np.zeros((4, sc.num_vehicles), dtype=bool)
    for _ in range(1500):
        core.step(np.full((4, 2), 9.0))
        w = core.world
        ramp = w.lanes == sc.num_lanes - 1
        seen_in_ramp |= ramp
        x = w.positions_m[ramp]
        assert ((x >= start) & (x < end)).all()  # the merge lane is only where it exists
    assert not core.collided.any()
    users = core.world._ramp
    # in 150 s of stop-and-go a user passes the ramp's start once or twice, and skips it
    # when the place there is taken
    assert users.sum(axis=1).min() >= 5 and seen_in_ramp[users].mean() >= 0.8
    assert not seen_in_ramp[np.arange(4)[:, None], core.ego_idx].any()  # advised: keep lane


def test_bad_merge_lane_values_name_the_parameter():
    base = get_scenario("carp/Ring-v0")
    with pytest.raises(ValueError, match=r"merge_lane_m=\(300.0, 100.0\) is invalid; allowed"):
        base.replace(id="test/Bad-v0", num_lanes=2, merge_lane_m=(300.0, 100.0))
    with pytest.raises(ValueError, match=r"merge_lane_m=\(0.0, 50.0\) is invalid"):
        base.replace(id="test/Bad-v0", merge_lane_m=(0.0, 50.0))  # one lane: no merge lane
    with pytest.raises(ValueError, match=r"ramp_share=0.5 is invalid; allowed: a fraction"):
        base.replace(id="test/Bad-v0", num_lanes=2, ramp_share=0.5)


def test_ring_frame_draws_a_merge_lane_on_its_span_only():
    from carp_bench.envs.render import ring_frame

    img = ring_frame(np.array([]), 1000.0, num_lanes=2, merge_lane_m=(400.0, 600.0))
    road = (img == (190, 190, 190)).all(axis=2)
    inner_r = 0.40 * 256 - 256 / 32  # the second lane's circle
    c = 127.5

    def at(position_m):  # the inner circle's pixel at this position (0 at the top)
        a = 2 * np.pi * position_m / 1000.0
        return road[int(round(c - inner_r * np.cos(a))), int(round(c + inner_r * np.sin(a)))]

    assert at(500.0) and not at(0.0) and not at(250.0) and not at(750.0)
