"""IDM and the safety rule against values computed by hand."""

import numpy as np
import pytest

from carp_bench.behaviour.idm import idm_acceleration, idm_next_speed
from carp_bench.behaviour.safety import advised_next_speed, safe_speed
from carp_bench.scenarios import IDMParams, get_scenario

P = IDMParams()  # v0=30, T=1, a=1, b=1.5, delta=4, s0=2


def test_idm_closing_in():
    # s* = 2 + 10*1 + 10*2/(2*sqrt(1.5)) = 20.1649658...; a = 1 - (1/3)^4 - (s*/20)^2
    assert idm_acceleration(10.0, 8.0, 20.0, P) == pytest.approx(-0.028910294235648, abs=1e-12)


def test_idm_leader_pulling_away_uses_s0_only():
    # v T + v dv/(2 sqrt(ab)) < 0, so s* = s0 = 2; a = 1 - (5/30)^4 - (2/8)^2
    assert idm_acceleration(5.0, 10.0, 8.0, P) == pytest.approx(0.9367283950617284, abs=1e-12)


def test_idm_free_road_limits():
    assert idm_acceleration(0.0, 0.0, 1e9, P) == pytest.approx(1.0)
    assert idm_acceleration(30.0, 30.0, 1e9, P) == pytest.approx(0.0, abs=1e-6)


def test_idm_is_elementwise():
    v = np.array([10.0, 5.0])
    a = idm_acceleration(v, np.array([8.0, 10.0]), np.array([20.0, 8.0]), P)
    np.testing.assert_allclose(a, [-0.028910294235648, 0.9367283950617284], atol=1e-12)


def test_next_speed_semi_implicit_euler_and_floor():
    # v' = v + a dt with the noise added to a; never negative.
    assert idm_next_speed(5.0, 10.0, 8.0, P, 0.1, 0.5) == pytest.approx(5.0 + 0.1 * (0.9367283950617284 + 0.5))
    assert idm_next_speed(0.1, 0.0, 0.5, P, 0.1) == 0.0


def test_safe_speed_krauss_and_hard_bound():
    sc = get_scenario("carp/Ring-v0")  # b = 4.5, tau = 0.5, margin = 1, dt = 0.1
    # Krauss: -2.25 + sqrt(2.25^2 + 9^2 + 2*4.5*(11-1)) = -2.25 + sqrt(176.0625)
    assert safe_speed(9.0, 11.0, sc) == pytest.approx(-2.25 + 176.0625 ** 0.5)
    # Inside s0 the Krauss speed is v_lead - ... and the hard bound (gap-0.1)/dt caps it:
    assert safe_speed(30.0, 0.5, sc) == pytest.approx((0.5 - 0.1) / 0.1)
    assert safe_speed(0.0, 0.05, sc) == 0.0


def test_advised_vehicle_tracks_command_within_limits():
    sc = get_scenario("carp/Ring-v0")  # accel 2.6, decel 4.5 m/s^2
    far = 1e4
    assert advised_next_speed(20.0, 10.0, 30.0, far, sc) == pytest.approx(10.26)
    assert advised_next_speed(0.0, 10.0, 30.0, far, sc) == pytest.approx(9.55)
    assert advised_next_speed(10.1, 10.0, 30.0, far, sc) == pytest.approx(10.1)
    # Safety overrides the deceleration limit: 0.3 m behind a stopped car it stops at once;
    # behind a 3 m/s leader it may go -2.25 + sqrt(2.25^2 + 3^2) = 1.5 (no room left).
    assert advised_next_speed(35.0, 10.0, 0.0, 0.3, sc) == 0.0
    assert advised_next_speed(35.0, 10.0, 3.0, 0.3, sc) == pytest.approx(1.5)


def test_safety_rule_never_constrains_an_idm_human():
    """A driver who drives as a human moves exactly as one: over whole episodes of the
    stop-and-go ring, no human's IDM speed ever exceeds the safety rule's bounds."""
    import numpy as np

    from carp_bench.envs.core import RingCore

    sc = get_scenario("carp/Ring-v0")
    core = RingCore(batch_size=8)
    core.reset(np.arange(8), np.arange(8))
    w = core.world
    active = np.ones(8, dtype=bool)
    for _ in range(sc.horizon_steps):
        v, lead, gaps = w.speeds_mps.copy(), w.leader_speeds_mps.copy(), w.gaps_m.copy()
        core._advance(active, ego_commands=None)  # everyone an IDM human
        v_next = w.speeds_mps
        assert (v_next <= safe_speed(lead, gaps, sc) + 1e-12).all()
        assert (v_next >= v - sc.ego_max_decel_mps2 * sc.step_s - 1e-12).all()
        assert (v_next <= v + sc.ego_max_accel_mps2 * sc.step_s + 1e-12).all()
