"""The numpy backend: geometry, batching, collisions."""

import numpy as np
import pytest

from carp_bench.scenarios import get_scenario
from carp_bench.world import NumpyRingWorld, make_world, ring_gaps


def test_gaps_wrap_round_the_ring():
    x = np.array([[0.0, 10.0, 630.0]])
    gaps = ring_gaps(x, 641.0, 5.0)
    np.testing.assert_allclose(gaps, [[5.0, 615.0, 6.0]])


def test_step_is_semi_implicit_euler_and_wraps():
    sc = get_scenario("carp/Ring-v0")
    w = NumpyRingWorld(sc, batch_size=2)
    x = np.arange(40) * 16.0
    w.reset([0, 1], np.stack([x, x]), np.zeros((2, 40)))
    v_next = np.full((2, 40), 10.0)
    v_next[1] = 0.0
    w.step(v_next)
    np.testing.assert_allclose(w.positions_m[0], np.mod(x + 1.0, 641.0))
    np.testing.assert_allclose(w.positions_m[1], x)  # the rings are independent
    np.testing.assert_allclose(w.speeds_mps[0], 10.0)
    w.step(np.full((2, 40), 5.0), active=np.array([False, True]))
    np.testing.assert_allclose(w.positions_m[0], np.mod(x + 1.0, 641.0))
    np.testing.assert_allclose(w.positions_m[1], x + 0.5)


def test_collision_detected_per_ring():
    sc = get_scenario("carp/Ring-v0")
    w = NumpyRingWorld(sc, batch_size=2)
    x = np.arange(40) * 16.0
    bad = x.copy()
    bad[3] = bad[2] + 4.0  # overlaps its follower's 5 m body
    w.reset([0, 1], np.stack([x, bad]), np.zeros((2, 40)))
    assert w.collisions().tolist() == [False, True]


def test_unknown_backend_is_a_clear_error():
    with pytest.raises(ValueError, match="backend='bogus' is unknown; allowed"):
        make_world("bogus", get_scenario("carp/Ring-v0"))
