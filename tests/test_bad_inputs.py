"""Bad input gets a clear error naming the parameter and the allowed values."""

import re
import sys

import gymnasium as gym
import numpy as np
import pytest

import carp_bench
from carp_bench.envs.gym_env import RingAdvisorVectorEnv
from carp_bench.envs.seeding import episode_seeds


@pytest.fixture
def par():
    env = carp_bench.parallel_env(num_advised=2)
    env.reset(seed=0)
    return env


def _drivers(value=5.0):
    return {"driver_0": np.array([value], np.float32), "driver_1": np.array([value], np.float32)}


@pytest.mark.parametrize("action, match", [
    (np.nan, "advisor_0.*invalid; allowed: an int in"),
    (36, "advisor_0'\\]=36 is invalid; allowed: an int in \\{0, ..., 35\\}"),
    (-1, "invalid; allowed: an int in"),
    (2.5, "invalid; allowed: an int in"),
    (np.array([1, 2]), "shape \\(2,\\)"),
    ("fast", "invalid"),
])
def test_bad_advisor_actions(par, action, match):
    with pytest.raises(ValueError, match=match):
        par.step({"advisor_0": action, "advisor_1": 3, **_drivers()})


@pytest.mark.parametrize("value, match", [
    (np.nan, "driver_0.*invalid; allowed: a speed in \\[0, 35.0\\]"),
    (35.5, "35.5 is invalid; allowed: a speed in"),
    (-0.1, "invalid; allowed: a speed in"),
])
def test_bad_driver_actions(par, value, match):
    actions = {"advisor_0": 3, "advisor_1": 3, **_drivers()}
    actions["driver_0"] = np.array([value])
    with pytest.raises(ValueError, match=match):
        par.step(actions)


def test_wrong_shape_driver_action_and_unknown_agent(par):
    with pytest.raises(ValueError, match="shape \\(2,\\); allowed: \\(\\) or \\(1,\\)"):
        par.step({"advisor_0": 3, "advisor_1": 3, **_drivers(), "driver_1": np.ones(2)})
    with pytest.raises(ValueError, match="unknown agents \\['advisor_7'\\]"):
        par.step({"advisor_7": 3, **_drivers()})
    with pytest.raises(ValueError, match="advice is due"):
        par.step(_drivers())


def test_bad_gym_actions():
    env = gym.make("carp/Ring-v0")
    env.reset(seed=0)
    for bad in (np.nan, 99, np.zeros((2, 2))):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    cont = gym.make("carp/Ring-v0", advice_levels=None)
    cont.reset(seed=0)
    with pytest.raises(ValueError, match="allowed: a speed in \\[0, 35.0\\] m/s"):
        cont.step(np.array([40.0], np.float32))
    with pytest.raises(ValueError, match="allowed: a speed in"):
        cont.step(np.array([np.nan], np.float32))


def test_bad_vector_actions():
    vec = RingAdvisorVectorEnv(num_envs=2)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="actions has shape \\(3,\\); allowed: \\(2,\\)"):
        vec.step(np.array([1, 2, 3]))
    with pytest.raises(ValueError, match="advice_mps=-1.0 is invalid"):
        vec.advise(np.array([-1.0, 5.0]))


@pytest.mark.parametrize("kwargs, match", [
    (dict(scenario="carp/Nope-v0"), "scenario='carp/Nope-v0' is unknown; registered scenarios: \\["),
    (dict(hold_steps=0), "hold_steps=0 is invalid; allowed: an int in \\[1, 3000\\]"),
    (dict(hold_steps=50.0), "hold_steps=50.0 is invalid"),
    (dict(hold_steps=3001), "hold_steps=3001 is invalid"),
    (dict(reward="speed"), "reward='speed' is invalid; allowed: \\['pc', 'rp', 'system'\\]"),
    (dict(num_advised=0), "num_advised=0 is invalid; allowed: an int in \\[1, 40\\]"),
    (dict(num_advised=41), "num_advised=41 is invalid"),
    (dict(placement="clustered"), "placement='clustered' is invalid; allowed: \\['even'"),
    (dict(advice_levels=1), "advice_levels=1 is invalid"),
    (dict(backend="carla"), "backend='carla' is unknown"),
])
def test_bad_config_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        carp_bench.parallel_env(**kwargs)


def test_bad_gym_config_and_seed():
    with pytest.raises(ValueError, match="hold_steps=-5 is invalid"):
        gym.make("carp/Ring-v0", hold_steps=-5)
    with pytest.raises(ValueError, match="scenario='x/Ring-v9' is unknown"):
        gym.make("carp/Ring-v0", scenario="x/Ring-v9")
    env = gym.make("carp/Ring-v0")
    with pytest.raises((ValueError, gym.error.Error), match="(?i)seed must be"):
        env.reset(seed=-1)


def test_bad_scenario_definition():
    from carp_bench.scenarios import Scenario

    with pytest.raises(ValueError, match="ring_length_m=-1 is invalid"):
        Scenario(id="test/Bad-v0", ring_length_m=-1)
    with pytest.raises(ValueError, match="id='nonsense' is invalid"):
        Scenario(id="nonsense")
    with pytest.raises(ValueError, match="num_vehicles=100 is invalid"):
        Scenario(id="test/Crowded-v0", num_vehicles=100)


@pytest.mark.needs("human", modules=("pygame",))
def test_render_mode_human_needs_pygame_on_a_backend_without_a_gui(monkeypatch):
    from carp_bench.extras import MissingExtraError, install_hint

    assert gym.make("carp/Ring-v0", render_mode="human").unwrapped.render_mode == "human"
    monkeypatch.setitem(sys.modules, "pygame", None)  # as on an install without it
    with pytest.raises(MissingExtraError, match=re.escape(
            "render_mode='human' on backend='numba' (a pygame window) needs pygame (the "
            f"'human' extra), which is not installed: {install_hint('human')}")):
        gym.make("carp/Ring-v0", render_mode="human")
    with pytest.raises(ValueError, match="render_mode='ansi' is invalid for backend='numba'; "
                                         "allowed: \\[None, 'rgb_array', 'human'\\]"):
        carp_bench.parallel_env(render_mode="ansi")


def test_penetration_and_num_advised_are_exclusive():
    with pytest.raises(ValueError, match="give num_advised or penetration, not both"):
        carp_bench.parallel_env(num_advised=2, penetration=0.1)
    with pytest.raises(ValueError, match="penetration=1.5 is invalid; allowed: a fraction in \\(0, 1\\]"):
        carp_bench.advisors_parallel_env(penetration=1.5)


def _shared_advisor_vec_env(**kwargs):
    from carp_bench.envs.supersuit_compat import shared_advisor_vec_env  # (SuperSuit, SB3)

    return shared_advisor_vec_env(**kwargs)


@pytest.mark.parametrize("make", [
    lambda bad: RingAdvisorVectorEnv(num_envs=bad),  # the world's batch_size
    lambda bad: episode_seeds(0, bad),
    pytest.param(lambda bad: _shared_advisor_vec_env(num_copies=bad),
                 marks=pytest.mark.needs("train"), id="shared_advisor_vec_env"),
])
@pytest.mark.parametrize("bad", [0, True, 2.0, None])
def test_counts_share_one_check(make, bad):
    # bools, floats, None and numbers below 1 are refused by the one shared check, which
    # names the parameter and the allowed values
    with pytest.raises(ValueError, match=r"=.* is invalid; allowed: an int >= 1$"):
        make(bad)


def test_a_count_that_may_be_none_says_what_none_means():
    from carp_bench.validation import positive_int

    assert positive_int(None, "n", none_means="for all") is None
    assert positive_int(np.int64(3), "n") == 3 and type(positive_int(np.int64(3), "n")) is int
    with pytest.raises(ValueError, match=r"^n=0 is invalid; allowed: an int >= 1, or None for all$"):
        positive_int(0, "n", none_means="for all")


def test_the_gymnasium_view_refuses_a_penetration_task_and_advises_one_vehicle_when_asked():
    """The Gymnasium view advises one vehicle: a road whose task advises several is
    refused (it was made with one advised vehicle, silently another task), naming the
    view that advises them all; ``num_advised=1`` asks for one advised vehicle there."""
    with pytest.raises(ValueError, match=re.escape(
            "carp/Highway-v1 is a task of 18 advised vehicles (its num_advised), and the "
            "Gymnasium view advises one: use carp_bench.advisors_parallel_env(scenario="
            "'carp/Highway-v1')")):
        gym.make("carp/Highway-v1")
    with pytest.raises(ValueError, match="^carp/Merge-v1 is a task of 6 advised vehicles"):
        gym.make_vec("carp/Merge-v1", num_envs=2)
    env = gym.make("carp/RingTwoLane-v1", num_advised=1).unwrapped
    assert env.core.num_advised == 1 and env.scenario.num_advised == 18
    assert gym.make("carp/Ring-v1").unwrapped.core.num_advised == 1  # its own is one
    for bad in (0, 2, True, 1.0, "1"):
        with pytest.raises(ValueError, match=re.escape(
                f"num_advised={bad!r} is invalid for the Gymnasium view; allowed: None")):
            gym.make("carp/Ring-v1", num_advised=bad)


def test_flags_and_seeds_outside_the_views_are_checked_not_read_by_truth_value(tmp_path):
    """The string "false" is true: the trainer's vector env, the SB3 export, a protocol
    file and the SuperSuit wrapper's seed took ``bool(...)`` / ``int(...)`` of what they
    were given (``prefetch="no"`` prefetched, a seed of 1.5 ran seed 1)."""
    from dataclasses import replace

    from carp_bench.leaderboard.export import export_sb3
    from carp_bench.leaderboard.protocol import get_protocol, protocol_from_dict

    protocol = get_protocol("carp/Ring-v0")
    with pytest.raises(ValueError, match=r"observe_history='false' is invalid; allowed: True "
                                         r"or False"):
        protocol_from_dict({**protocol.to_dict(), "observe_history": "false"})
    with pytest.raises(ValueError, match="observe_history=1 is invalid"):
        replace(protocol, observe_history=1)
    model = tmp_path / "ppo.zip"
    model.write_bytes(b"not read: the flag is checked first")
    with pytest.raises(ValueError, match=r"observe_traits='false' is invalid; allowed: True"):
        export_sb3(model, tmp_path / "sub", name="x", authors=["T"], contact="t@example.org",
                   observe_traits="false")
    assert not (tmp_path / "sub").exists()


@pytest.mark.needs("train")
def test_the_trainers_vector_envs_check_their_counts_flags_and_seeds():
    from carp_bench.envs.supersuit_compat import shared_advisor_vec_env
    from carp_bench.training.vec_env import RingVecEnv

    for kwargs, match in (({"num_envs": 2.5}, r"num_envs=2\.5 is invalid; allowed: an int >= 1"),
                          ({"num_envs": 0}, r"num_envs=0 is invalid"),
                          ({"num_advised": "2"}, r"num_advised='2' is invalid"),
                          ({"prefetch": "no"}, r"prefetch='no' is invalid; allowed: True")):
        with pytest.raises(ValueError, match=match):
            RingVecEnv(**{"num_envs": 2, **kwargs})
    vec = shared_advisor_vec_env(1, scenario="carp/Ring-v0")
    try:
        with pytest.raises(ValueError, match=r"seed=1\.5 is invalid; allowed: None or an int"):
            vec.seed(1.5)
        with pytest.raises(ValueError, match=r"seed=-1 is invalid"):
            vec.reset(seed=-1)
    finally:
        vec.close()
