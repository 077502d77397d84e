"""RingVecEnv's prefetch (the next episodes made ahead on a standby core) changes no
number: the same observations, rewards, dones and infos, episode after episode."""

import numpy as np
import pytest
from needs import module_needs

module_needs("train")  # RingVecEnv is SB3's VecEnv

from carp_bench.envs.core import RingCore  # noqa: E402
from carp_bench.scenarios import get_scenario  # noqa: E402
from carp_bench.training.vec_env import RingVecEnv  # noqa: E402

SHORT = get_scenario("carp/Ring-v0").replace(id="test/Prefetch-v0", warmup_steps=120,
                                             horizon_steps=200)


def _run(prefetch: bool, B: int = 3, holds: int = 13, restore_at: int | None = None):
    env = RingVecEnv(B, SHORT, hold_steps=50, seed=5, backend="numba", prefetch=prefetch)
    assert env.prefetch is prefetch
    out = [env.reset()]
    state, cores = None, {id(env.core)}
    for h in range(holds):
        cores.add(id(env.core))
        if h == restore_at:
            out.append(env.restore_episodes(state))
        env.step_async(np.array([(h * 7 + b) % 36 for b in range(B)]))
        obs, reward, done, infos = env.step_wait()
        if done.all():
            state = env.episode_state()  # at an episode boundary
        out.append((obs, reward, done, [{k: v for k, v in i.items() if k != "episode"}
                                        for i in infos]))
    assert len(cores) == (2 if prefetch else 1)  # the standby took over at the boundaries
    env.close()
    return out


def _same(a, b):
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


@pytest.mark.parametrize("B", [3, 4])
def test_prefetched_episodes_are_the_same_to_the_bit(B):
    assert _same(_run(True, B), _run(False, B))


def test_prefetch_survives_a_restore_and_a_partial_reset():
    assert _same(_run(True, restore_at=10), _run(False, restore_at=10))
    env = RingVecEnv(3, SHORT, hold_steps=50, seed=1, backend="numba", prefetch=True)
    ref = RingVecEnv(3, SHORT, hold_steps=50, seed=1, backend="numba", prefetch=False)
    for e in (env, ref):
        e.reset()
        e._reset_rings(np.array([1]))  # one ring starts anew: its next seed is used
    for h in range(9):  # past two boundaries: the stale prefetch is not taken
        outs = []
        for e in (env, ref):
            e.step_async(np.full(3, h % 36))
            outs.append(e.step_wait()[:3])
        assert _same(*outs)
    assert env.core.seeds.tolist() == ref.core.seeds.tolist()
    env.close(), ref.close()


def test_prefetch_default_and_noise_width():
    on = RingVecEnv(2, SHORT, backend="numba")
    assert on.prefetch is (__import__("os").cpu_count() > 1)
    if on.prefetch:
        assert on.core.noise_steps == SHORT.warmup_steps + SHORT.horizon_steps
    on.close()
    assert not RingVecEnv(2, SHORT, backend="numpy").prefetch
    with pytest.raises(ValueError, match="noise_steps=0 is invalid; allowed: an int >= 1"):
        RingCore(SHORT, noise_steps=0)


def _forked_steps(env, queue):
    env.step_async(np.full(3, 4))
    env.step_wait()
    for _ in range(4):  # across the boundary: the parent's job is not waited for
        env.step_async(np.full(3, 4))
        obs = env.step_wait()[0]
    queue.put(obs)


def test_a_forked_copy_does_not_wait_for_its_parents_job():
    from forked import run_forked

    env = RingVecEnv(3, SHORT, hold_steps=50, seed=2, backend="numba", prefetch=True)
    ref = RingVecEnv(3, SHORT, hold_steps=50, seed=2, backend="numba", prefetch=False)
    env.reset(), ref.reset()
    obs, exitcode = run_forked(_forked_steps, env)
    assert exitcode == 0
    for _ in range(5):
        ref.step_async(np.full(3, 4))
        expected = ref.step_wait()[0]
    assert np.array_equal(obs, expected)
    env.close(), ref.close()
