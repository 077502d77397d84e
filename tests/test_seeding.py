"""Same seed, same numbers: whole episodes, across processes."""

import subprocess
import sys

import numpy as np
import pytest

import carp_bench

EPISODE_CODE = """
import hashlib, numpy as np, carp_bench
env = carp_bench.parallel_env(num_advised=2, hold_steps=70, reward="rp")
obs, _ = env.reset(seed={seed})
rng = np.random.default_rng(123)
h = hashlib.sha256()
while env.agents:
    actions = {{d: env.simulated_driver(d)(obs[d]) for d in env.driver_agents}}
    actions.update({{a: int(rng.integers(36)) for a in env.advisors}})
    obs, rew, term, trunc, infos = env.step(actions)
    for a in sorted(obs):
        h.update(obs[a].tobytes())
    h.update(np.array([rew[a] for a in sorted(rew)]).tobytes())
print(h.hexdigest())
"""


def _episode_digest(seed: int) -> str:
    namespace: dict = {}
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        exec(EPISODE_CODE.format(seed=seed), namespace)
    return buf.getvalue().strip()


@pytest.fixture(scope="module")
def digest_4() -> str:
    """The in-process digest of seed 4, run once for the tests that compare with it."""
    return _episode_digest(4)


#: The tests of :func:`digest_4` go to one xdist worker, so that its episode runs once.
SHARES_DIGEST_4 = pytest.mark.xdist_group("seeding-digest-4")


@pytest.mark.slow  # whole episodes
@SHARES_DIGEST_4
def test_whole_episode_same_seed_identical_different_seed_differs(digest_4):
    a, b, c = digest_4, _episode_digest(4), _episode_digest(5)  # two independent runs of 4
    assert a == b
    assert a != c


@pytest.mark.slow  # a whole episode, in a fresh process too
@SHARES_DIGEST_4
def test_episode_identical_across_processes(digest_4):
    out = subprocess.run([sys.executable, "-c", EPISODE_CODE.format(seed=4)],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == digest_4


def test_unseeded_resets_follow_the_first_seed():
    from carp_bench.scenarios import get_scenario

    # the traits are drawn at reset, before the warm-up: a 1-step warm-up for its 12 resets
    env = carp_bench.parallel_env(get_scenario("carp/Ring-v0").replace(warmup_steps=1))
    env.reset(seed=9)
    first = [env.reset()[1]["advisor_0"]["traits"] for _ in range(5)]
    env.reset(seed=9)
    again = [env.reset()[1]["advisor_0"]["traits"] for _ in range(5)]
    assert first == again


def test_episode_does_not_depend_on_its_batch():
    from carp_bench.envs.core import RingCore

    solo = RingCore(batch_size=1)
    solo.reset([0], [42])
    batch = RingCore(batch_size=3)
    batch.reset([0, 1, 2], [7, 42, 8])
    np.testing.assert_array_equal(solo.world.positions_m[0], batch.world.positions_m[1])
    np.testing.assert_array_equal(solo.world.speeds_mps[0], batch.world.speeds_mps[1])


ROADS_CODE = """
import hashlib, numpy as np, gymnasium as gym, carp_bench
from carp_bench.scenarios import get_scenario
for sid in ("carp/RingTwoLane-v0", "carp/Merge-v0", "carp/Highway-v0"):
    # 30 s of warm-up (lanes are changed by then on every road) and 2 holds scored
    scenario = get_scenario(sid).replace(warmup_steps=300, horizon_steps=100)
    env = gym.make(sid, hold_steps=50, scenario=scenario)
    obs, _ = env.reset(seed={seed})
    rng = np.random.default_rng(1)
    h = hashlib.sha256(obs.tobytes())
    done = False
    while not done:
        obs, rew, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
        done = term or trunc
        h.update(obs.tobytes())
        h.update(np.float64(rew).tobytes())
    world = env.unwrapped.core.world
    h.update(world.lanes.tobytes())
    print(sid, int(world.lane_changes[0]), h.hexdigest())
"""


@pytest.mark.slow  # a fresh interpreter (whole suite, CI)
def test_roads_of_several_lanes_are_identical_across_processes():
    """gymnasium.make of each multi-lane road, seeded, in this process and in a fresh one:
    the same observations, rewards, lanes and lane changes under the same random advice."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        exec(ROADS_CODE.format(seed=7), {})
    out = subprocess.run([sys.executable, "-c", ROADS_CODE.format(seed=7)],
                         capture_output=True, text=True, check=True)
    here = buf.getvalue().strip().splitlines()
    assert out.stdout.strip().splitlines() == here
    assert len(here) == 3 and all(int(line.split()[1]) > 0 for line in here)  # lanes changed


def test_a_seeders_peek_is_its_next_seed_and_leaves_it_as_it_was():
    from carp_bench.envs.seeding import EpisodeSeeder

    seeder, twin = EpisodeSeeder((3, 1)), EpisodeSeeder((3, 1))
    seeder()
    twin()
    ahead = seeder.peek()
    assert seeder.peek() == ahead  # peeking draws nothing
    assert seeder() == ahead == twin()
    assert seeder() == twin()
