"""The fused hold (``backend="numba"``) against the numpy reference, over whole episodes."""

import numpy as np
import pytest

from carp_bench.envs.core import RingCore
from carp_bench.scenarios import get_scenario


def _episode(backend, B, k, hold, reward, skip_first, scenario="carp/Ring-v0"):
    core = RingCore(scenario, batch_size=B, num_advised=k, hold_steps=hold,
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


def test_fused_hold_matches_numpy_with_another_idm_exponent():
    # the kernel's humans loop has a second version for an exponent other than 4 (a power,
    # where 4 takes two multiplications): the same numbers as numpy there too
    from dataclasses import replace

    ring = get_scenario("carp/Ring-v0")
    sc = ring.replace(id="test/Exponent-v0", idm=replace(ring.idm, exponent=3.5),
                      warmup_steps=200, horizon_steps=600)
    ref, _ = _episode("numpy", 2, 1, 50, "pc", True, sc)
    fast, _ = _episode("numba", 2, 1, 50, "pc", True, sc)
    assert (ref.world.speeds_mps == fast.world.speeds_mps).all()
    assert (ref.world.positions_m == fast.world.positions_m).all()
    assert (ref.ego_speed_log == fast.ego_speed_log).all()
    # and the exponent is used: the same seeds with exponent 4 end elsewhere
    four, _ = _episode("numba", 2, 1, 50, "pc", True, sc.replace(idm=ring.idm))
    assert not np.allclose(four.world.speeds_mps, fast.world.speeds_mps)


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


# --------------------------------------------------------------------------- threads
def _threaded_episode(threads, B, k, hold, reward, scenario="carp/Ring-v0"):
    """One episode with the hold's rings split over ``threads`` (every hold, however
    short: the test lowers MIN_THREADED_WORK), as _episode runs it, plus the warm-up."""
    core = RingCore(scenario, batch_size=B, num_advised=k, hold_steps=hold,
                    reward=reward, backend="numba", threads=threads)
    core.reset(np.arange(B), np.arange(B) + 10)
    warm = (core.world.positions_m.copy(), core.world.speeds_mps.copy())
    holds, h = [], 0
    while not core.done.all():
        advice = np.full((B, k), 6.0 + h % 5)
        if h == 0:
            advice[:] = np.nan
        rings = np.ones(B, dtype=bool)
        if h % 7 == 3:
            rings[0] = False  # the rings drift out of step: ranges of unequal work
        if h % 5 == 1:
            rings[-1] = False
        holds.append(core.run_hold(advice, rings))
        h += 1
    return core, warm, holds


@pytest.mark.parametrize("B,k,hold,reward,scenario", [
    (5, 1, 50, "rp", "carp/Ring-v0"), (3, 2, 70, "pc", "carp/Ring-v0"),
    (3, 9, 50, "system", "carp/Highway-v1"),  # lanes, MOBIL: each thread its own scratch
    (3, 2, 50, "rp", "carp/Merge-v1")])  # the merge lane and its ramp
def test_threaded_hold_equals_one_thread_to_the_bit(monkeypatch, B, k, hold, reward, scenario):
    from carp_bench.envs import kernel
    monkeypatch.setattr(kernel, "MIN_THREADED_WORK", 1)
    used = []
    pool = kernel._pool
    monkeypatch.setattr(kernel, "_pool", lambda n: used.append(n) or pool(n))
    one, warm1, holds1 = _threaded_episode(1, B, k, hold, reward, scenario)
    assert not used
    for threads in (2, 3):
        many, warm, holds = _threaded_episode(threads, B, k, hold, reward, scenario)
        assert used and max(used) == threads - 1
        used.clear()
        for a, b in zip(warm1, warm):
            assert np.array_equal(a, b)
        assert np.array_equal(one.world.positions_m, many.world.positions_m)
        assert np.array_equal(one.world.speeds_mps, many.world.speeds_mps)
        assert np.array_equal(one.world.lanes, many.world.lanes)
        assert np.array_equal(one.world.kernel_arrays()["lane_changes"],
                              many.world.kernel_arrays()["lane_changes"])
        assert np.array_equal(one.ego_speed_log, many.ego_speed_log)
        assert (one.t == many.t).all() and (one.done == many.done).all()
        assert len(holds1) == len(holds)
        for a, b in zip(holds1, holds):
            assert a.keys() == b.keys()
            for name in a:
                assert np.array_equal(a[name], b[name]), name
        for ring in range(B):
            assert one.episode_metrics(ring) == many.episode_metrics(ring)


def test_ring_ranges_cover_the_batch_with_equal_work(monkeypatch):
    from carp_bench.envs import kernel
    monkeypatch.setattr(kernel, "MIN_THREADED_WORK", 10)
    assert kernel.ring_ranges(np.full(8, 50), 1, 1) == [(0, 8)]
    assert kernel.ring_ranges(np.full(8, 50), 2, 1) == [(0, 4), (4, 8)]
    assert kernel.ring_ranges(np.full(7, 50), 2, 1) in ([(0, 3), (3, 7)], [(0, 4), (4, 7)])
    assert kernel.ring_ranges(np.array([50, 0, 50, 50, 50]), 2, 1) == [(0, 3), (3, 5)]
    assert kernel.ring_ranges(np.array([0, 0, 0, 50]), 2, 1) == [(0, 4)]  # one ring has work
    assert kernel.ring_ranges(np.full(4, 4), 2, 1) == [(0, 4)]  # too little work to split
    assert kernel.ring_ranges(np.full(4, 4), 2, vehicles=5) == [(0, 2), (2, 4)]  # the work
    for steps in (np.arange(13) % 4 * 10, np.full(3, 900), np.array([900, 1, 1, 1])):
        ranges = kernel.ring_ranges(steps, 3, 1)
        assert ranges[0][0] == 0 and ranges[-1][1] == len(steps)
        assert all(a < b for a, b in ranges)
        assert all(r[1] == s[0] for r, s in zip(ranges, ranges[1:]))


def test_the_work_that_splits_a_hold_is_counted_in_vehicle_steps():
    """A hold of 8 rings of 50 steps stays on one thread on carp/Ring-v0 (40 vehicles) and
    splits on carp/Highway-v1 (180: a penetration task's training batch)."""
    from carp_bench.envs import kernel
    from carp_bench.scenarios import get_scenario

    steps = np.full(8, 50)
    ring, highway = (get_scenario(s).num_vehicles for s in ("carp/Ring-v0", "carp/Highway-v1"))
    assert kernel.ring_ranges(steps, 2, ring) == [(0, 8)]
    assert kernel.ring_ranges(steps, 2, highway) == [(0, 4), (4, 8)]
    assert kernel.ring_ranges(steps[:1], 2, highway) == [(0, 1)]  # one ring: one thread


def test_thread_count_from_the_argument_or_the_environment(monkeypatch):
    import os
    from carp_bench.envs import kernel
    monkeypatch.delenv(kernel.THREADS_ENV, raising=False)
    assert kernel.default_threads() == min(2, os.cpu_count())
    assert RingCore(batch_size=2, backend="numba").threads == min(2, os.cpu_count())
    monkeypatch.setenv(kernel.THREADS_ENV, "3")
    assert RingCore(batch_size=2, backend="numba").threads == 3
    assert RingCore(batch_size=2, backend="numba", threads=1).threads == 1
    for bad in ("0", "two", "1.5"):
        monkeypatch.setenv(kernel.THREADS_ENV, bad)
        with pytest.raises(ValueError, match="CARP_BENCH_THREADS.*allowed: an int >= 1"):
            RingCore(batch_size=2, backend="numba")
    for bad in (0, -1, 1.5, True, "x"):
        with pytest.raises(ValueError, match="threads=.*allowed: an int >= 1"):
            RingCore(batch_size=2, backend="numba", threads=bad)


def _forked_reset(queue):
    core = RingCore("carp/Ring-v0", batch_size=4, backend="numba", threads=2)
    core.reset(np.arange(4), np.arange(4))
    queue.put(core.world.positions_m.copy())


def test_a_forked_child_makes_its_own_threads():
    """A child forked after the parent's pool started (e.g. a worker pool) gets threads of
    its own, not the parent's copy, which has none and would wait forever."""
    from forked import run_forked

    core = RingCore("carp/Ring-v0", batch_size=4, backend="numba", threads=2)
    core.reset(np.arange(4), np.arange(4))  # 3,600 warm-up steps: split in two
    from carp_bench.envs import kernel
    assert "hold" in kernel._POOLS
    positions, exitcode = run_forked(_forked_reset)
    assert exitcode == 0
    assert np.array_equal(positions, core.world.positions_m)


# --------------------------------------------------------------------------- noise width
_SHORT = get_scenario("carp/Ring-v0").replace(id="test/NoiseWidth-v0", warmup_steps=120, horizon_steps=200)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_noise_width_changes_no_number(backend):
    def episode(width):
        core = RingCore(_SHORT, batch_size=2, num_advised=2, hold_steps=30, reward="rp",
                        backend=backend, noise_steps=width)
        core.reset([0, 1], [3, 4])
        terms = []
        while not core.done.all():
            rings = np.array([True, len(terms) % 3 != 1])  # ring 1 falls out of step
            terms.append(core.run_hold(np.full((2, 2), 7.0 + len(terms) % 4), rings))
        return core, terms

    ref, ref_terms = episode(256)
    for width in (1, 37, _SHORT.warmup_steps + _SHORT.horizon_steps):
        core, terms = episode(width)
        assert np.array_equal(core.world.positions_m, ref.world.positions_m)
        assert np.array_equal(core.ego_speed_log, ref.ego_speed_log)
        assert len(terms) == len(ref_terms)
        for a, b in zip(terms, ref_terms):
            assert all(np.array_equal(a[n], b[n]) for n in a)
        assert [core.episode_metrics(b) for b in (0, 1)] == \
            [ref.episode_metrics(b) for b in (0, 1)]


def test_pettingzoo_steps_on_numba_match_numpy():
    # RingCore.step of every ring on a fused world is one compiled call with the given
    # commands: the PettingZoo view's episode is the same as on numpy (trajectories and
    # observations to the bit, rewards and metrics to rounding)
    import carp_bench

    sc = get_scenario("carp/Ring-v0").replace(id="test/PZKernel-v0", warmup_steps=100,
                                               horizon_steps=400)
    runs = {}
    for backend in ("numpy", "numba"):
        env = carp_bench.parallel_env(sc, hold_steps=50, num_advised=2, backend=backend,
                                      reward="rp")
        obs, infos = env.reset(seed=4)
        drivers = {d: env.simulated_driver(d) for d in env.driver_agents}
        rewards, speeds, h = [], [], 0
        while env.agents:
            actions = {d: drivers[d](obs[d]) for d in env.driver_agents}
            if infos["advisor_0"]["advice_due"]:
                actions.update({a: (7 + 3 * h + j) % 20 for j, a in enumerate(env.advisors)})
                h += 1
            obs, r, _, _, infos = env.step(actions)
            rewards.append([r[a] for a in env.possible_agents])
            speeds.append(env.core.world.speeds_mps.copy())
        runs[backend] = (np.array(rewards), np.array(speeds), obs, infos)
    (r0, v0, o0, i0), (r1, v1, o1, i1) = runs["numpy"], runs["numba"]
    assert len(r0) == len(r1) == 400 and (v0 == v1).all()
    assert all((o0[a] == o1[a]).all() for a in o0)
    np.testing.assert_allclose(r1, r0, rtol=1e-12, atol=1e-12)
    assert not np.allclose(r0[:, 0], r0[0, 0])  # the rewards move (the check has teeth)
    for agent in ("advisor_0", "advisor_1"):
        m0, m1 = i0[agent]["metrics"], i1[agent]["metrics"]
        assert m1["cf"] == pytest.approx(m0["cf"], rel=1e-9)
        assert m1["mu"] == pytest.approx(m0["mu"], rel=1e-9)


def test_a_fused_step_takes_the_commands_the_numpy_step_takes():
    # (1, 1) broadcasts to every ring, as in the numpy step; a shape that does not
    # broadcast is refused (the kernel would read past the array)
    cores = {}
    for backend in ("numpy", "numba"):
        core = cores[backend] = RingCore("carp/Ring-v0", batch_size=2, backend=backend)
        core.reset([0, 1], [0, 1])
        core.set_advice(np.full((2, 1), 8.0), np.ones(2, dtype=bool))
        for _ in range(5):
            core.step(np.full((1, 1), 8.0))
    assert (cores["numpy"].world.speeds_mps == cores["numba"].world.speeds_mps).all()
    with pytest.raises(ValueError, match=r"commands has shape \(3, 1\); allowed: \(2, 1\)"):
        cores["numba"].step(np.full((3, 1), 8.0))


def _one_ring(threads: int, scenario: str = "carp/Highway-v0") -> RingCore:
    # blocks of 16 steps: a hold of 50 steps asks for three or four of them
    return RingCore(scenario, hold_steps=50, threads=threads, noise_steps=16)


def _holds(core: RingCore, n: int, seed: int | None = None) -> list[np.ndarray]:
    """Reset (when given a seed), then ``n`` holds at 8 m/s: the speeds and positions
    after each."""
    if seed is not None:
        core.reset([0], [seed])
    out = []
    for _ in range(n):
        core.run_hold(np.full((1, core.num_advised), 8.0))
        out.append(np.concatenate([core.world.speeds_mps[0], core.world.positions_m[0]]))
    return out


class _LatePool:
    """A thread pool whose tasks start 5 ms late: a block drawn ahead is still being drawn
    when a hold returns (and the test copies or forks the core)."""

    def __init__(self, pool) -> None:
        self.pool = pool

    def submit(self, fn, *args, **kwargs):
        import time

        def late():
            time.sleep(0.005)
            return fn(*args, **kwargs)

        return self.pool.submit(late)


def test_one_rings_noise_drawn_ahead_is_the_noise_drawn_on_demand(monkeypatch):
    """A compiled ring with a second thread draws its next block of noise in the
    background (kernel.NoiseAhead); with one thread it draws each block when the kernel
    asks. Same speeds and positions after every hold, across a reset mid-episode (the
    block drawn ahead from the old episode's generator is not used), in a pickled copy
    and in a forked child, each continuing from where the original was, with the draw
    ahead still running when the copy and the fork are made."""
    import pickle

    from carp_bench.envs import kernel
    pools = kernel.thread_pool
    monkeypatch.setattr(kernel, "thread_pool", lambda name, n: _LatePool(pools(name, n))
                        if name == "noise" else pools(name, n))
    ahead, plain = _one_ring(2), _one_ring(1)
    assert ahead._ahead is not None and plain._ahead is None
    reference = _holds(plain, 6, seed=3) + _holds(plain, 6, seed=4)
    got = _holds(ahead, 6, seed=3) + _holds(ahead, 6, seed=4)
    assert [g.tolist() for g in got] == [r.tolist() for r in reference]
    # from the middle of an episode, each made while a draw ahead runs: a fork, a copy,
    # and the original go on the same way
    again = _holds(plain, 3, seed=5) + _holds(plain, 4)
    rest = [a.tolist() for a in again[3:]]
    assert _holds(ahead, 3, seed=5)[-1].tolist() == again[2].tolist()
    assert [g.tolist() for g in _forked_holds(ahead, 4)] == rest
    assert _holds(ahead, 3, seed=5)[-1].tolist() == again[2].tolist()
    copy = pickle.loads(pickle.dumps(ahead))
    for got in (_holds(copy, 4), _holds(ahead, 4)):
        assert [g.tolist() for g in got] == rest
    # a copy's own draws ahead are waited for before a fork too
    _holds(copy, 3, seed=5)
    assert [g.tolist() for g in _forked_holds(copy, 4)] == rest


def _forked_holds(core: RingCore, n: int, timeout_s: float = 60.0) -> list[np.ndarray]:
    """``_holds(core, n)`` in a forked child (a bare fork: the child runs the holds, hands
    them over through a pipe and exits); a child that does not answer in ``timeout_s``
    (waiting forever on a draw that was in flight at the fork) is killed and fails."""
    import os
    import pickle
    import select
    import signal

    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:
        try:
            with os.fdopen(write, "wb") as out:
                pickle.dump(_holds(core, n), out)
        finally:
            os._exit(0)
    os.close(write)
    with os.fdopen(read, "rb") as got:
        if not select.select([got], [], [], timeout_s)[0]:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            pytest.fail(f"the forked child gave no holds in {timeout_s} s")
        forked = pickle.load(got)
    assert os.waitpid(pid, 0)[1] == 0
    return forked


def test_the_fork_hook_reads_the_set_of_draws_again_when_another_thread_changed_it(
        monkeypatch):
    """A fork's hook waits for every draw ahead; when another thread adds to the set while
    the hook reads it (``RuntimeError: Set changed size during iteration``), it reads the
    set again rather than letting the fork fail or skipping a draw."""
    from carp_bench.envs import kernel

    waited = []

    class Ahead:
        def __init__(self, name):
            self.name = name

        def wait(self):
            waited.append(self.name)

    class ChangingSet:
        reads = 0

        def __iter__(self):
            ChangingSet.reads += 1
            yield Ahead("a")
            if ChangingSet.reads == 1:
                raise RuntimeError("Set changed size during iteration")
            yield Ahead("b")

    monkeypatch.setattr(kernel, "_AHEAD", ChangingSet())
    kernel._wait_for_draws_ahead()
    assert ChangingSet.reads == 2 and waited == ["a", "b"]
