"""PettingZoo and Gymnasium API conformance over a sweep of arguments."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from pettingzoo.test import api_test, parallel_api_test

import carp_bench
from carp_bench.envs.gym_env import RingAdvisorEnv, RingAdvisorVectorEnv
from carp_bench.envs.parallel import CarpRingParallelEnv
from carp_bench.scenarios import get_scenario

#: Ring-v0 with a 20-step warm-up (and its full horizon): the API tests below reset, some
#: several times, and the 900-step warm-up is not what they check
RING = get_scenario("carp/Ring-v0").replace(warmup_steps=20)

SWEEP = [
    dict(hold_steps=h, num_advised=k, reward=r)
    for h in (50, 70, 100) for k in (1, 4) for r in ("pc", "rp")
]


@pytest.mark.parametrize("kwargs", SWEEP, ids=lambda kw: "-".join(map(str, kw.values())))
def test_parallel_api(kwargs):
    # two holds and the first step of a third: the advisors act three times, the drivers
    # every step (300 cycles checked 3 to 6 holds of the same conformance)
    parallel_api_test(carp_bench.parallel_env(RING, **kwargs),
                      num_cycles=2 * kwargs["hold_steps"] + 1)


@pytest.mark.parametrize("kwargs", [dict(hold_steps=50, num_advised=1, reward="pc"),
                                    dict(hold_steps=70, num_advised=4, reward="rp"),
                                    dict(hold_steps=100, num_advised=2, reward="rp",
                                         observe_traits=True, placement="platoon")])
def test_aec_api(kwargs):
    api_test(carp_bench.env(RING, **kwargs), num_cycles=150)


def test_agents_spaces_and_advice_due():
    env = carp_bench.parallel_env(RING, num_advised=4, hold_steps=70)
    assert env.possible_agents == [f"advisor_{j}" for j in range(4)] + [f"driver_{j}" for j in range(4)]
    assert env.action_space("advisor_0") == gym.spaces.Discrete(36)
    assert env.action_space("driver_3").shape == (1,) and env.action_space("driver_3").high[0] == 35
    assert env.observation_space("driver_0").shape == (5,)
    obs, infos = env.reset(seed=0)
    # advised vehicles spread evenly: 0, 10, 20, 30 of 40
    assert env.core.ego_idx[0].tolist() == [0, 10, 20, 30]
    due = [infos["advisor_0"]["advice_due"]]
    for t in range(141):
        actions = {d: env.simulated_driver(d)(obs[d]) for d in env.driver_agents}
        actions.update({a: 8 for a in env.advisors})
        obs, _, _, _, infos = env.step(actions)
        due.append(infos["advisor_0"]["advice_due"])
    assert [t for t, d in enumerate(due) if d] == [0, 70, 140]
    # the driver sees the advice in force (8 m/s) one step after it was given
    assert obs["driver_2"][3] == pytest.approx(8 / 35) and obs["driver_2"][4] == 1.0


def test_advisor_may_skip_action_between_holds():
    env = carp_bench.parallel_env(RING, hold_steps=50)
    obs, _ = env.reset(seed=1)
    drive = lambda o: {"driver_0": env.simulated_driver("driver_0")(o["driver_0"])}
    obs, *_ = env.step({"advisor_0": 10, **drive(obs)})
    obs, *_ = env.step(drive(obs))  # not due: fine without the advisor
    with pytest.raises(ValueError, match="actions lack \\['driver_0'\\]"):
        env.step({"advisor_0": 3})


@pytest.mark.needs("train")
def test_gymnasium_check_env_and_sb3_check_env(headless_human):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    for kwargs in (dict(), dict(hold_steps=70, reward="rp"), dict(observe_traits=True),
                   dict(advice_levels=None)):
        gym_check_env(gym.make("carp/Ring-v0", scenario=RING, **kwargs).unwrapped)
    sb3_check_env(gym.make("carp/Ring-v0", scenario=RING, hold_steps=100), warn=True)


@pytest.mark.slow  # a fresh interpreter (whole suite, CI)
def test_make_without_prior_import():
    code = ("import gymnasium as gym; e = gym.make('carp_bench:carp/Ring-v0', hold_steps=70); "
            "o, _ = e.reset(seed=0); print(e.observation_space.shape, e.unwrapped.hold_steps)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "(3,) 70"


def test_gym_episode_shape_and_metrics():
    env = gym.make("carp/Ring-v0", scenario=RING, hold_steps=70)  # the full horizon
    obs, info = env.reset(seed=0)
    assert obs.shape == (3,) and obs.dtype == np.float32
    steps, done = 0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(8)
        steps += 1
        done = terminated or truncated
    assert steps == 43  # 42 holds of 70 steps and one of 60
    assert truncated and not terminated
    assert info["metrics"]["steps"] == 3000
    assert {"cf", "mu", "sigma", "system_mean_speed_mps"} <= set(info["metrics"])
    assert set(info["reward_terms"]) == {"ego_speed", "speed_term", "headway_term", "action_term"}


def test_make_vec_uses_the_batched_world():
    vec = gym.make_vec("carp/Ring-v0", num_envs=3, hold_steps=50)
    assert isinstance(vec.unwrapped, RingAdvisorVectorEnv)
    assert vec.unwrapped.core.world.batch_size == 3


def test_vector_env_matches_single_env_episode_for_episode(short_ring):
    seeds, ring = [5, 6, 7], short_ring(horizon=1000)  # episodes of 10 holds
    vec = RingAdvisorVectorEnv(num_envs=3, scenario=ring, hold_steps=100, reward="rp")
    obs_v, _ = vec.reset(seed=seeds)
    actions = np.random.default_rng(0).integers(0, 36, size=(10, 3))
    rewards_v = []
    for a in actions:
        obs_v, r, term, trunc, info_v = vec.step(a)
        rewards_v.append(r)
    assert trunc.all()
    for i, s in enumerate(seeds):
        env = RingAdvisorEnv(scenario=ring, hold_steps=100, reward="rp")
        env.reset(seed=s)
        rewards = [env.step(int(a[i]))[1] for a in actions]
        np.testing.assert_array_equal(rewards, np.array(rewards_v)[:, i])
    # NEXT_STEP autoreset: the following step resets and returns reward 0
    obs, r, term, trunc, _ = vec.step(np.zeros(3, dtype=int))
    assert (r == 0).all() and not trunc.any()
    assert (vec.core.t == 0).all()


def test_pettingzoo_with_simulated_driver_reproduces_gymnasium():
    # an episode of 20 holds: the equality hold for hold is the point, not Ring-v0's length
    ring = RING.replace(horizon_steps=1000)
    par = CarpRingParallelEnv(ring, hold_steps=50, reward="rp")
    gen = RingAdvisorEnv(scenario=ring, hold_steps=50, reward="rp")
    obs, _ = par.reset(seed=11)
    gen.reset(seed=11)
    advice = np.random.default_rng(1).integers(0, 36, size=20)
    par_rewards = []
    for h in range(20):
        total = 0.0
        for s in range(50):
            actions = {"driver_0": par.simulated_driver("driver_0")(obs["driver_0"])}
            if s == 0:
                actions["advisor_0"] = int(advice[h])
            obs, rew, term, trunc, infos = par.step(actions)
            total += rew["advisor_0"]
        par_rewards.append(total / 50)
    gym_rewards = [gen.step(int(a))[1] for a in advice]
    np.testing.assert_allclose(par_rewards, gym_rewards, rtol=1e-12)
    assert infos["advisor_0"]["metrics"]["cf"] == pytest.approx(gen.unwrapped._info(0, None, None)["metrics"]["cf"])
