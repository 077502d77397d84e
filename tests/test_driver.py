"""The simulated driver: traits, reaction time, offset, safety rule."""

import numpy as np
import pytest

import carp_bench
from carp_bench.behaviour.driver import DriverTraits, SimulatedDriver, TraitDistribution
from carp_bench.behaviour.idm import idm_next_speed
from carp_bench.envs.core import RingCore
from carp_bench.scenarios import get_scenario

SC = get_scenario("carp/Ring-v0")


def _obs(speed=8.0, leader=8.0, gap=10.0, advice=None):
    active = advice is not None
    return np.array([[speed / 35, leader / 35, gap / 654, (advice or 0.0) / 35, float(active)]])


def test_reaction_time_delays_the_advice_exactly():
    d = SimulatedDriver(SC, 1)
    d.assign([0], [DriverTraits(reaction_time_s=3.0, offset_mps=2.5, instruction_noise_std_mps=0.0)],
             [np.random.default_rng(0)])
    commands = [float(d.act(_obs(advice=10.0 if t >= 5 else None))[0]) for t in range(60)]
    o = _obs()[0]
    # No advice yet seen 3 s ago: it drives as a human (IDM with the humans' noise).
    human = float(idm_next_speed(o[0] * 35, o[1] * 35, o[2] * 654, SC.idm, 0.1))
    for t in range(35):
        assert commands[t] == pytest.approx(human, abs=1.0), t
    # Advice first seen at step 5 reaches the command 30 steps (3 s) later: 10 + 2.5.
    assert commands[34] != pytest.approx(12.5)
    assert commands[35:] == pytest.approx([12.5] * 25)


def test_command_is_clipped_to_vmax():
    d = SimulatedDriver(SC, 1)
    d.assign([0], [DriverTraits(reaction_time_s=2.0, offset_mps=7.5)], [np.random.default_rng(1)])
    out = [d.act(_obs(advice=35.0))[0] for _ in range(40)]
    assert max(out) <= 35.0 and out[-1] > 30.0


def test_trait_outside_spec_set_is_an_error_unless_custom():
    with pytest.raises(ValueError, match=r"reaction_time_s=2.5 is invalid; allowed: \[2.0, 3.0"):
        RingCore(driver_traits=DriverTraits(reaction_time_s=2.5))
    with pytest.raises(ValueError, match="offset_mps=1.0 is invalid"):
        carp_bench.parallel_env(driver_traits=DriverTraits(offset_mps=1.0))
    custom = TraitDistribution(reaction_times_s=(2.5,), offsets_mps=(1.0,))
    core = RingCore(driver_traits=DriverTraits(reaction_time_s=2.5, offset_mps=1.0),
                    trait_distribution=custom)
    core.reset([0], [0])
    assert core.traits[0][0].offset_mps == 1.0
    with pytest.raises(ValueError, match="multiple of the step"):
        RingCore(driver_traits=DriverTraits(reaction_time_s=2.55),
                 trait_distribution=TraitDistribution(reaction_times_s=(2.55,))).reset([0], [0])


def test_traits_sampled_uniformly_from_the_spec_sets():
    # traits are drawn at reset from their own stream, before the warm-up: a 1-step one
    core = RingCore(SC.replace(warmup_steps=1), batch_size=350)
    core.reset(np.arange(350), np.arange(350))
    offsets = [t[0].offset_mps for t in core.traits]
    reactions = [t[0].reaction_time_s for t in core.traits]
    assert set(offsets) == {-7.5, -5.0, -2.5, 0.0, 2.5, 5.0, 7.5}
    assert set(reactions) == {2.0, 3.0, 4.0, 5.0, 6.0}
    counts = np.unique(offsets, return_counts=True)[1]
    assert counts.min() > 25  # 50 expected each


def _ego_speeds(core):
    return core.ego_speed_log[: core.t[0], 0, 0]


@pytest.mark.slow  # whole episodes
@pytest.mark.parametrize("road", ["carp/Ring-v0", "carp/Ring-v1"])
def test_offset_shifts_the_mean_speed(run_core, road):
    means, tops = {}, {}
    for m in (-5.0, 0.0):
        core = run_core(seed=3, advice=8.0, driver_traits=DriverTraits(offset_mps=m),
                        scenario=road)
        means[m], tops[m] = _ego_speeds(core).mean(), _ego_speeds(core).max()
    # Advice 8 m/s: the -5 m/s driver commands about 3 m/s (instruction noise 1 m/s).
    assert means[-5.0] < means[0.0] - 3.0
    if road == "carp/Ring-v0":  # tracked: it drives about the command
        assert means[-5.0] == pytest.approx(3.0, abs=0.5)
    else:  # version 1: the command is an IDM desired speed, approached from below
        assert 1.5 < means[-5.0] < 3.0 and tops[-5.0] < 3.0 + 1.0


def test_reaction_time_delays_the_response(run_core):
    # Advice 0 from the first hold: both drivers drive as humans for 2 s (same noise),
    # then the 2 s driver brakes while the 6 s driver is still a human.
    for seed in range(20):
        fast = run_core(seed=seed, advice=0.0, steps=60, driver_traits=DriverTraits(reaction_time_s=2.0))
        slow = run_core(seed=seed, advice=0.0, steps=60, driver_traits=DriverTraits(reaction_time_s=6.0))
        vf, vs = _ego_speeds(fast), _ego_speeds(slow)
        if vs[40] > 2.0:
            break
    else:
        pytest.fail("no seed with a moving ego found")
    np.testing.assert_array_equal(vf[:20], vs[:20])
    assert vf[45] < vs[45] - 1.0
    assert vf[59] == pytest.approx(0.0, abs=0.5)


@pytest.mark.slow  # whole episodes
@pytest.mark.parametrize("num_advised", [1, 4])
def test_adversarial_driver_never_collides(num_advised):
    env = carp_bench.parallel_env(num_advised=num_advised, hold_steps=50)
    for seed in range(2):
        obs, infos = env.reset(seed=seed)
        min_gap = np.inf
        while env.agents:
            actions = {a: np.array([35.0], np.float32) for a in env.driver_agents}
            actions.update({a: 35 for a in env.advisors})
            obs, rew, term, trunc, infos = env.step(actions)
            min_gap = min(min_gap, env.core.world.gaps_m.min())
        assert not any(term.values())
        assert infos["advisor_0"]["metrics"]["collided"] is False
        assert min_gap > 0.0
        # Flat out, the advised vehicles do tailgate: the rule is what keeps them apart.
        assert min_gap < 3.0
