"""The fast lane code equals the code it replaced (commit 7dbeb57), to the bit.

``tests/mobil_reference.py`` holds the old code (the committed multi-lane leaderboard
results were made with it). Here the MOBIL step (its decisions), ``lane_leaders`` and
``lane_gaps`` (leaders and float gaps) are compared with it on random multi-lane
states, on states with exact ties (equal positions, vehicles at 0 and near ``L``, sort
keys a rounding apart), and whole worlds along episodes of the three multi-lane roads
(positions, speeds, lanes, lane-change counts); the division-free ring distance is
compared with ``np.mod`` bit for bit. No timings here: ``benchmarks/bench_lanes.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

import carp_bench  # noqa: F401  (registers the scenarios)
from carp_bench.envs.core import RingCore
from carp_bench.scenarios import LaneChangeParams, get_scenario
from carp_bench.behaviour.lanes import (_mod_ring, _on_ring, lane_gaps, lane_leaders,
                                    mobil_lane_changes)
from mobil_reference import (ReferenceNumpyRingWorld, reference_lane_gaps,
                             reference_lane_leaders, reference_mobil_lane_changes)

MULTILANE = ("carp/RingTwoLane-v0", "carp/Highway-v0", "carp/Merge-v0")


def _random_state(rng, scenario, B, *, ties: bool):
    """Positions, speeds, lanes and deciders ``(B, N)`` of a random multi-lane state;
    with ``ties``, positions on a coarse grid (many equal, some at 0), so nearest-vehicle
    ties are frequent."""
    N, L = scenario.num_vehicles, scenario.ring_length_m
    if ties:
        x = rng.integers(0, 40, size=(B, N)) * (L / 40.0)
        x[:, :3] = np.nextafter(L, 0.0)  # just short of the wrap, beside those at 0
    else:
        x = rng.uniform(0.0, L, size=(B, N))
    v = rng.uniform(0.0, 1.3 * scenario.idm.desired_speed_mps, size=(B, N))
    v[rng.random((B, N)) < 0.1] = 0.0
    lanes = rng.integers(0, scenario.num_lanes, size=(B, N))
    lanes[0] = 0  # a ring with every other lane empty
    if B > 1:
        lanes[1, :] = 0
        lanes[1, 5] = scenario.num_lanes - 1  # one vehicle alone in its lane
    deciders = rng.random((B, N)) < 0.5
    return x, v, lanes, deciders


@pytest.mark.parametrize("scenario_id", MULTILANE)
@pytest.mark.parametrize("ties", [False, True])
def test_fast_mobil_decides_as_the_ring_scan_on_random_states(scenario_id, ties):
    scenario = get_scenario(scenario_id)
    rng = np.random.default_rng(11)
    changes = 0
    for _ in range(30):
        x, v, lanes, deciders = _random_state(rng, scenario, 6, ties=ties)
        before = [a.copy() for a in (x, v, lanes, deciders)]
        got = mobil_lane_changes(x, v, lanes, deciders, scenario)
        want = reference_mobil_lane_changes(x, v, lanes, deciders, scenario)
        np.testing.assert_array_equal(got, want)
        assert got.dtype == want.dtype
        for a, b in zip((x, v, lanes, deciders), before):
            np.testing.assert_array_equal(a, b)  # the inputs are not changed
        changes += int((want != lanes).sum())
    assert changes > 0  # the states are ones where vehicles do change lanes


@pytest.mark.parametrize("L", [641.0, 1000.0, 0.3])
def test_the_division_free_mod_is_np_mod_to_the_bit(L):
    rng = np.random.default_rng(1)
    edges = [0.0, -0.0, 5e-324, 1e-300, 1e-17, L / 3, L / 2, np.nextafter(L, 0.0)]
    x = np.concatenate((rng.uniform(0.0, L, 2000), rng.uniform(0.0, 1e-12, 50),
                        L - rng.uniform(0.0, 1e-12, 50), edges))
    x = x[(x >= 0.0) & (x < L)]
    assert _on_ring(x, L)
    d = x[:, None] - x[None, :]
    np.testing.assert_array_equal(_mod_ring(d, L, True).view(np.uint64),
                                  np.mod(d, L).view(np.uint64))  # signs of zeros too
    off = np.append(x, [L, -1e-9])  # positions off [0, L): np.mod's own answers
    assert not _on_ring(off, L)
    d = off[:, None] - off[None, :]
    np.testing.assert_array_equal(_mod_ring(d, L, False).view(np.uint64),
                                  np.mod(d, L).view(np.uint64))


def test_fast_mobil_takes_lanes_of_a_small_int_type():
    # lanes as int8 (lane * N overflows int8 at N = 180): the same decisions, same dtype
    scenario = get_scenario("carp/Highway-v0")
    rng = np.random.default_rng(8)
    for _ in range(5):
        x, v, lanes, deciders = _random_state(rng, scenario, 3, ties=False)
        small = lanes.astype(np.int8)
        got = mobil_lane_changes(x, v, small, deciders, scenario)
        assert got.dtype == np.int8
        np.testing.assert_array_equal(got, reference_mobil_lane_changes(x, v, lanes, deciders,
                                                                        scenario))


@pytest.mark.parametrize("ties", [False, True])
def test_lane_leaders_are_the_stable_sorts(ties):
    # equal sort keys (equal positions in a lane, or positions a rounding apart once the
    # lane's offset is added) must keep the stable sort's index order
    scenario = get_scenario("carp/Highway-v0")
    L = scenario.ring_length_m
    rng = np.random.default_rng(4)
    for _ in range(30):
        x, _, lanes, _ = _random_state(rng, scenario, 5, ties=ties)
        x[2, 10], x[2, 11], lanes[2, 10:12] = 500.0, np.nextafter(500.0, L), 2  # one key
        for a, b in zip(lane_leaders(x, lanes, L), reference_lane_leaders(x, lanes, L)):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("ties", [False, True])
def test_lane_gaps_with_yielding_to_mergers_are_the_old_ones(ties):
    # the yielding search now looks at waiting mergers only; leaders, gaps and lane ends
    # must be the full search's
    scenario = get_scenario("carp/Merge-v0")
    rng = np.random.default_rng(2)
    yielded = 0
    for _ in range(30):
        x, _, lanes, _ = _random_state(rng, scenario, 6, ties=ties)
        got, want = lane_gaps(x, lanes, scenario), reference_lane_gaps(x, lanes, scenario)
        for a, b in zip(got, want):
            np.testing.assert_array_equal(a, b)
        yielded += int((want[0] != reference_lane_gaps(x, lanes, scenario.replace(
            id="test/NoMerge-v0", merge_lane_m=None, ramp_share=0.0))[0]).sum())
    assert yielded > 0  # some humans did yield to a merger


def test_fast_mobil_with_politeness_weighs_the_same_followers():
    # politeness > 0: the new and old followers' gains enter the decision, so a wrong
    # follower would show as another decision
    scenario = get_scenario("carp/Highway-v0")
    polite = scenario.replace(id="test/Polite-v0", lane_change=LaneChangeParams(
        politeness=0.5, min_accel_gain_mps2=0.05))
    rng = np.random.default_rng(5)
    for ties in (False, True):
        for _ in range(20):
            state = _random_state(rng, polite, 4, ties=ties)
            np.testing.assert_array_equal(mobil_lane_changes(*state, polite),
                                          reference_mobil_lane_changes(*state, polite))


def _episode(scenario_id, steps, reference: bool):
    """Lanes, positions, speeds and lane-change counts after ``steps`` steps of 3 rings of
    ``scenario_id`` on the numpy world, or on the world of the ring scan (``reference``)."""
    scenario = get_scenario(scenario_id).replace(id="test/Episode-v0", warmup_steps=0,
                                                 horizon_steps=steps)
    world = ReferenceNumpyRingWorld(scenario, 3) if reference else None
    core = RingCore(scenario, batch_size=3, world=world)
    core.reset(np.arange(3), np.arange(3))
    for _ in range(steps):
        core.step(core.simulated_commands())
    w = core.world
    return w.lanes.copy(), w.positions_m.copy(), w.speeds_mps.copy(), w.lane_changes.copy()


@pytest.mark.parametrize("scenario_id", MULTILANE)
def test_an_episode_with_the_fast_mobil_is_the_ring_scans_to_the_bit(scenario_id):
    got = _episode(scenario_id, 400, reference=False)
    want = _episode(scenario_id, 400, reference=True)
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)  # exact: the same floats, not close ones
    assert want[3].sum() > 0  # lanes did change along the way


@pytest.mark.parametrize("scenario_id", MULTILANE)
@pytest.mark.parametrize("ties", [False, True])
def test_the_ring_scan_and_the_lane_index_find_the_same(scenario_id, ties, monkeypatch):
    # _SCAN_CELLS only chooses how the nearest vehicles are found: all rows scanning
    # their rings, or all searching the sorted index, the same decisions to the bit
    from carp_bench.behaviour import lanes as lane_module
    scenario = get_scenario(scenario_id)
    rng = np.random.default_rng(3)
    for B in (1, 4):
        for _ in range(15):
            state = _random_state(rng, scenario, B, ties=ties)
            want = reference_mobil_lane_changes(*state, scenario)
            for cells in (0, 10 ** 9):
                monkeypatch.setattr(lane_module, "_SCAN_CELLS", cells)
                np.testing.assert_array_equal(mobil_lane_changes(*state, scenario), want)


@pytest.mark.parametrize("B", [1, 3, 30])
def test_lane_leaders_of_small_and_large_batches_are_the_stable_sorts(B):
    # the stable sort at once (few vehicles) or the unstable one checked for equal keys,
    # np.mod or the division-free mod: the same leaders and distances to the bit
    scenario = get_scenario("carp/Highway-v0")
    rng = np.random.default_rng(6)
    for ties in (False, True):
        x, _, lanes, _ = _random_state(rng, scenario, B, ties=ties)
        got = lane_leaders(x, lanes, scenario.ring_length_m)
        want = reference_lane_leaders(x, lanes, scenario.ring_length_m)
        for a, b in zip(got, want):
            np.testing.assert_array_equal(a, b)
            assert a.dtype == b.dtype
        np.testing.assert_array_equal(got[1].view(np.uint64), want[1].view(np.uint64))


def test_lane_gaps_of_one_ring_yield_as_the_old_ones():
    # one ring takes its waiting mergers without padding: the same leaders, gaps, ends
    scenario = get_scenario("carp/Merge-v0")
    no_merge = scenario.replace(id="test/NoMerge-v0", merge_lane_m=None, ramp_share=0.0)
    rng = np.random.default_rng(9)
    yielded = 0
    for ties in (False, True):
        for _ in range(20):
            x, _, lanes, _ = _random_state(rng, scenario, 4, ties=ties)
            for b in (2, 3):  # rings of both lanes (rings 0 and 1 keep to lane 0)
                one = x[b:b + 1], lanes[b:b + 1]
                want = reference_lane_gaps(*one, scenario)
                for got, ref in zip(lane_gaps(*one, scenario), want):
                    np.testing.assert_array_equal(got, ref)
                    assert got.dtype == ref.dtype
                yielded += int((want[0] != reference_lane_gaps(*one, no_merge)[0]).sum())
    assert yielded > 0


@pytest.mark.parametrize("scenario_id", MULTILANE)
def test_at_politeness_0_skipping_the_followers_gains_decides_the_same(scenario_id,
                                                                        monkeypatch):
    # the followers' gains (weighed 0) are skipped where _gains_finite proves them
    # finite; weighing them (as where it cannot) must decide the same
    from carp_bench.behaviour import lanes as lane_module
    scenario = get_scenario(scenario_id)
    assert scenario.lane_change.politeness == 0.0
    rng = np.random.default_rng(12)
    for _ in range(20):
        state = _random_state(rng, scenario, 4, ties=False)
        assert lane_module._gains_finite(state[1].ravel(), scenario.idm)
        skipped = mobil_lane_changes(*state, scenario)
        monkeypatch.setattr(lane_module, "_gains_finite", lambda *a: False)
        weighed = mobil_lane_changes(*state, scenario)
        monkeypatch.undo()
        np.testing.assert_array_equal(skipped, weighed)
        np.testing.assert_array_equal(skipped, reference_mobil_lane_changes(*state, scenario))


def test_gains_finite_bounds_the_speeds():
    from carp_bench.behaviour.lanes import _gains_finite
    idm = get_scenario("carp/Highway-v0").idm
    assert _gains_finite(np.array([0.0, 12.0, 45.0]), idm)
    assert not _gains_finite(np.array([0.0, np.nan]), idm)
    assert not _gains_finite(np.array([-1.0, 3.0]), idm)
    assert not _gains_finite(np.array([0.0, 1e160]), idm)  # (v / v0)^4 would overflow
    assert not _gains_finite(np.array([0.0, 1e80]), idm)  # (s* / s_min)^2 would
    with np.errstate(over="ignore", invalid="ignore"):
        from carp_bench.behaviour.idm import idm_acceleration
        a = idm_acceleration(np.array([1e80]), np.array([0.0]), np.array([1e-3]), idm)
    assert not np.isfinite(a).all()


def test_gains_finite_with_extreme_idm_parameters():
    from carp_bench.scenarios import IDMParams
    from carp_bench.behaviour.lanes import _gains_finite
    v = np.array([0.0, 30.0])
    assert not _gains_finite(v, IDMParams(max_accel_mps2=1e-200, comfort_decel_mps2=1e-200))
    assert not _gains_finite(v, IDMParams(max_accel_mps2=1e300))
    assert _gains_finite(v, IDMParams(exponent=7.5))


def test_the_mod_without_the_sign_of_zero_is_np_mod_as_a_number():
    L = 641.0
    rng = np.random.default_rng(2)
    x = np.concatenate((rng.uniform(0.0, L, 400), [0.0, 1e-300, np.nextafter(L, 0.0)]))
    d = x[:, None] - x[None, :]
    got, want = _mod_ring(d, L, True, zero_sign=False), np.mod(d, L)
    np.testing.assert_array_equal(got, want)  # -0.0 == 0.0
    nonzero = want != 0.0
    np.testing.assert_array_equal(got[nonzero].view(np.uint64), want[nonzero].view(np.uint64))
    np.testing.assert_array_equal((got + 0.0).view(np.uint64), want.view(np.uint64))
