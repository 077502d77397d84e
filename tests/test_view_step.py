"""The views' step path: what is built once per reset (the traits' info dict
and columns) and what each step hands out (a new observation, new info dicts)."""

import numpy as np
import pytest

from carp_bench.envs.gym_env import RingAdvisorEnv, RingAdvisorVectorEnv
from carp_bench.scenarios import get_scenario

SHORT = get_scenario("carp/Ring-v0").replace(id="test/ViewStep-v0", warmup_steps=60,
                                             horizon_steps=250)
BACKENDS = ["numpy", "numba"]


@pytest.mark.parametrize("backend", BACKENDS)
def test_single_env_step_hands_out_new_objects(backend):
    env = RingAdvisorEnv(SHORT, hold_steps=50, backend=backend)
    obs0, info0 = env.reset(seed=4)
    traits = env.core.traits[0][0].as_dict()
    assert info0["traits"] == traits
    info0["traits"]["offset_mps"] = 99.0  # the caller's to change
    kept_obs = obs0.copy()
    done, steps = False, 0
    while not done:
        obs, reward, term, trunc, info = env.step(steps % 20)
        steps += 1
        done = term or trunc
        assert info["traits"] == traits and info["traits"] is not info0["traits"]
        assert info["seed"] == 4 and info["hold_steps"] == 50
        assert info["horizon_step"] == min(50 * steps, SHORT.horizon_steps)
        assert set(info["reward_terms"]) == {"ego_speed", "speed_term", "headway_term",
                                             "action_term"}
        assert all(type(v) is float for v in info["reward_terms"].values())
        assert type(reward) is float and info["advice_mps"] == float(steps - 1)
        assert obs.dtype == np.float32 and obs.shape == (3,)
        np.testing.assert_array_equal(obs0, kept_obs)  # earlier observations stay
        obs0, kept_obs = obs, obs.copy()
    assert steps == 5 and trunc and "metrics" in info
    env.reset(seed=5)  # new traits, a new dict
    assert env.step(8)[4]["traits"] == env.core.traits[0][0].as_dict()


@pytest.mark.parametrize("backend", BACKENDS)
def test_single_env_bad_actions_still_raise(backend):
    env = RingAdvisorEnv(SHORT, hold_steps=50, backend=backend)
    env.reset(seed=0)
    for bad in (36, -1, np.nan, 1.5, [1, 2]):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    box = RingAdvisorEnv(SHORT, hold_steps=50, backend=backend, advice_levels=None)
    box.reset(seed=0)
    for bad in (np.array([np.nan]), np.array([36.0]), np.array([-0.5]), np.zeros(2)):
        with pytest.raises(ValueError, match="action"):
            box.step(bad)
    assert box.step(np.array([8.0]))[4]["advice_mps"] == 8.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_vector_env_step_infos_follow_resets(backend):
    env = RingAdvisorVectorEnv(3, SHORT, hold_steps=50, backend=backend)
    env.reset(seed=7)
    seen = set()
    for h in range(14):  # three episodes: autoresets bring new traits
        actions = np.array([h % 30, 5, 9])
        obs, reward, term, trunc, infos = env.step(actions)
        core = env.core
        expected = [t[0].as_dict() for t in core.traits]
        for key in ("reaction_time_s", "offset_mps", "instruction_noise_std_mps"):
            assert infos["traits"][key].tolist() == [e[key] for e in expected]
        assert infos["seed"].tolist() == core.seeds.tolist()
        seen.add(tuple(infos["seed"].tolist()))
        infos["traits"]["offset_mps"][:] = 99.0  # the caller's arrays, not the cache's
    assert len(seen) >= 3
    with pytest.raises(ValueError, match="actions"):
        env.step(np.array([36, 0, 0]))
    with pytest.raises(ValueError, match="advice_mps"):
        env.advise(np.array([np.nan, 40.0, 1.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.array([1, 2]))


@pytest.mark.parametrize("backend", BACKENDS)
def test_vector_env_fast_step_infos_equal_the_batched_per_env_infos(backend):
    # the usual step builds its infos from the arrays at once; they must be exactly what
    # batching every env's info the generic way gives (keys, values, dtypes, masks)
    env = RingAdvisorVectorEnv(3, SHORT, hold_steps=50, backend=backend)
    env.reset(seed=3)
    advice = np.array([4.0, 9.0, 12.0])
    terms = env.core.run_hold(advice[:, None])
    fast = env._step_infos(terms, advice)
    slow = env._batch_infos([env._info(b, terms, float(advice[b])) for b in range(3)])

    def flat(d, prefix=""):
        for key, value in d.items():
            if isinstance(value, dict):
                yield from flat(value, prefix + key + ".")
            else:
                yield prefix + key, value

    fast, slow = dict(flat(fast)), dict(flat(slow))
    assert fast.keys() == slow.keys()
    for key in slow:
        assert fast[key].dtype == slow[key].dtype, key
        assert fast[key].tolist() == slow[key].tolist(), key
    fast["_seed"][0] = False  # one mask written: the others keep their values
    assert fast["_traits"].all() and fast["reward_terms._ego_speed"].all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_pettingzoo_step_infos_follow_resets_and_hand_out_new_dicts(backend):
    # the view keeps the traits' dicts per episode and the next step's advice_due between
    # steps; what it hands out must still be new each step and follow every reset
    from carp_bench.envs.parallel import CarpRingParallelEnv

    env = CarpRingParallelEnv(SHORT, hold_steps=50, num_advised=2, backend=backend)
    obs, infos = env.reset(seed=1)
    drivers = {d: env.simulated_driver(d) for d in env.driver_agents}
    assert list(obs) == env.possible_agents  # advisors, then drivers
    seen = []
    for episode_seed in (1, 2):
        expected = [t.as_dict() for t in env.core.traits[0]]
        seen.append(expected)
        for step in range(120):
            assert infos["advisor_1"]["advice_due"] == (step % 50 == 0)
            actions = {d: drivers[d](obs[d]) for d in env.driver_agents}
            actions.update({a: 7 for a in env.advisors} if step % 50 == 0 else {})
            previous = infos
            obs, rewards, _, _, infos = env.step(actions)
            for j in range(2):
                for agent in (f"advisor_{j}", f"driver_{j}"):
                    assert infos[agent]["traits"] == expected[j]
                    assert infos[agent]["horizon_step"] == step + 1
                    assert infos[agent]["reward_terms"]["ego_speed"] == rewards[agent]
                assert infos[f"advisor_{j}"]["traits"] is not previous[f"advisor_{j}"]["traits"]
                np.testing.assert_array_equal(obs[f"advisor_{j}"], obs[f"driver_{j}"][:3])
            infos["advisor_0"]["traits"]["offset_mps"] = 99.0  # the caller's to change
        obs, infos = env.reset(seed=episode_seed + 10)  # mid-hold: the next step is due again
        assert infos["advisor_0"]["advice_due"] and infos["advisor_0"]["horizon_step"] == 0
    assert seen[0] != seen[1]  # the second episode's traits differ: the cache followed
