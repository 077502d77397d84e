"""The warm-up ends in stop-and-go waves (SPEC Decision 4), on every road."""

import numpy as np
import pytest

from carp_bench.envs.core import RingCore


@pytest.mark.parametrize("scenario_id", ["carp/Ring-v0", "carp/RingTwoLane-v0",
                                         "carp/Highway-v0", "carp/Merge-v0"])
def test_warmup_ends_in_stop_and_go_over_many_seeds(scenario_id):
    seeds = np.arange(30)
    core = RingCore(scenario_id, batch_size=len(seeds))
    warm = core.reset(np.arange(len(seeds)), seeds, record_warmup=True)
    v = core.world.speeds_mps
    spread = v.std(axis=1)
    stopped = v.min(axis=1) < 3.0
    waves = (spread >= 1.5) & stopped
    assert waves.mean() >= 0.9, (spread, v.min(axis=1))
    # and the waves are not a start-up transient fading out: spread stays high in the
    # last quarter of the warm-up
    late = warm["speeds_mps"][-225:].std(axis=2).mean(axis=0)
    assert (late > 1.5).mean() >= 0.9


def test_even_spacing_would_not_have_waves():
    """Why the queue start exists: even spacing at equilibrium speed stays smooth."""
    core = RingCore(batch_size=5)
    core.reset(np.arange(5), np.arange(5))
    sc = core.scenario
    x = np.arange(sc.num_vehicles) * sc.ring_length_m / sc.num_vehicles
    core.world.reset(np.arange(5), np.tile(x, (5, 1)), np.full((5, sc.num_vehicles), 8.98))
    active = np.ones(5, dtype=bool)
    for _ in range(sc.warmup_steps):
        core._advance(active, ego_commands=None)
    assert (core.world.speeds_mps.std(axis=1) < 1.5).all()


def test_the_merge_is_the_bottleneck():
    """carp/Merge-v0's waves come from its merge: the same ring and warm-up without the
    merge lane keeps every vehicle above 3 m/s."""
    from carp_bench.scenarios import get_scenario

    plain = get_scenario("carp/Merge-v0").replace(id="test/NoMerge-v0", num_lanes=1,
                                                  merge_lane_m=None, ramp_share=0.0)
    core = RingCore(plain, batch_size=30)
    core.reset(np.arange(30), np.arange(30))
    assert core.world.speeds_mps.min() > 3.0
