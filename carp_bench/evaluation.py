"""Run an advisor for N episodes and collect one record per episode.

Episodes run through :func:`carp_bench.runner.run_episodes` in batches of rings on one
batched world, so scoring 100 episodes costs little more than scoring one. Each episode is fully determined by its
seed, its traits and its arguments, whatever batch it shares.

Seeds: :func:`~carp_bench.envs.seeding.episode_seeds` expands a run seed into ``n``
episode seeds with ``numpy.random.SeedSequence(seed).generate_state(n)``. The summary is
:func:`~carp_bench.scoring.metrics.summarise`, over the metrics table.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from carp_bench.behaviour.driver import DEFAULT_TRAITS, DriverTraits, TraitDistribution
from carp_bench.envs.core import validate_hold_steps
from carp_bench.envs.seeding import episode_seeds, episode_streams
from carp_bench.policies import Advisor
from carp_bench.runner import EpisodeSpec, run_episodes
from carp_bench.scenarios import Scenario, get_scenario
from carp_bench.scoring.metrics import summarise
from carp_bench.world import DEFAULT_BACKEND

__all__ = ["evaluate", "osl_sweep", "EvaluationResult", "fixed_traits"]


@dataclass
class EvaluationResult:
    policy: dict
    scenario: str
    hold_steps: int
    backend: str
    episodes: list[dict] = field(default_factory=list)

    @property
    def summary(self) -> dict:
        return summarise(self.episodes)

    def to_dict(self) -> dict:
        return {"policy": self.policy, "scenario": self.scenario, "hold_steps": self.hold_steps,
                "backend": self.backend, "summary": self.summary, "episodes": self.episodes}


def evaluate(policy: Advisor, scenario: str | Scenario = "carp/Ring-v0", hold_steps: int = 50,
             episodes: int = 20, seed: int = 0, *, seeds: Sequence[int] | None = None,
             traits: Sequence[DriverTraits | None] | DriverTraits | None = None,
             backend: str = DEFAULT_BACKEND, batch_size: int | None = None,
             progress: bool = True) -> EvaluationResult:
    """Score ``policy`` on ``episodes`` episodes (traits sampled unless ``traits`` is given)
    with :func:`carp_bench.runner.run_episodes`: one record per episode (see there), a
    failing policy call or simulator failing its episodes with the reason.

    ``seeds`` overrides the seeds derived from ``seed``; ``traits`` is one DriverTraits for
    every episode or one entry per episode (None entries: sampled from the seed).
    ``batch_size`` is the number of rings simulated at once (default: all episodes, at most
    100, and at most the backend's ``max_batch_size``); it never changes the results.
    """
    scenario = get_scenario(scenario)
    hold_steps = validate_hold_steps(hold_steps, scenario)
    seeds = list(seeds) if seeds is not None else episode_seeds(seed, episodes)
    if isinstance(traits, (DriverTraits, dict)) or traits is None:
        traits = [traits] * len(seeds)
    if len(traits) != len(seeds):
        raise ValueError(f"traits has {len(traits)} entries; allowed: one per episode "
                         f"({len(seeds)})")
    if batch_size is None:
        batch_size = min(len(seeds), 100)
    result = EvaluationResult(policy=policy.describe(), scenario=scenario.id,
                              hold_steps=hold_steps, backend=backend)
    holds = -(-scenario.horizon_steps // hold_steps)
    bar = _progress(len(seeds) * holds, progress, f"{policy.name} δ={hold_steps}")
    specs = [EpisodeSpec(i, int(s), t) for i, (s, t) in enumerate(zip(seeds, traits))]
    try:
        result.episodes = run_episodes(policy, scenario, hold_steps, specs, backend=backend,
                                       batch_size=batch_size, on_hold=bar.update)
    finally:
        bar.close()
    return result


def fixed_traits(seeds: Sequence[int], *, reaction_time_s: float | None = None,
                 offset_mps: float | None = None, num_advised: int = 1,
                 distribution: TraitDistribution = DEFAULT_TRAITS) -> list[list[DriverTraits]] | None:
    """Per-episode traits with some trait values fixed, the rest as the episode draws them.

    For each episode seed, the ``num_advised`` drivers' traits are drawn as
    :meth:`carp_bench.envs.core.RingCore.reset` draws them (``distribution.sample`` on the
    episode's traits stream, :func:`~carp_bench.envs.seeding.episode_streams`), then
    ``reaction_time_s`` [s] and ``offset_mps`` [m/s] replace the drawn values where given.
    So an episode with a fixed offset keeps the reaction time (and instruction noise) it
    has when nothing is fixed: the one seeding path of every episode. Returns one list of
    ``num_advised`` traits per seed (what :func:`evaluate`'s ``traits`` takes), or None
    when nothing is fixed (sample every trait). A fixed value outside ``distribution``'s
    sets raises ``ValueError``.
    """
    if reaction_time_s is None and offset_mps is None:
        return None
    fixed = {k: float(v) for k, v in (("reaction_time_s", reaction_time_s),
                                      ("offset_mps", offset_mps)) if v is not None}
    out = []
    for seed in seeds:
        stream = episode_streams(int(seed), num_advised).traits
        drawn = [distribution.sample(stream) for _ in range(num_advised)]
        out.append([distribution.validate(DriverTraits(**{**t.as_dict(), **fixed}))
                    for t in drawn])
    return out


def _progress(total: int, enabled: bool, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="hold", disable=not enabled, file=sys.stderr,
                leave=False)


def osl_sweep(scenario: str | Scenario = "carp/Ring-v0", hold_steps: int = 50,
              speeds_mps: Sequence[float] = tuple(np.arange(4.0, 14.01, 0.25)),
              episodes: int = 10, seed: int | None = None, backend: str = DEFAULT_BACKEND,
              progress: bool = True) -> list[dict]:
    """Score constant advice at each speed; the OSL is the one with the highest all-vehicle
    mean speed.

    Drivers have offset 0 (the advice is followed up to instruction noise), reaction times
    cycling through the spec's set, so the sweep measures the advice, not the offsets.
    Every speed sees the same episode seeds: with ``seed=None`` (the default) the
    development protocol's stream ``"sweep"`` of ``scenario``
    (:func:`~carp_bench.development.development_seeds`), since the OSL speed is a choice
    and no board episode may steer it; an int ``seed`` is a run seed the caller chose
    (:func:`~carp_bench.envs.seeding.episode_seeds`).
    """
    from carp_bench.behaviour.driver import REACTION_TIMES_S
    from carp_bench.development import development_seeds
    from carp_bench.policies import ConstantAdvice

    seeds = (development_seeds(scenario, episodes, "sweep") if seed is None
             else episode_seeds(seed, episodes))

    traits = [DriverTraits(reaction_time_s=REACTION_TIMES_S[i % len(REACTION_TIMES_S)])
              for i in range(episodes)]
    curve = []
    bar = _progress(len(speeds_mps), progress, "osl sweep")
    bar.unit = "speed"
    for speed in speeds_mps:
        res = evaluate(ConstantAdvice(float(speed)), scenario, hold_steps, seeds=seeds,
                       traits=traits, backend=backend, progress=False)
        bar.update(1)
        s = res.summary
        curve.append({"speed_mps": float(speed),
                      "system_mean_speed_mps": s["system_mean_speed_mps"]["mean"],
                      "system_mean_speed_std": s["system_mean_speed_mps"]["std"],
                      "cf": s["cf"]["mean"], "mu": s["mu"]["mean"], "sigma": s["sigma"]["mean"]})
    bar.close()
    return curve
