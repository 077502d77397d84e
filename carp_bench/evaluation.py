"""Run an advisor for N episodes and collect one record per episode.

Episodes run in batches of rings on one batched world (the vector env), so scoring 100
episodes costs little more than scoring one. Each episode is fully determined by its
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

from carp_bench.behaviour.driver import DriverTraits
from carp_bench.envs.core import RingCore, validate_hold_steps
from carp_bench.envs.seeding import episode_seeds
from carp_bench.policies import Advisor
from carp_bench.scenarios import Scenario, get_scenario
from carp_bench.scoring.metrics import summarise
from carp_bench.world import SimulationError, backend_class

__all__ = ["evaluate", "play", "osl_sweep", "EvaluationResult"]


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
             backend: str = "numpy", batch_size: int | None = None,
             progress: bool = True) -> EvaluationResult:
    """Score ``policy`` on ``episodes`` episodes (traits sampled unless ``traits`` is given).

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
        limit = backend_class(backend).max_batch_size
        batch_size = min(len(seeds), 100, limit if limit is not None else len(seeds))
    result = EvaluationResult(policy=policy.describe(), scenario=scenario.id,
                              hold_steps=hold_steps, backend=backend)
    core = None
    holds = -(-scenario.horizon_steps // hold_steps)
    bar = _progress(len(seeds) * holds, progress, f"{policy.name} δ={hold_steps}")
    try:
        for start in range(0, len(seeds), batch_size):
            batch = seeds[start:start + batch_size]
            if core is None or core.batch_size != len(batch):
                if core is not None:
                    core.close()
                core = RingCore(scenario, batch_size=len(batch), hold_steps=hold_steps,
                                backend=backend)
            try:
                core.reset(np.arange(len(batch)), batch,
                           ring_traits=traits[start:start + len(batch)])
                play(policy, core, on_hold=lambda: bar.update(len(batch)))
            except SimulationError as err:
                # The simulator failed (e.g. SUMO): flag these episodes, keep going.
                for b, s in enumerate(batch):
                    result.episodes.append({
                        "episode": start + b, "seed": int(s), "hold_steps": hold_steps,
                        "scenario": scenario.id, "backend": backend, "failed": True,
                        "error": f"{type(err).__name__}: {err}",
                        "traits": core.traits[b][0].as_dict()})
                core.close()
                core = None
                continue
            for b in range(len(batch)):
                record = core.episode_metrics(b)[0]
                record.update(episode=start + b, hold_steps=hold_steps, scenario=scenario.id,
                              backend=backend)
                result.episodes.append(record)
    finally:
        bar.close()
        if core is not None:
            core.close()
    return result


def play(policy: Advisor, core: RingCore, on_hold=None) -> None:
    """Run every ring of ``core`` (already reset) to the end of its episode, ``policy``
    advising every advised vehicle at every hold.

    The policy sees the observations of all ``B x k`` advised vehicles as one batch
    (with the true traits appended when ``policy.observe_traits``) and returns one speed
    each [m/s], clipped to ``[0, max_advice]`` as SPEC section 3 says; NaN means no
    advice. An infinite speed or a wrong shape raises ``ValueError``.
    """
    B, k = core.batch_size, core.num_advised
    high = core.scenario.max_advice_mps
    policy.reset(B * k)
    while not core.done.all():
        obs = core.advisor_obs_with_traits() if policy.observe_traits else core.advisor_obs()
        advice = np.asarray(policy.advise(obs.reshape(B * k, -1).astype(np.float32)), dtype=float)
        if advice.size != B * k:
            raise ValueError(f"{policy.name} returned advice of shape {advice.shape}; allowed: "
                             f"({B * k},), one speed per advised vehicle")
        advice = advice.reshape(B, k)
        if np.isinf(advice).any():
            raise ValueError(f"{policy.name} advised an infinite speed; allowed: a finite "
                             "speed [m/s], or NaN for no advice")
        # SPEC section 3: advice is clipped to [0, A_max] (as the leaderboard runner does).
        advice = np.clip(advice, 0.0, high)
        core.run_hold(advice, ~core.done)
        if on_hold is not None:
            on_hold()


def _progress(total: int, enabled: bool, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="hold", disable=not enabled, file=sys.stderr,
                leave=False)


def osl_sweep(scenario: str | Scenario = "carp/Ring-v0", hold_steps: int = 50,
              speeds_mps: Sequence[float] = tuple(np.arange(4.0, 14.01, 0.25)),
              episodes: int = 10, seed: int = 0, backend: str = "numpy",
              progress: bool = True) -> list[dict]:
    """Score constant advice at each speed; the OSL is the one with the highest all-vehicle
    mean speed.

    Drivers have offset 0 (the advice is followed up to instruction noise), reaction times
    cycling through the spec's set, so the sweep measures the advice, not the offsets.
    Every speed sees the same episode seeds.
    """
    from carp_bench.behaviour.driver import REACTION_TIMES_S
    from carp_bench.policies import ConstantAdvice

    traits = [DriverTraits(reaction_time_s=REACTION_TIMES_S[i % len(REACTION_TIMES_S)])
              for i in range(episodes)]
    curve = []
    bar = _progress(len(speeds_mps), progress, "osl sweep")
    bar.unit = "speed"
    for speed in speeds_mps:
        res = evaluate(ConstantAdvice(float(speed)), scenario, hold_steps, episodes, seed,
                       traits=traits, backend=backend, progress=False)
        bar.update(1)
        s = res.summary
        curve.append({"speed_mps": float(speed),
                      "system_mean_speed_mps": s["system_mean_speed_mps"]["mean"],
                      "system_mean_speed_std": s["system_mean_speed_mps"]["std"],
                      "cf": s["cf"]["mean"], "mu": s["mu"]["mean"], "sigma": s["sigma"]["mean"]})
    bar.close()
    return curve
