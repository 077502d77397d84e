"""The fused hold (``backend="numba"``) against the numpy reference, over whole episodes."""

import numpy as np
import pytest

from carp_bench.envs.core import RingCore

pytest.importorskip("numba")


def _episode(backend, B, k, hold, reward, skip_first):
    core = RingCore("carp/Ring-v0", batch_size=B, num_advised=k, hold_steps=hold,
                    reward=reward, backend=backend)
    core.reset(np.arange(B), np.arange(B) + 10)
    holds = []
    h = 0
    while not core.done.all():
        advice = np.full((B, k), 6.0 + h % 5)
        if skip_first and h == 0:
            advice[:] = np.nan  # no advice: drivers drive as humans
        rings = np.ones(B, dtype=bool)
        if h % 7 == 3:
            rings[0] = False  # a ring sits a hold out, so the rings drift out of step
        holds.append(core.run_hold(advice, rings))
        h += 1
    return core, holds


@pytest.mark.parametrize("B,k,hold,reward,skip_first", [
    (3, 1, 50, "pc", False), (2, 2, 70, "rp", True)])
def test_fused_hold_matches_numpy_over_an_episode(B, k, hold, reward, skip_first):
    ref, ref_holds = _episode("numpy", B, k, hold, reward, skip_first)
    fast, fast_holds = _episode("numba", B, k, hold, reward, skip_first)
    assert fast.world.fused_hold and not ref.world.fused_hold
    assert (ref.t == fast.t).all() and (ref.done == fast.done).all()
    np.testing.assert_allclose(fast.ego_speed_log, ref.ego_speed_log, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.world.speeds_mps, ref.world.speeds_mps, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.world.positions_m, ref.world.positions_m, rtol=0, atol=1e-9)
    for a, b in zip(ref_holds, fast_holds):
        for name in a:
            np.testing.assert_allclose(b[name], a[name], rtol=1e-9, atol=1e-9)
    for ring in range(B):
        for m_ref, m_fast in zip(ref.episode_metrics(ring), fast.episode_metrics(ring)):
            for key, value in m_ref.items():
                if isinstance(value, float):
                    assert m_fast[key] == pytest.approx(value, rel=1e-9, abs=1e-12, nan_ok=True)
                else:
                    assert m_fast[key] == value


def test_numba_backend_through_gymnasium():
    import gymnasium as gym

    results = {}
    for backend in ("numpy", "numba"):
        env = gym.make("carp/Ring-v0", backend=backend, hold_steps=100)
        env.reset(seed=3)
        done, rewards = False, []
        while not done:
            _, r, term, trunc, info = env.step(9)
            rewards.append(r)
            done = term or trunc
        results[backend] = (rewards, info["metrics"])
        env.close()
    np.testing.assert_allclose(results["numba"][0], results["numpy"][0], rtol=1e-9)
    assert results["numba"][1]["cf"] == pytest.approx(results["numpy"][1]["cf"], rel=1e-9)
