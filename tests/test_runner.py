"""The one episode runner: records, failures recorded, the advice contract."""

import numpy as np
import pytest

from carp_bench.behaviour.driver import DriverTraits
from carp_bench.envs.core import RingCore
from carp_bench.policies import ConstantAdvice, NoAdvice
from carp_bench.runner import EpisodeSpec, run_episodes
from carp_bench.scenarios import get_scenario
from carp_bench.world import BACKENDS, SimulationError, register_backend
from carp_bench.world.numpy_world import NumpyRingWorld

#: Ring-v0's ring and drivers with a shorter warm-up and horizon (the runner does not care
#: how long an episode is): 6 holds an episode, whole episodes in a fraction of a second
RING = get_scenario("carp/Ring-v0").replace(id="test/ShortRunnerRing-v0", warmup_steps=200,
                                            horizon_steps=600)
HOLD = 100
TRAITS = DriverTraits(reaction_time_s=2.0, offset_mps=-2.5)
SPECS = [EpisodeSpec(index=10 + i, seed=100 + i, traits=TRAITS if i == 1 else None)
         for i in range(3)]


def _by_hand(policy, spec, k=1):
    """The episode run directly on a RingCore, advice clipped as SPEC section 3 says."""
    core = RingCore(RING, batch_size=1, num_advised=k, hold_steps=HOLD)
    core.reset([0], [spec.seed], ring_traits=[spec.traits])
    policy.reset(k)
    while not core.done.all():
        obs = core.advisor_obs().reshape(k, -1).astype(np.float32)
        core.run_hold(np.clip(policy.advise(obs), 0, 35).reshape(1, k), ~core.done)
    return core.episode_metrics(0)


@pytest.fixture(scope="module")
def clean():
    return run_episodes(ConstantAdvice(8.0), RING, HOLD, SPECS)


@pytest.fixture(scope="module")
def clean_numpy():
    # the same episodes on the numpy execution: the toy backends below are numpy worlds
    return run_episodes(ConstantAdvice(8.0), RING, HOLD, SPECS, backend="numpy")


def test_records_are_the_episodes_run_by_hand_in_order(clean):
    assert [r["episode"] for r in clean] == [10, 11, 12]
    for rec, spec in zip(clean, SPECS):
        ego = _by_hand(ConstantAdvice(8.0), spec)[0]
        assert rec["status"] == "ok" and rec["seed"] == spec.seed and rec["hold_steps"] == HOLD
        assert rec["cf"] == ego["cf"] and rec["system_mean_speed_mps"] == ego["system_mean_speed_mps"]
        assert rec["traits"] == {k: ego["traits"][k] for k in ("reaction_time_s", "offset_mps")}
    assert clean[1]["traits"] == {"reaction_time_s": 2.0, "offset_mps": -2.5}


class _InfOnRow(ConstantAdvice):
    """Advises inf for one row of the batch (its position, not its seed)."""

    def __init__(self, row):
        super().__init__(8.0)
        self.row = row

    def advise(self, observations):
        out = super().advise(observations)
        if len(out) > self.row:
            out[self.row] = np.inf
        return out


def test_a_non_finite_speed_fails_that_episode_alone(clean):
    records = run_episodes(_InfOnRow(1), RING, HOLD, SPECS)
    assert [r["status"] for r in records] == ["ok", "failed", "ok"]
    assert records[1]["reason"] == "advise() returned inf; allowed: a finite speed [m/s]"
    assert records[1]["failed_at_hold"] == 0
    assert records[1]["traits"] == {"reaction_time_s": 2.0, "offset_mps": -2.5}
    assert records[0] == clean[0] and records[2] == clean[2]


class _RaisesOnBatches(ConstantAdvice):
    def advise(self, observations):
        if len(observations) > 1:
            raise RuntimeError("batches are beyond me")
        return super().advise(observations)


def test_a_failing_batch_call_fails_every_episode_it_covered(clean):
    records = run_episodes(_RaisesOnBatches(8.0), RING, HOLD, SPECS)
    assert [r["status"] for r in records] == ["failed"] * 3
    assert {r["reason"] for r in records} == {"advise() raised RuntimeError: batches are beyond me"}
    assert [r["traits"] for r in records] == [c["traits"] for c in clean]


class _RaisesOnCall(ConstantAdvice):
    """Raises on its ``n``-th advise() call only (a transient error), counting its calls."""

    def __init__(self, n):
        super().__init__(8.0)
        self.n, self.calls, self.resets = n, 0, 0

    def reset(self, num_advised):
        self.resets += 1
        super().reset(num_advised)

    def advise(self, observations):
        self.calls += 1
        if self.calls == self.n:
            raise RuntimeError(f"transient failure on call {self.calls}")
        return super().advise(observations)


def test_a_transient_failure_is_recorded_against_its_batch_not_rerun_away():
    policy = _RaisesOnCall(3)
    records = run_episodes(policy, RING, HOLD, SPECS + [
        EpisodeSpec(index=20, seed=200)], batch_size=3)
    assert [r["status"] for r in records] == ["failed"] * 3 + ["ok"]
    for r in records[:3]:
        assert r["reason"] == "advise() raised RuntimeError: transient failure on call 3"
        assert r["failed_at_hold"] == 2 and "cf" not in r
    # the failing batch was not run again: one reset per batch, 6 holds for the second one
    assert policy.resets == 2 and policy.calls == 3 + 6


class _WrongShape(ConstantAdvice):
    def advise(self, observations):
        return np.full((len(observations), 2), 8.0)


def test_a_wrong_shape_fails_every_episode_with_the_contract():
    records = run_episodes(_WrongShape(8.0), RING, HOLD, SPECS)
    assert [r["status"] for r in records] == ["failed"] * 3
    assert records[0]["reason"] == ("advise() returned shape (3, 2) for 3 observations; "
                                    "allowed: (3,) or (3, 1)")
    # sampled traits are recorded from the seed even when the episode failed
    assert records[0]["traits"] == clean_traits(SPECS[0])


def clean_traits(spec):
    t = _by_hand(ConstantAdvice(8.0), spec)[0]["traits"]
    return {k: t[k] for k in ("reaction_time_s", "offset_mps")}


class _NaN(ConstantAdvice):
    def advise(self, observations):
        return np.full(len(observations), np.nan)


def test_nan_is_no_advice_only_for_policies_that_declare_it():
    assert [r["status"] for r in run_episodes(_NaN(0.0), RING, HOLD, SPECS[:1])] == ["failed"]
    records = run_episodes(NoAdvice(), RING, HOLD, SPECS[:1])
    assert records[0]["status"] == "ok"
    assert records[0]["advice_jumps"] == 0 and np.isfinite(records[0]["cf"])


def test_advice_above_the_range_is_clipped(clean):
    records = run_episodes(ConstantAdvice(99.0), RING, HOLD, SPECS[:1])
    assert records[0]["cf"] == _by_hand(ConstantAdvice(35.0), SPECS[0])[0]["cf"]


def test_several_advised_vehicles_are_each_recorded():
    spec = EpisodeSpec(0, 7)
    rec = run_episodes(ConstantAdvice(8.0), RING, HOLD, [spec], num_advised=3)[0]
    egos = _by_hand(ConstantAdvice(8.0), spec, k=3)
    assert len(rec["advised"]) == 3
    assert [a["cf"] for a in rec["advised"]] == [e["cf"] for e in egos]
    assert [a["vehicle_index"] for a in rec["advised"]] == [e["vehicle_index"] for e in egos]
    assert rec["cf"] == egos[0]["cf"] and "system_mean_speed_mps" not in rec["advised"][0]


class FailsInBatches(NumpyRingWorld):
    """A backend whose simulator fails in a batch of more than one ring, mid-episode."""

    def step(self, next_speeds_mps, active=None):
        self._steps = getattr(self, "_steps", 0) + 1
        if self.batch_size > 1 and self._steps == 100:  # in the warm-up
            raise SimulationError("vehicle teleported")
        super().step(next_speeds_mps, active)


class OneAtATime(NumpyRingWorld):
    max_batch_size = 1
    sizes: list = []

    def __init__(self, scenario, batch_size=1):
        super().__init__(scenario, batch_size)
        OneAtATime.sizes.append(batch_size)


@pytest.fixture
def toy_backends():
    register_backend("fails-in-batches", f"{__name__}:FailsInBatches", overwrite=True)
    register_backend("one-at-a-time", f"{__name__}:OneAtATime", overwrite=True)
    yield
    BACKENDS.pop("fails-in-batches")
    BACKENDS.pop("one-at-a-time")


def test_a_simulator_failure_fails_its_batch_like_a_policy_failure(toy_backends,
                                                                    clean_numpy):
    records = run_episodes(ConstantAdvice(8.0), RING, HOLD, SPECS,
                           backend="fails-in-batches")
    assert [r["status"] for r in records] == ["failed"] * 3
    assert all(r["reason"].startswith("simulator failed: ") for r in records)
    assert [r["failed_at_hold"] for r in records] == [-1] * 3
    alone = run_episodes(ConstantAdvice(8.0), RING, HOLD, SPECS,
                         backend="fails-in-batches", batch_size=1)
    assert alone == clean_numpy


def test_the_backends_max_batch_size_is_honoured(toy_backends, clean_numpy):
    OneAtATime.sizes.clear()
    records = run_episodes(ConstantAdvice(8.0), RING, HOLD, SPECS, backend="one-at-a-time")
    assert OneAtATime.sizes == [1, 1, 1]
    assert records == clean_numpy
