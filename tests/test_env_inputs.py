"""The envs' inputs beyond their actions: boolean options, ``reset``'s seed and options,
advisors' actions between holds, ``num_envs``, steps that cannot run, unknown agents.
Bad input gets a clear error naming the parameter and the allowed values."""

import re

import gymnasium as gym
import numpy as np
import pytest

import carp_bench
from carp_bench.envs.gym_env import RingAdvisorEnv, RingAdvisorVectorEnv
from carp_bench.scenarios import get_scenario

#: a short ring: the checks do not depend on the episode's length
SHORT = get_scenario("carp/Ring-v1").replace(warmup_steps=10, horizon_steps=100)
HOLD = 10

MAKERS = {
    "gym": lambda **kw: gym.make("carp/Ring-v1", scenario=SHORT, hold_steps=HOLD, **kw),
    "vector": lambda **kw: RingAdvisorVectorEnv(num_envs=2, scenario=SHORT, hold_steps=HOLD,
                                                **kw),
    "parallel": lambda **kw: carp_bench.parallel_env(SHORT, hold_steps=HOLD, num_advised=2,
                                                     **kw),
    "advisors": lambda **kw: carp_bench.advisors_parallel_env(SHORT, hold_steps=HOLD,
                                                              num_advised=2, **kw),
}
#: each view's boolean constructor options
BOOLEANS = {"gym": ("observe_traits", "observe_history", "record"),
            "vector": ("observe_traits", "observe_history", "record"),
            "parallel": ("observe_traits", "observe_history", "record"),
            "advisors": ("observe_traits", "observe_history", "observe_previous_advice")}


def _advisor_obs_shape(env) -> tuple:
    if hasattr(env, "possible_agents"):
        return env.observation_space("advisor_0").shape
    return getattr(env, "single_observation_space", env.observation_space).shape


# ------------------------------------------------------------------ boolean options
@pytest.mark.parametrize("view, option", [(v, o) for v, opts in BOOLEANS.items() for o in opts])
@pytest.mark.parametrize("bad", ["False", "no", 0, 1, None, np.float64(1.0)])
def test_a_boolean_option_takes_only_a_bool(view, option, bad):
    # bool("False") is True: a string (or a number) was read by its truth value
    with pytest.raises(ValueError, match=re.escape(f"{option}={bad!r} is invalid; allowed: "
                                                   "True or False")):
        MAKERS[view](**{option: bad})


@pytest.mark.parametrize("view", MAKERS)
def test_a_boolean_option_takes_a_bool_or_a_numpy_bool_and_no_string(view):
    with pytest.raises(ValueError, match=re.escape("observe_traits='False' is invalid")):
        MAKERS[view](observe_traits="False")  # was a (5,) observation: bool("False")
    assert _advisor_obs_shape(MAKERS[view](observe_traits=np.True_)) == (5,)
    assert _advisor_obs_shape(MAKERS[view](observe_traits=np.False_)) == (3,)
    assert _advisor_obs_shape(MAKERS[view](observe_traits=False)) == (3,)


def test_the_gymnasium_id_refuses_a_string_for_a_boolean():
    with pytest.raises(ValueError, match=re.escape(
            "observe_traits='False' is invalid; allowed: True or False")):
        gym.make("carp/Ring-v1", observe_traits="False")
    with pytest.raises(ValueError, match="observe_history='no' is invalid"):
        gym.make("carp/Ring-v1", observe_history="no")
    with pytest.raises(ValueError, match="observe_traits='False' is invalid"):
        carp_bench.parallel_env(observe_traits="False")


# ------------------------------------------------------------------ advisors between holds
@pytest.fixture
def par():
    env = carp_bench.parallel_env(SHORT, hold_steps=HOLD, num_advised=2)
    env.reset(seed=0)
    return env


def _drivers(env, value=10.0):
    return {d: np.array([value], np.float32) for d in env.driver_agents}


@pytest.mark.parametrize("bad, shown", [(99, "99"), (float("nan"), "nan"), (-1, "-1"),
                                        (2.5, "2.5"), ("fast", "'fast'")])
def test_an_advisors_action_between_holds_is_checked_though_not_read(par, bad, shown):
    _, _, _, _, infos = par.step({**_drivers(par), "advisor_0": 4, "advisor_1": 4})
    assert not infos["advisor_0"]["advice_due"]
    with pytest.raises(ValueError, match=re.escape(
            f"actions['advisor_0']={shown} is invalid; allowed: an int in {{0, ..., 35}}")):
        par.step({**_drivers(par), "advisor_0": bad})
    # a valid one between holds is taken and not read; omitted is fine too
    par.step({**_drivers(par), "advisor_0": 30, "advisor_1": 0})
    par.step(_drivers(par))
    assert par.core.advice[0].tolist() == [4.0, 4.0]
    with pytest.raises(ValueError, match=re.escape(  # (drivers' were checked already)
            "actions['driver_1']=99.0 is invalid; allowed: a speed in [0, 35.0] m/s")):
        par.step({**_drivers(par), "driver_1": np.array([99.0], np.float32)})


# ------------------------------------------------------------------ reset's options
def _reset(env, **kw):
    return env.reset(seed=0, **kw)


GYM_KEYS = {"gym": "['driver_traits', 'record_warmup']",
            "vector": "['driver_traits', 'ring_traits']",
            "parallel": "['driver_traits', 'record_warmup']",
            "advisors": "['driver_traits']"}


@pytest.mark.parametrize("view", MAKERS)
@pytest.mark.parametrize("bad", ["bad", 3, ["driver_traits"]])
def test_reset_options_must_be_none_or_a_dict(view, bad):
    env = MAKERS[view]()
    with pytest.raises(ValueError, match=re.escape(
            f"options={bad!r} is invalid; allowed: None or a dict with keys among "
            f"{GYM_KEYS[view]}")):
        _reset(env, options=bad)


@pytest.mark.parametrize("view", ["gym", "vector"])
def test_an_unknown_reset_option_is_refused_by_the_gymnasium_views(view):
    env = MAKERS[view]()
    with pytest.raises(ValueError, match=re.escape(
            f"options has unknown keys ['traits']; allowed keys: {GYM_KEYS[view]}")):
        _reset(env, options={"traits": {"reaction_time_s": 3.0}})


@pytest.mark.parametrize("view", ["parallel", "advisors"])
def test_an_unknown_reset_option_is_not_ignored_silently_by_the_pettingzoo_views(view):
    # PettingZoo's own API tests reset with {"options": 1}: a warning, not an error
    env = MAKERS[view]()
    with pytest.warns(UserWarning, match=re.escape(
            f"options has unknown keys ['traits']; allowed keys: {GYM_KEYS[view]} (the "
            "unknown ones are ignored)")):
        _reset(env, options={"traits": {"reaction_time_s": 3.0}})


@pytest.mark.parametrize("view", MAKERS)
@pytest.mark.parametrize("bad", [3, "fast", {"reaction_s": 3.0}, [3.0, 2.5]])
def test_the_driver_traits_option_names_what_it_allows(view, bad):
    env = MAKERS[view]()
    with pytest.raises(ValueError, match=re.escape(
            f"driver_traits={bad!r} is invalid; allowed: None, a DriverTraits (or a dict of "
            "its fields ['reaction_time_s', 'offset_mps', 'instruction_noise_std_mps'])")):
        _reset(env, options={"driver_traits": bad})
    with pytest.raises(ValueError, match=re.escape(f"driver_traits={bad!r} is invalid")):
        MAKERS[view](driver_traits=bad)  # the constructor's argument: the same check
    traits = {"reaction_time_s": 4.0, "offset_mps": -2.5}  # a valid one still fixes them
    _reset(env, options={"driver_traits": traits})
    core = env.unwrapped.core
    assert [t.reaction_time_s for t in core.traits[0]] == [4.0] * core.num_advised
    assert [t.offset_mps for t in core.traits[0]] == [-2.5] * core.num_advised


@pytest.mark.parametrize("view", ["gym", "parallel"])
@pytest.mark.parametrize("bad", ["yes", 1, None])
def test_the_record_warmup_option_takes_only_a_bool(view, bad):
    env = MAKERS[view]()
    with pytest.raises(ValueError, match=re.escape(f"record_warmup={bad!r} is invalid; "
                                                   "allowed: True or False")):
        _reset(env, options={"record_warmup": bad})
    _, info = _reset(env, options={"record_warmup": np.True_})
    info = info if view == "gym" else info["advisor_0"]
    assert info["warmup"]["speeds_mps"].shape == (SHORT.warmup_steps + 1, SHORT.num_vehicles)


@pytest.mark.parametrize("bad", [3, "fast", {"reaction_time_s": 3.0}])
def test_the_ring_traits_option_names_what_it_allows(bad):
    vec = MAKERS["vector"]()
    with pytest.raises(ValueError, match=re.escape(
            f"ring_traits={bad!r} is invalid; allowed: None or a sequence of one entry per "
            "reset ring (2)")):
        _reset(vec, options={"ring_traits": bad})
    vec.reset(seed=0, options={"ring_traits": [None, {"reaction_time_s": 6.0}]})
    assert vec.core.traits[1][0].reaction_time_s == 6.0


# ------------------------------------------------------------------ seeds
SEED_RANGE = "allowed: None or an int in [0, 2**63 - 1]"
BAD_SEEDS = [2**63, 2**64, -1, True, np.True_, 1.0, "3", np.float64(2.0)]


@pytest.mark.parametrize("view", MAKERS)
@pytest.mark.parametrize("bad", BAD_SEEDS)
def test_a_seed_outside_its_range_names_the_range(view, bad):
    env = MAKERS[view]()
    with pytest.raises(ValueError, match=re.escape(f"seed={bad!r} is invalid; ")):
        env.reset(seed=bad)
    if view != "vector":
        with pytest.raises(ValueError, match=re.escape(f"seed={bad!r} is invalid; {SEED_RANGE}")):
            env.reset(seed=bad)


@pytest.mark.parametrize("view", ["gym", "parallel", "advisors"])
def test_the_largest_seed_and_a_numpy_seed_are_taken(view):
    env = MAKERS[view]()
    env.reset(seed=2**63 - 1)
    assert env.unwrapped.core.seeds.tolist() == [2**63 - 1]
    with pytest.raises(ValueError, match=re.escape(f"seed={2**63} is invalid; {SEED_RANGE}")):
        env.reset(seed=2**63)  # was an OverflowError inside the core
    first, _ = env.reset(seed=5)
    again, _ = env.reset(seed=np.int64(5))  # the same episode as the int
    if view != "gym":
        first, again = first["advisor_0"], again["advisor_0"]
    np.testing.assert_array_equal(first, again)


def test_the_vector_envs_seeds_stay_in_range():
    vec = MAKERS["vector"]()  # two envs: seed s gives s and s + 1
    vec.reset(seed=2**63 - 2)
    assert vec.core.seeds.tolist() == [2**63 - 2, 2**63 - 1]
    with pytest.raises(ValueError, match=re.escape(
            "seed=9223372036854775807 is invalid; allowed: None or an int in "
            "[0, 2**63 - 2]")):
        vec.reset(seed=2**63 - 1)
    with pytest.raises(ValueError, match=re.escape("seed[1]=1.5 is invalid; " + SEED_RANGE)):
        vec.reset(seed=[1, 1.5])  # was taken as 1
    with pytest.raises(ValueError, match=re.escape("seed[0]=None is invalid")):
        vec.reset(seed=[None, 1])
    with pytest.raises(ValueError, match=re.escape("seed='12' is invalid; allowed: None, an int")):
        vec.reset(seed="12")
    vec.reset(seed=[3, np.int64(4)])
    assert vec.core.seeds.tolist() == [3, 4]


# ------------------------------------------------------------------ num_envs
def test_make_vec_names_num_envs():
    with pytest.raises(ValueError, match=r"^num_envs=0 is invalid; allowed: an int >= 1$"):
        gym.make_vec("carp/Ring-v1", num_envs=0)


# ------------------------------------------------------------------ steps that cannot run
def _step(view, env):
    if view in ("parallel", "advisors"):
        return env.step({})
    return env.step(np.array([1, 1]) if view == "vector" else 1)


@pytest.mark.parametrize("view", MAKERS)
def test_a_step_before_reset_says_to_reset_first(view):
    env = MAKERS[view]()
    env = getattr(env, "unwrapped", env)  # (gym.make's wrapper says so itself)
    with pytest.raises(RuntimeError, match=re.escape(
            "step() called before reset(); call reset() first")):
        _step(view, env)


@pytest.mark.parametrize("view", MAKERS)
def test_a_step_after_close_says_the_env_is_closed(view):
    env = MAKERS[view]()
    env.reset(seed=0)
    env.close()
    with pytest.raises(RuntimeError, match=re.escape(
            "step() called after close(): the env is closed; make a new one")):
        _step(view, env)
    with pytest.raises(RuntimeError, match=re.escape(
            "reset() called after close(): the env is closed; make a new one")):
        env.reset(seed=0)
    env.close()  # closing again is fine


def test_a_step_after_the_episode_ended_still_says_so():
    env = carp_bench.parallel_env(SHORT, hold_steps=HOLD, max_cycles=1)
    with pytest.raises(RuntimeError, match=re.escape("before reset(); call reset() first")):
        env.step({})
    env.reset(seed=0)
    env.step({"advisor_0": 3, "driver_0": np.array([5.0], np.float32)})
    with pytest.raises(RuntimeError, match=re.escape(
            "step() called after the episode ended; call reset()")):
        env.step({})
    one = RingAdvisorEnv(scenario=SHORT, hold_steps=SHORT.horizon_steps)
    one.reset(seed=0)
    one.step(3)
    with pytest.raises(RuntimeError, match=re.escape("after the episode ended; call reset()")):
        one.step(3)


# ------------------------------------------------------------------ unknown agents
@pytest.mark.parametrize("space", ["observation_space", "action_space"])
def test_the_advisors_view_refuses_an_unknown_agent_as_the_parallel_view_does(space):
    advisors, parallel = MAKERS["advisors"](), MAKERS["parallel"]()
    with pytest.raises(ValueError, match=re.escape(
            "agent='zzz' is unknown; allowed: ['advisor_0', 'advisor_1']")):
        getattr(advisors, space)("zzz")
    with pytest.raises(ValueError, match=re.escape(
            "agent='zzz' is unknown; allowed: ['advisor_0', 'advisor_1', 'driver_0', "
            "'driver_1']")):
        getattr(parallel, space)("zzz")
    assert getattr(advisors, space)("advisor_1") == getattr(parallel, space)("advisor_1")
