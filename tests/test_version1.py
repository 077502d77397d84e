"""Version 1 (SPEC section 11): the advised vehicle carries out its driver's command with
the humans' car-following, so advising a high speed buys nothing."""

import numpy as np
import pytest

from carp_bench.behaviour.idm import idm_next_speed
from carp_bench.behaviour.safety import MIN_DESIRED_SPEED_MPS, advised_next_speed
from carp_bench.experiments.version1 import buy_the_score
from carp_bench.leaderboard.protocol import get_protocol
from carp_bench.scenarios import get_scenario

V0, V1 = get_scenario("carp/Ring-v0"), get_scenario("carp/Ring-v1")


def test_version_1_differs_from_version_0_in_the_advised_vehicles_rule_only():
    assert V1.advised_following == "idm" and V0.advised_following == "track"
    same = V1.replace(id=V0.id, advised_following="track", description=V0.description)
    assert same.simulation_dict() == V0.simulation_dict()
    assert get_scenario("carp/Ring22-v1").advised_following == "idm"
    # v0's hash does not see the new field (its published results stay valid)
    assert "advised_following" not in V0.simulation_dict()
    assert V1.simulation_dict()["advised_following"] == "idm"


def test_a_command_at_the_humans_desired_speed_is_a_humans_step():
    rng = np.random.default_rng(0)
    v = rng.uniform(0, 15, 500)
    lead = rng.uniform(0, 15, 500)
    gap = rng.uniform(8, 60, 500)  # far enough that neither limit binds
    noise = rng.normal(0, 0.2, 500)
    human = idm_next_speed(v, lead, gap, V1.idm, V1.step_s, noise)
    advised = advised_next_speed(np.full(500, V1.idm.desired_speed_mps), v, lead, gap, V1, noise)
    limited = human < v - V1.ego_max_decel_mps2 * V1.step_s
    assert not limited.all()
    np.testing.assert_array_equal(advised[~limited], human[~limited])


def test_the_version_1_rule_brakes_within_its_limit_and_never_closes_the_gap():
    rng = np.random.default_rng(1)
    v = rng.uniform(0, 30, 2000)
    lead = rng.uniform(0, 30, 2000)
    gap = rng.uniform(0.11, 40, 2000)
    command = rng.uniform(0, 35, 2000)
    nxt = advised_next_speed(command, v, lead, gap, V1, rng.normal(0, 0.2, 2000))
    assert (nxt >= 0).all()
    assert (nxt * V1.step_s <= gap - 0.1 + 1e-12).all()  # the hard bound: the gap stays open
    # braking beyond b only where the hard bound demands it
    hard = (gap - 0.1) / V1.step_s
    over = nxt < v - V1.ego_max_decel_mps2 * V1.step_s - 1e-12
    assert np.allclose(nxt[over], np.maximum(hard[over], 0))
    # a command of 0 is a desired speed of MIN_DESIRED_SPEED_MPS: from rest it creeps, no faster
    crept = advised_next_speed(np.zeros(1), np.zeros(1), np.zeros(1), np.full(1, 50.0), V1)
    assert 0 < crept[0] <= MIN_DESIRED_SPEED_MPS


def test_version_0_keeps_its_rule():
    # the version-0 rule tracks the command within the ego's limits, noise or not
    v, lead, gap = np.array([10.0]), np.array([10.0]), np.array([40.0])
    a = advised_next_speed(np.array([35.0]), v, lead, gap, V0, 5.0)
    assert a[0] == pytest.approx(10.0 + V0.ego_max_accel_mps2 * V0.step_s)


def test_version_1_has_its_own_board_protocol_and_hash():
    p0, p1 = get_protocol("carp/Ring-v0"), get_protocol("carp/Ring-v1")
    assert p1.scenario.id == "carp/Ring-v1" and p1.hash != p0.hash
    assert [e.seed for e in p1.episodes] != [e.seed for e in p0.episodes]


def test_advising_the_maximum_buys_nothing_on_version_1_and_does_on_version_0():
    # paired over the same development episodes; the acceptance figure of issue 26 uses
    # 60 (`carp-bench reproduce version1 --episodes 60`)
    r1 = buy_the_score("carp/Ring-v1", (35.0, 30.0), 50, 30)
    for speed in (35.0, 30.0):
        assert abs(r1["advice"][speed]["diff"]) <= 0.05
        assert abs(r1["advice"][speed]["headway_s"] - r1["humans_headway_s"]) <= 0.1
    r0 = buy_the_score("carp/Ring-v0", (35.0,), 50, 30)
    assert r0["advice"][35.0]["ci"][0] > 0  # v0: the tailgating gain SPEC section 11 removes
    assert r0["advice"][35.0]["headway_s"] < r0["humans_headway_s"] - 0.5
