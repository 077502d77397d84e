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
from carp_bench.scenarios import DEFAULT_SCENARIO, Scenario, get_scenario
from carp_bench.scoring.metrics import metric, summarise
from carp_bench.validation import distinct, paired_episodes
from carp_bench.world import DEFAULT_BACKEND

__all__ = ["evaluate", "osl_sweep", "constant_sweep", "EvaluationResult", "fixed_traits"]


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


def evaluate(policy: Advisor, scenario: str | Scenario = DEFAULT_SCENARIO, hold_steps: int = 50,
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


def shorten_list(values: Sequence[float], n: int = 5) -> str:
    """``values`` as ``[a, b, ...]`` (at most ``n`` shown), for a message."""
    shown = ", ".join(f"{v:g}" for v in values[:n])
    return f"[{shown}{', ...' if len(values) > n else ''}]"


def _sweep_runs(scenario: Scenario, speeds_mps: Sequence[float], hold_steps: Sequence[int],
                seeds: Sequence[int], traits: Sequence[DriverTraits], backend: str,
                progress: bool, desc: str, oracle: bool = False) -> list[dict[int, EvaluationResult]]:
    """Score constant advice at each speed (with ``oracle``: the ``oracle-offset``
    reference at that ``v*``), at each hold length, on the same episodes (``seeds``,
    ``traits``): one ``{hold: EvaluationResult}`` per speed, in order. The one sweep loop
    of :func:`osl_sweep` and :func:`constant_sweep`."""
    from carp_bench.baselines import OracleOffset
    from carp_bench.policies import ConstantAdvice

    if not len(speeds_mps):
        raise ValueError("speeds_mps is empty; allowed: at least one speed [m/s]")
    outside = [float(v) for v in speeds_mps if not 0.0 <= float(v) <= scenario.max_advice_mps]
    if outside:  # (advice above the range would be clipped to it: another speed scored)
        raise ValueError(f"speeds_mps has {shorten_list(outside)} outside {scenario.id}'s advice "
                         f"range; allowed: speeds in [0, {scenario.max_advice_mps:g}] m/s")
    runs = []
    bar = _progress(len(speeds_mps) * len(hold_steps), progress, desc)
    bar.unit = "run"
    for speed in speeds_mps:
        policy = OracleOffset(scenario, float(speed)) if oracle else ConstantAdvice(float(speed))
        runs.append({h: evaluate(policy, scenario, h, seeds=seeds,
                                 traits=traits, backend=backend, progress=False)
                     for h in hold_steps})
        bar.update(len(hold_steps))
    bar.close()
    return runs


def osl_sweep(scenario: str | Scenario = DEFAULT_SCENARIO, hold_steps: int = 50,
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

    seeds = (development_seeds(scenario, episodes, "sweep") if seed is None
             else episode_seeds(seed, episodes))

    traits = [DriverTraits(reaction_time_s=REACTION_TIMES_S[i % len(REACTION_TIMES_S)])
              for i in range(episodes)]
    runs = _sweep_runs(get_scenario(scenario), speeds_mps, [hold_steps], seeds, traits,
                       backend, progress, "osl sweep")
    curve = []
    for speed, by_hold in zip(speeds_mps, runs):
        s = by_hold[hold_steps].summary
        curve.append({"speed_mps": float(speed),
                      "system_mean_speed_mps": s["system_mean_speed_mps"]["mean"],
                      "system_mean_speed_std": s["system_mean_speed_mps"]["std"],
                      "cf": s["cf"]["mean"], "mu": s["mu"]["mean"], "sigma": s["sigma"]["mean"]})
    return curve


def constant_sweep(scenario: str | Scenario, speeds_mps: Sequence[float],
                   hold_steps: Sequence[int] | None = None, episodes: int = 35, *,
                   stream: str = "sweep", backend: str = DEFAULT_BACKEND,
                   progress: bool = True, score: str = "cf", oracle: bool = False) -> dict:
    """Find the best constant advice for the board's score: the ``best-constant`` null
    (SPEC section 11; :attr:`~carp_bench.scenarios.Scenario.best_constant_mps`).

    Each speed [m/s] in ``speeds_mps`` is scored as constant advice on ``episodes``
    episodes of the scenario's development protocol, stream ``stream``
    (:func:`carp_bench.development.development_episodes`: development seeds, which no
    board has, and traits stratified as on a board), the same episodes at every speed and
    hold length. An episode's score is the board's (``score``, a metric name: ``"cf"``,
    the ego's CF, or ``"system_cf"`` on the penetration tasks; give the board's,
    :func:`carp_bench.leaderboard.protocol.board_score`), its mean over
    ``hold_steps`` (give the board's,
    :func:`carp_bench.leaderboard.protocol.board_hold_steps`, as ``carp-bench
    constant-sweep`` does; default: the scenario's allowed ones). The best speed has the highest mean
    score (ties: the first in ``speeds_mps``); the runner-up the second highest.

    Returns a dict: ``scenario``, ``hold_steps``, ``episodes``, ``stream``, ``backend``,
    ``seeds`` (the seeds the episodes ran with, from their records), ``curve`` (one entry
    per speed in order: ``speed_mps``, ``score`` and ``score_std`` (mean and std over
    episodes of the per-episode score), ``cf_by_hold`` ``{hold: mean CF}``, the mean
    ``mu`` and ``sigma`` over episodes and hold lengths, and ``scores``, the per-episode
    scores), ``best_speed_mps``, ``runner_up_speed_mps`` (None with one speed) and
    ``paired_difference`` (best − runner-up over the same episodes: ``mean``,
    ``std_err``, ``ci95`` as ``[lo, hi]`` by the normal approximation; None with one
    speed). Raises ``ValueError`` for an empty ``speeds_mps`` and ``RuntimeError`` if an
    episode fails (a constant advisor cannot, so the simulation did).

    ``oracle=True`` sweeps the privileged reference instead: ``oracle-offset`` with each
    speed as its ``v*`` (the advice ``v* - m`` for a driver of true offset ``m``), which is
    how the ``v*`` of a penetration task's reference is chosen for the board's score
    (the scenario's ``osl_speed_mps`` there).
    """
    from carp_bench.development import development_episodes

    sc = get_scenario(scenario)
    speeds = [float(v) for v in speeds_mps]
    if hold_steps is None:
        hold_steps = sc.hold_steps_allowed
    holds = distinct([validate_hold_steps(h, sc) for h in hold_steps], "hold_steps",
                     "hold length")  # the score is the mean over them
    if not holds:
        raise ValueError("hold_steps is empty; allowed: at least one of "
                         f"{list(sc.hold_steps_allowed)}")
    m = metric(score)
    if len(speeds) > 1:
        paired_episodes(episodes, " with several speeds: the paired difference of the best "
                                  "and the runner-up needs two episodes or more for its interval")
    seeds, traits = development_episodes(sc, episodes, stream)
    runs = _sweep_runs(sc, speeds, holds, seeds, traits, backend, progress,
                       f"{'oracle' if oracle else 'constant'} sweep {sc.id}", oracle)
    curve, ran = [], None
    for speed, by_hold in zip(speeds, runs):
        per_hold = {}
        for h, res in by_hold.items():
            failed = [e for e in res.episodes if e["status"] != "ok"]
            if failed:
                raise RuntimeError(f"constant advice {speed:g} m/s, δ={h}: episode "
                                   f"{failed[0]['episode']} failed: {failed[0]['reason']}")
            per_hold[h] = res.episodes
        ran = [int(e["seed"]) for e in per_hold[holds[0]]]
        cf = np.array([[m.value(e) for e in per_hold[h]] for h in holds])  # (holds, episodes)
        scores = cf.mean(axis=0)
        curve.append({"speed_mps": speed, "score": float(scores.mean()),
                      "score_std": float(scores.std(ddof=1)) if len(scores) > 1 else 0.0,
                      "cf_by_hold": {h: float(c.mean()) for h, c in zip(holds, cf)},
                      "mu": float(np.mean([e["mu"] for h in holds for e in per_hold[h]])),
                      "sigma": float(np.mean([e["sigma"] for h in holds for e in per_hold[h]])),
                      "scores": [float(x) for x in scores]})
    order = sorted(range(len(curve)), key=lambda i: (-curve[i]["score"], i))
    best = curve[order[0]]
    runner = curve[order[1]] if len(order) > 1 else None
    paired = None
    if runner is not None:
        d = np.asarray(best["scores"]) - np.asarray(runner["scores"])
        se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
        paired = {"mean": float(d.mean()), "std_err": se,
                  "ci95": [float(d.mean() - 1.96 * se), float(d.mean() + 1.96 * se)]}
    return {"scenario": sc.id, "score": score, "oracle": bool(oracle), "hold_steps": holds,
            "episodes": len(seeds),
            "stream": stream,
            "backend": backend, "seeds": ran, "curve": curve,
            "best_speed_mps": best["speed_mps"],
            "runner_up_speed_mps": runner["speed_mps"] if runner else None,
            "paired_difference": paired}

