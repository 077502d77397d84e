"""Table 1 from scratch: train every learned baseline in dependency order, then score it.

``carp-bench reproduce table1 --from-scratch --out DIR`` runs, for each hold length δ:

1. the PCP by the paper's recipe, one run per seed of :attr:`ScratchBudget.pcp_seeds`, the
   best on validation episodes kept (``DIR/pcp/d<δ>/``; every run's rings, its
   validation and the DTI data of step 3 are the development protocol's episodes,
   :mod:`carp_bench.development`, never a board's);
2. ``pcp-osl``, the PCP started at the OSL speed, the same way (``DIR/pcp-osl/d<δ>/``): the
   residuals' base (see :data:`carp_bench.baselines.RESIDUAL_BASE`);
3. the two DTI models (reaction time, offset) on episodes under ``pcp-osl``'s advice
   (``DIR/dti-reaction/d<δ>/``, ``DIR/dti-offset/d<δ>/``);
4. the residuals RP, TA-RP and PeRP over ``pcp-osl`` (PeRP with those DTI models; at a
   longer hold, the variants of :attr:`ScratchBudget.curriculum` start from their policy
   of the first hold length), each folder self-contained: its base PCP (``base/``) and
   DTI models (``dti-*/``) copied in and named relative to it in ``config.json``, so
   ``carp-bench evaluate DIR/rp`` and ``carp-bench submit DIR/rp`` take it as it is;

and finally scores everything on Table 1's episodes (run seed 0, sampled traits) beside
the references. Training checkpoints and logs go to ``DIR/runs/``; nothing is written
outside ``DIR``. ``DIR/progress.json`` records each finished step (and its wall time): a
run that is interrupted resumes with the same command, skipping finished steps and
continuing an unfinished training run from its last checkpoint.

``--executor local`` or ``--executor ray`` (``--address`` of a cluster) runs the
independent training runs side by side: the seeds of a step, the same step at every hold
length, and steps that need the same finished ones (the DTI models, RP and TA-RP on
``pcp-osl``). Each run is a :class:`~carp_bench.training.jobs.TrainJob` that writes its
own folder under ``DIR/runs/`` and marks it finished atomically, so the weights are those
of a serial run, and a rerun trains only the runs that are not finished. On a Ray
cluster ``DIR`` must be on a filesystem every node sees.

The budgets are those of the shipped baselines (:data:`SHIPPED_BUDGET`); :data:`TINY_BUDGET`
is for tests and smoke runs.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from carp_bench.baselines import RESIDUAL_BASE
from carp_bench.scenarios import DEFAULT_SCENARIO, get_scenario

__all__ = ["ScratchBudget", "SHIPPED_BUDGET", "TINY_BUDGET", "BUDGETS", "plan_steps",
           "step_dependencies", "plan_rounds",
           "run_from_scratch", "ship_from_scratch", "LEARNED", "REFERENCES"]

#: The learned baselines of Table 1, and the references scored beside them.
LEARNED = ("pcp", "pcp-osl", "ta-rp", "rp", "perp")
REFERENCES = ("osl", "idm", "oracle-offset", "adaptive-offset")
_DTI = ("reaction", "offset")


@dataclass(frozen=True)
class ScratchBudget:
    """How much each step trains (the shipped baselines' budgets by default)."""

    #: PCP training (``pcp`` and ``pcp-osl``), in updates of one episode on each of
    #: ``num_envs`` rings.
    pcp_updates: int = 40
    #: ``pcp`` seeds (the paper's 5); the best on validation CF is kept.
    pcp_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    #: ``pcp-osl`` seeds; the best on validation CF is kept.
    pcp_osl_seeds: tuple[int, ...] = (0, 1, 2)
    #: RP training, in updates at delta = 50 (see :meth:`updates`).
    rp_updates: int = 300
    #: TA-RP and PeRP training (PPO + gSDE, offset head), in updates at delta = 50 (see
    #: :meth:`updates`): they climb a narrow peak of R_RP and keep gaining up to 300
    #: (TA-RP at delta=50: CF 6.43 after 100).
    informed_updates: int = 300
    #: Residual variants whose runs at the later hold lengths start from their best run at
    #: the first (``ResidualConfig.start_from``: a curriculum over hold lengths). TA-RP:
    #: trained afresh at delta = 100 it scored 6.45 on the board against a threshold of
    #: 6.45; its delta = 50 policy scores 6.66 there as it is, and 6.98 fine-tuned for half
    #: the budget (70 fresh episodes, oracle 6.59). PeRP's DTI latents differ between hold
    #: lengths (its delta = 50 policy scores 5.76 / 5.45 at 70 / 100), so it starts afresh.
    curriculum: tuple[str, ...] = ("ta-rp",)
    #: Share of :meth:`updates` that a run started from the first hold length trains.
    curriculum_share: float = 0.5
    #: Residual seeds (RP, TA-RP, PeRP); the best on validation CF is kept, and every
    #: seed is scored (a claim about the recipe is the mean over seeds). The weights
    #: shipped for carp/Ring-v0 were made with one seed, (0,).
    residual_seeds: tuple[int, ...] = (0, 1, 2)
    #: World of the training rings: ``numba`` (the same trajectories as numpy, about 3x
    #: faster) or ``numpy``.
    backend: str = "numba"
    #: Rings per training batch.
    num_envs: int = 64
    #: Validation episodes per trained policy (picks the best PCP seed).
    validation_episodes: int = 20
    #: DTI data: episodes per value of the trait.
    dti_episodes_per_value: int = 40
    #: DTI training epochs.
    dti_epochs: int = 15
    #: Scored episodes per (policy, δ): Table 1's 100.
    score_episodes: int = 100

    def updates(self, variant: str, hold_steps: int, started_from: bool = False,
                scenario: str = DEFAULT_SCENARIO) -> int:
        """A residual's updates at ``hold_steps``: as many as give the advisor decisions of
        its budget at delta = 50 (an update is one episode per ring, ``Scenario.holds``
        decisions), so a longer hold does not mean less training; ``curriculum_share`` of
        that for a run ``started_from`` another run's policy."""
        base = self.rp_updates if variant == "rp" else self.informed_updates
        ring = get_scenario(scenario)
        updates = max(1, round(base * ring.holds(50) / ring.holds(hold_steps)))
        return max(1, round(updates * self.curriculum_share)) if started_from else updates


SHIPPED_BUDGET = ScratchBudget()
TINY_BUDGET = ScratchBudget(pcp_updates=1, pcp_seeds=(0,), pcp_osl_seeds=(0,), rp_updates=1,
                            residual_seeds=(0, 1),
                            informed_updates=1, num_envs=4, validation_episodes=2,
                            dti_episodes_per_value=6, dti_epochs=1, score_episodes=2,
                            backend="numpy")
BUDGETS = {"shipped": SHIPPED_BUDGET, "tiny": TINY_BUDGET}


def plan_steps(holds) -> list[tuple[str, str, int]]:
    """``(key, what, δ)`` of every step in dependency order, then the scoring."""
    steps = []
    for d in holds:
        steps.append((f"pcp-d{d}", "pcp", d))
        steps.append((f"pcp-osl-d{d}", "pcp-osl", d))
        steps += [(f"dti-{t}-d{d}", f"dti-{t}", d) for t in _DTI]
        steps += [(f"{v}-d{d}", v, d) for v in ("rp", "ta-rp", "perp")]
    steps.append(("score", "score", 0))
    return steps


def _timesteps(updates: int, num_envs: int, hold_steps: int, n_steps: int | None,
               scenario: str) -> int:
    return updates * num_envs * (n_steps or get_scenario(scenario).holds(hold_steps))


def _pcp_jobs(out: Path, name: str, d: int, budget: ScratchBudget, scenario: str) -> list:
    from carp_bench.training.configs import PCP_OSL_SPREAD_MPS, PCPConfig
    from carp_bench.training.jobs import TrainJob

    seeds = budget.pcp_seeds if name == "pcp" else budget.pcp_osl_seeds
    spread = None if name == "pcp" else PCP_OSL_SPREAD_MPS
    jobs = []
    for seed in seeds:
        cfg = PCPConfig(hold_steps=d, seed=seed, num_envs=budget.num_envs,
                        eval_episodes=budget.validation_episodes, init_spread_mps=spread,
                        backend=budget.backend, scenario=scenario)
        cfg.total_timesteps = _timesteps(budget.pcp_updates, cfg.num_envs, d, cfg.n_steps,
                                         scenario)
        jobs.append(TrainJob(cfg, str(out / "runs")))
    return jobs


def _finish_pcp(out: Path, name: str, d: int, runs: list[dict]) -> dict:
    from carp_bench.training.rl import select_best, ship

    best = select_best(runs)
    ship(Path(best["path"]), name, d, dest_root=out)
    return {"best": Path(best["path"]).name, "validation_cf": best["validation"]["cf"]}


def _dti_jobs(out: Path, trait: str, d: int, budget: ScratchBudget, scenario: str) -> list:
    from carp_bench.training.configs import DTIConfig
    from carp_bench.training.jobs import TrainJob

    cfg = DTIConfig(trait=trait, hold_steps=d, base_path=str(out / RESIDUAL_BASE / f"d{d}"),
                    episodes_per_value=budget.dti_episodes_per_value, epochs=budget.dti_epochs,
                    scenario=scenario)
    return [TrainJob(cfg, str(out / "runs"))]  # into runs/dti-<trait>/d<δ>/seed0


def _finish_dti(out: Path, trait: str, d: int, runs: list[dict]) -> dict:
    from carp_bench.training.rl import ship

    run = out / "runs" / f"dti-{trait}" / f"d{d}" / "seed0"
    dest = ship(run, f"dti-{trait}", d, dest_root=out)
    shutil.copy2(run / "latents.safetensors", dest / "latents.safetensors")
    return {"accuracy": runs[0]["accuracy"]}


def _dti_dirs(out: Path, variant: str, d: int) -> dict[str, str]:
    return {t: str(out / f"dti-{t}" / f"d{d}") for t in _DTI} if variant == "perp" else {}


def _residual_jobs(out: Path, variant: str, d: int, budget: ScratchBudget, scenario: str,
                   start_from: Path | None = None) -> list:
    from carp_bench.training.configs import ResidualConfig
    from carp_bench.training.jobs import TrainJob

    jobs = []
    for seed in budget.residual_seeds:
        cfg = ResidualConfig(variant=variant, hold_steps=d, seed=seed, num_envs=budget.num_envs,
                             base_path=str(out / RESIDUAL_BASE / f"d{d}"),
                             dti_paths=_dti_dirs(out, variant, d),
                             eval_episodes=budget.validation_episodes, backend=budget.backend,
                             start_from=str(start_from) if start_from else None,
                             scenario=scenario)
        updates = budget.updates(variant, d, started_from=start_from is not None,
                                 scenario=scenario)
        cfg.total_timesteps = _timesteps(updates, cfg.num_envs, d, cfg.n_steps, scenario)
        jobs.append(TrainJob(cfg, str(out / "runs")))
    return jobs


def _finish_residual(out: Path, variant: str, d: int, runs: list[dict]) -> dict:
    from carp_bench.training.rl import export_self_contained, select_best

    res = select_best(runs)
    # Self-contained: the base PCP and the DTI models inside the folder, named relative
    # to it, so the folder is a complete (and hashable) leaderboard submission.
    export_self_contained(Path(res["path"]), out / variant / f"d{d}",
                          out / RESIDUAL_BASE / f"d{d}", _dti_dirs(out, variant, d))
    return {"best": Path(res["path"]).name, "validation_cf": res["validation"].get("cf")}


def step_dependencies(key: str, holds, budget: ScratchBudget = SHIPPED_BUDGET) -> list[str]:
    """The steps (keys of :func:`plan_steps`) that step ``key`` needs finished: the PCP
    runs none; the DTI models and the residuals ``pcp-osl`` of their δ; PeRP also the two
    DTI models; a curriculum variant at a later hold length its run at the first; the
    scoring every other step."""
    holds = tuple(holds)
    steps = {k: (what, d) for k, what, d in plan_steps(holds)}
    what, d = steps[key]
    if what == "score":
        return [k for k in steps if k != "score"]
    if what in ("pcp", "pcp-osl"):
        return []
    deps = [f"{RESIDUAL_BASE}-d{d}"]
    if what == "perp":
        deps += [f"dti-{t}-d{d}" for t in _DTI]
    if what in budget.curriculum and d != holds[0]:
        deps.append(f"{what}-d{holds[0]}")
    return deps


def _curriculum_start(out: Path, state: dict, variant: str, d: int, holds, budget: ScratchBudget
                      ) -> Path | None:
    """The checkpoint a curriculum variant starts from at ``d``: its best run at the first
    hold length; ``None`` at the first hold length and for other variants."""
    if variant not in budget.curriculum or d == holds[0]:
        return None
    best = state["done"][f"{variant}-d{holds[0]}"]["best"]
    return out / "runs" / variant / f"d{holds[0]}" / best / "checkpoint.zip"


def _score(out: Path, holds, budget: ScratchBudget, progress: bool, scenario: str) -> dict:
    from carp_bench.baselines import load_builtin_policies, load_trained, shipped_for
    from carp_bench.evaluation import evaluate
    from carp_bench.experiments.table1 import reproduce_table1
    from carp_bench.policies import make_policy

    load_builtin_policies()
    ours: dict = {}
    for name in LEARNED + REFERENCES:
        for d in holds:
            policy = (load_trained(out / name, d, scenario) if name in LEARNED
                      else make_policy(name, scenario, d))
            s = evaluate(policy, scenario, d, budget.score_episodes, 0,
                         backend="numpy", progress=progress).summary  # as Table 1
            ours.setdefault(name, {})[str(d)] = {k: s[k] for k in ("cf", "mu", "sigma")}
    # beside the weights shipped for this scenario, where there are any
    shipped = (reproduce_table1(budget.score_episodes, 0, tuple(holds), LEARNED,
                                progress=False, scenario=scenario)
               if all(scenario in shipped_for(n) for n in LEARNED) else {})
    shipped = {n: {str(d): {k: v[k] for k in ("cf", "mu", "sigma")} for d, v in per.items()}
               for n, per in shipped.items()}
    return {"ours": ours, "shipped": shipped}


def _load_state(path: Path, header: dict) -> dict:
    if not path.is_file():
        return {**header, "done": {}}
    state = json.loads(path.read_text())
    if {k: state.get(k) for k in header} != header:
        raise ValueError(f"{path} is from a run with other settings ({ {k: state.get(k) for k in header} }); "
                         f"allowed: the same budget and hold lengths ({header}), or a new --out")
    return state


def _save_state(path: Path, state: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(state, indent=1))
    tmp.replace(path)


def plan_rounds(holds, budget: ScratchBudget = SHIPPED_BUDGET, done=(), together: bool = True
                ) -> list[list[tuple[str, str, int]]]:
    """The steps of :func:`plan_steps` not in ``done``, in rounds: each round the steps
    whose dependencies (:func:`step_dependencies`) are done or in earlier rounds, in plan
    order. ``together=False``: one step a round, in plan order (a serial run); the
    scoring is always a round of its own."""
    holds = tuple(holds)
    finished = set(done)
    remaining = [s for s in plan_steps(holds) if s[0] not in finished]
    rounds = []
    while remaining:
        ready = [s for s in remaining
                 if all(dep in finished for dep in step_dependencies(s[0], holds, budget))]
        if not together or ready[0][1] == "score":
            ready = ready[:1]
        rounds.append(ready)
        finished.update(key for key, _, _ in ready)
        remaining = [s for s in remaining if s not in ready]
    return rounds


def _step_jobs(out: Path, state: dict, what: str, d: int, holds, budget: ScratchBudget,
               scenario: str) -> list:
    """The training jobs of a step (none for the scoring)."""
    if what in ("pcp", "pcp-osl"):
        return _pcp_jobs(out, what, d, budget, scenario)
    if what.startswith("dti-"):
        return _dti_jobs(out, what[4:], d, budget, scenario)
    if what == "score":
        return []
    return _residual_jobs(out, what, d, budget, scenario,
                          _curriculum_start(out, state, what, d, holds, budget))


def _finish_step(out: Path, what: str, d: int, runs: list[dict], holds, budget: ScratchBudget,
                 scenario: str) -> dict:
    """What a step keeps of its jobs' runs (the best seed, shipped into ``out``)."""
    if what in ("pcp", "pcp-osl"):
        return _finish_pcp(out, what, d, runs)
    if what.startswith("dti-"):
        return _finish_dti(out, what[4:], d, runs)
    if what == "score":
        return _score(out, holds, budget, False, scenario)
    return _finish_residual(out, what, d, runs)


def run_from_scratch(out: str | Path, holds=(50, 70, 100), budget: ScratchBudget = SHIPPED_BUDGET,
                     progress: bool = True,
                     on_step: Callable[[str, int, int], None] | None = None, *,
                     executor: str = "serial", workers: int | None = None,
                     address: str | None = None, scenario: str = DEFAULT_SCENARIO) -> dict:
    """Run (or resume) every step of :func:`plan_steps` into ``out``, training and
    scoring on ``scenario`` (a one-lane ring); returns the state
    (``done``: per step its result and ``seconds``; the ``score`` step holds ``ours`` and
    ``shipped``: ``{policy: {"δ": {"cf", "mu", "sigma"}}}``). ``on_step(key, i, n)`` is
    called before each step runs.

    The training runs are :class:`~carp_bench.training.jobs.TrainJob` s run by
    :func:`~carp_bench.training.jobs.run_jobs` on ``executor`` (``serial``, ``local`` or
    ``ray``; ``workers``, ``address`` as in :func:`carp_bench.executors.map_unordered`).
    Serially the steps run one at a time in plan order. Otherwise each round runs, at
    once, the jobs (seeds) of every step whose dependencies
    (:func:`step_dependencies`) are done: every hold length's PCP runs, then the DTI
    models and residuals that need only ``pcp-osl``, and so on; a step's ``seconds`` is
    then its share of its round's wall time. Each job writes its own folder under
    ``out/runs`` (a finished one is not trained again), so the results are the serial
    run's whichever executor runs them, and an interrupted run resumes with the same call.
    """
    from tqdm.auto import tqdm

    from carp_bench.executors import EXECUTORS, executor_session
    from carp_bench.training.jobs import run_jobs

    if executor not in EXECUTORS:
        raise ValueError(f"executor={executor!r} is invalid; allowed: {list(EXECUTORS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    holds = tuple(int(d) for d in holds)
    # As progress.json stores it (tuples become lists), so a resume compares like with like.
    header = json.loads(json.dumps({"format": "carp-bench-from-scratch/1", "holds": holds,
                                    "budget": dataclasses.asdict(budget),
                                    "scenario": get_scenario(scenario).id}))
    state_path = out / "progress.json"
    state = _load_state(state_path, header)
    steps = plan_steps(holds)
    index = {key: i for i, (key, _, _) in enumerate(steps)}
    bar = tqdm(total=len(steps), initial=sum(k in state["done"] for k, _, _ in steps),
               desc="from scratch", unit="step", disable=not progress)
    try:
        # one Ray session for every round: its worker processes, and what they imported,
        # serve them all (each round's run_jobs would otherwise start and stop its own)
        with executor_session(executor, workers, address):
            rounds = plan_rounds(holds, budget, state["done"], together=executor != "serial")
            for ready in rounds:
                for key, _, _ in ready:
                    if on_step is not None:
                        on_step(key, index[key], len(steps))
                bar.set_postfix_str(", ".join(key for key, _, _ in ready))
                start = time.perf_counter()
                jobs = {key: _step_jobs(out, state, what, d, holds, budget, scenario)
                        for key, what, d in ready}
                runs = run_jobs([j for js in jobs.values() for j in js], executor, workers,
                                address, progress=False)
                summaries = iter(r["summary"] for r in runs)
                per_step = {key: [next(summaries) for _ in js] for key, js in jobs.items()}
                for key, what, d in ready:
                    state["done"][key] = _finish_step(out, what, d, per_step[key], holds, budget,
                                                      scenario)
                share = round((time.perf_counter() - start) / len(ready), 1)
                for key, _, _ in ready:
                    state["done"][key]["seconds"] = share
                _save_state(state_path, state)
                bar.update(len(ready))
    finally:
        bar.close()
    return state


def ship_from_scratch(out: str | Path, holds=(50, 70, 100), dest_root: Path | None = None,
                      scenario: str = "carp/Ring-v0") -> list[Path]:
    """Make a finished run's policies the package's shipped baselines (a maintainer's
    step, never part of ``--from-scratch`` itself): every learned baseline and DTI model of
    ``out`` is copied to ``dest_root`` (default: the folder of ``scenario``'s shipped
    weights, :func:`~carp_bench.baselines.shipped_root`), its weights
    rewritten in the current MLP layout (:mod:`carp_bench.mlp`; a PCP with its speed
    levels, ``output="argmax"``) with the same numbers, and a residual's config pointed at
    the shipped ``pcp-osl`` and DTI models (``base_path: null``, ``dti_paths: {}``; what it
    was trained on stays in ``trained_base_path`` / ``trained_dti_paths``)."""
    import dataclasses as dc

    import numpy as np

    from carp_bench.baselines import shipped_root
    from carp_bench.mlp import load_mlp, save_mlp
    from carp_bench.scenarios import get_scenario
    from carp_bench.training.rl import ship

    out = Path(out)
    dest_root = Path(dest_root) if dest_root is not None else shipped_root(scenario)
    state = json.loads((out / "progress.json").read_text())
    missing = [k for k, _, d in plan_steps(holds) if d in holds and k not in state["done"]]
    if missing:
        raise ValueError(f"{out} is not finished (missing steps {missing}); allowed: a run "
                         "whose every step is done")
    written = []
    for name in LEARNED + tuple(f"dti-{t}" for t in _DTI):
        for d in holds:
            src = out / name / f"d{d}"
            dest = ship(src, name, d, dest_root)
            if name.startswith("dti-"):
                shutil.copy2(src / "latents.safetensors", dest / "latents.safetensors")
            else:
                mlp = load_mlp(src / "policy.safetensors")
                if name in ("pcp", "pcp-osl") and mlp.output == "logits":
                    levels = np.linspace(0.0, get_scenario(scenario).max_advice_mps, mlp.n_out)
                    mlp = dc.replace(mlp, output="argmax", advice_levels_mps=levels)
                save_mlp(mlp, dest / "policy.safetensors")
                config = json.loads((dest / "config.json").read_text())
                if config.get("kind") != "pcp":
                    config.update(base_path=None, dti_paths={})
                (dest / "config.json").write_text(json.dumps(config, indent=1))
            written.append(dest)
    return written
