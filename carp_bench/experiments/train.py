"""``carp-bench train`` from Python: train a learned baseline (PCP, RP, TA-RP, PeRP) or the
DTI models at one or more hold lengths and seeds, each run an independent
:class:`~carp_bench.training.jobs.TrainJob` on any executor.

Example::

    from carp_bench.experiments.train import train
    report = train("pcp", hold_steps=[50, 100], seeds=[0, 1], updates=40, executor="ray",
                   resume=True)
    for (road, hold), best in report.best.items():
        print(road, hold, best["path"], best["validation"]["cf"]["mean"])

The default budget is the shipped baselines' (:data:`~carp_bench.experiments.from_scratch.SHIPPED_BUDGET`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from carp_bench.scenarios import DEFAULT_SCENARIO
from carp_bench.validation import distinct, positive_int
from carp_bench.world import DEFAULT_BACKEND

__all__ = ["WHAT", "TrainReport", "train", "train_jobs"]

#: What ``train`` trains.
WHAT = ("pcp", "pcp-osl", "rp", "ta-rp", "perp", "dti")


@dataclass(frozen=True)
class TrainReport:
    """What :func:`train` did. ``jobs``: its :class:`~carp_bench.training.jobs.TrainJob` s,
    in (road, hold length, trait, seed) order; ``runs``: one entry per job, as
    :func:`~carp_bench.training.jobs.run_job` returns it (``key``, ``path``, ``ran``: false
    for a run found finished, ``summary``: the trainer's); ``best``: per ``(scenario id,
    hold length)``, the summary of the run with the best validation CF (RL only); ``shipped`` and
    ``exported``: the folders written into the package's baselines and under ``out``."""

    what: str
    jobs: tuple
    runs: tuple[dict, ...]
    best: dict
    shipped: tuple[Path, ...] = ()
    exported: tuple[Path, ...] = ()


def _shipped_updates(what: str, hold_steps: int, started_from: bool) -> int:
    """The shipped baselines' training budget, in updates, of ``what`` at ``hold_steps``
    (a share of it for a run ``started_from`` another run's policy, as in the curriculum)."""
    from carp_bench.experiments.from_scratch import SHIPPED_BUDGET

    if what in ("pcp", "pcp-osl"):
        return SHIPPED_BUDGET.pcp_updates
    return SHIPPED_BUDGET.updates(what, hold_steps, started_from)


def _roads(scenario) -> dict:
    """``{scenario id: scenario as given}`` of ``scenario`` (an id, a Scenario, or a list
    of either; a Scenario travels to the workers as it is, registered or not)."""
    from carp_bench.scenarios import get_scenario

    many = scenario if isinstance(scenario, (list, tuple)) else [scenario]
    if not many:
        raise ValueError(f"scenario={scenario!r} is invalid; allowed: one or more scenario ids")
    ids = distinct([get_scenario(s).id for s in many], "scenario", "scenario")
    return dict(zip(ids, many))


def _road(job) -> str:
    from carp_bench.scenarios import get_scenario

    return get_scenario(job.config.scenario).id


def _per_road(folder, road: str, roads: dict) -> Path:
    """``folder``, or ``folder/<scenario id>`` when there are several roads."""
    return Path(folder) / road if len(roads) > 1 else Path(folder)


def _given(**options) -> dict:
    """The options given (not None): the others keep the config's default (which checks
    them: 0 is refused, not read as "the default")."""
    return {k: v for k, v in options.items() if v is not None}


def train_jobs(what: str, hold_steps: Sequence[int] = (50,), seeds: Sequence[int] = (0,), *,
               scenario: str | Sequence[str] = DEFAULT_SCENARIO, updates: int | None = None,
               timesteps: int | None = None, num_envs: int | None = None,
               algo: str | None = None, backend: str = DEFAULT_BACKEND,
               base: str | None = None, reward: str = "rp",
               start_from: str | None = None, trait: str = "both", epochs: int | None = None,
               episodes_per_value: int | None = None, run_dir: str | Path = "runs",
               resume: bool = False, tensorboard: bool = False,
               train_num_advised: int | None = None,
               log_std_init: float | None = None) -> list:
    """The :class:`~carp_bench.training.jobs.TrainJob` s of :func:`train` (arguments as
    there), in (road, hold length, trait, seed) order."""
    from carp_bench.scenarios import get_scenario
    from carp_bench.training.configs import PCP_OSL_SPREAD_MPS, DTIConfig, PCPConfig, ResidualConfig
    from carp_bench.training.jobs import TrainJob

    if what not in WHAT:
        raise ValueError(f"what={what!r} is invalid; allowed: {list(WHAT)}")
    roads = _roads(scenario)
    positive_int(updates, "updates", none_means="(the shipped recipe's budget)")
    positive_int(timesteps, "timesteps", none_means="(from updates)")
    if not hold_steps or not seeds:
        raise ValueError("hold_steps and seeds need one value or more each")
    distinct(hold_steps, "hold_steps", "hold length")  # two jobs of one would share a folder
    distinct(seeds, "seeds", "seed")
    jobs = []
    for road, hold in ((road, hold) for road in roads for hold in hold_steps):
        root = str(_per_road(run_dir, road, roads))
        given = roads[road]
        if what == "dti":
            if trait not in ("reaction", "offset", "both"):
                raise ValueError(f"trait={trait!r} is invalid; allowed: ['reaction', 'offset', "
                                 "'both']")
            if len(roads) > 1:
                raise ValueError(f"dti trains on one scenario's DTI data (got --scenario "
                                 f"{' '.join(roads)}); allowed: one scenario")
            for t in (["reaction", "offset"] if trait == "both" else [trait]):
                for seed in seeds:
                    cfg = DTIConfig(trait=t, hold_steps=hold, seed=seed, base_path=base,
                                    scenario=given,
                                    **_given(epochs=epochs, episodes_per_value=episodes_per_value))
                    jobs.append(TrainJob(cfg, root, resume=resume))
            continue
        for seed in seeds:
            kw = dict(hold_steps=hold, seed=seed, backend=backend, scenario=given,
                      **_given(num_envs=num_envs, algo=algo))
            if what == "pcp":
                cfg = PCPConfig(**kw)
            elif what == "pcp-osl":
                cfg = PCPConfig(init_spread_mps=PCP_OSL_SPREAD_MPS, **kw)
            else:
                cfg = ResidualConfig(variant=what, base_path=base, start_from=start_from,
                                     reward=reward, train_num_advised=train_num_advised,
                                     log_std_init=log_std_init, **kw)
            sc = get_scenario(cfg.scenario)
            holds = cfg.n_steps or sc.holds(cfg.hold_steps)
            n = updates if updates is not None else _shipped_updates(what, cfg.hold_steps, start_from is not None)
            # an update is one episode of every entry: every advised vehicle of every ring
            k = getattr(cfg, "train_num_advised", None) or sc.num_advised
            cfg.total_timesteps = (timesteps if timesteps is not None
                                   else n * cfg.num_envs * k * holds)
            jobs.append(TrainJob(cfg, root, resume=resume, tensorboard=tensorboard))
    return jobs


def train(what: str, hold_steps: Sequence[int] = (50,), seeds: Sequence[int] = (0,), *,
          scenario: str | Sequence[str] = DEFAULT_SCENARIO, updates: int | None = None,
          timesteps: int | None = None, num_envs: int | None = None, algo: str | None = None,
          backend: str = DEFAULT_BACKEND, base: str | None = None, reward: str = "rp",
          start_from: str | None = None,
          trait: str = "both", epochs: int | None = None, episodes_per_value: int | None = None,
          run_dir: str | Path = "runs", resume: bool = False, tensorboard: bool = False,
          ship: bool = False, out: str | Path | None = None, executor: str = "serial",
          workers: int | None = None, address: str | None = None,
          progress: bool = True, train_num_advised: int | None = None,
          log_std_init: float | None = None, base_speed: float | None = None) -> TrainReport:
    """What ``carp-bench train WHAT`` does: one run per road (``scenario``: an id or
    several), hold length and seed (and, for ``dti``, per ``trait``: ``reaction``,
    ``offset`` or ``both``) into ``run_dir/<name>/d<δ>/seed<k>/`` (with several roads,
    ``run_dir/<scenario id>/<name>/...``), on ``executor`` (``serial``, ``local``, ``ray``;
    ``workers``, ``address`` as in :func:`carp_bench.executors.map_unordered`), with the
    same weights on each.

    RL budget: ``timesteps`` (holds, summed over rings) or ``updates`` (of one episode
    per ring; default the shipped baselines' for the δ, a share of it with
    ``start_from``). ``base`` is the base PCP's folder of a residual or of the DTI data
    (default the shipped ``pcp-osl`` of the road, or of ``carp/Ring-v0`` on a road without
    shipped weights: :func:`~carp_bench.baselines.weights_scenario`); ``base_speed`` [m/s], instead of ``base``, makes a
    residual's base constant advice of that speed (a one-level PCP written to
    ``run_dir/bases/``, :func:`~carp_bench.baselines.write_constant_base`; one base for
    every road, so the speed must lie in every road's advice range, else ``ValueError``
    before anything trains);
    ``train_num_advised`` the advised vehicles of a residual's training rings (default
    the scenario's) and ``log_std_init`` its initial exploration (default the variant's
    recipe); ``start_from`` the ``checkpoint.zip`` a residual starts from. ``resume``: a
    run that finished with the same config is not trained again, an interrupted one
    continues from its checkpoint (without it every run starts afresh).

    Afterwards, per road and hold length: the best seed on validation CF is chosen (RL);
    ``ship`` copies it (every DTI model) into the package's shipped baselines
    (carp/Ring-v0 only; one seed for ``dti``); ``out`` also writes it as a
    self-contained folder ``out/d<δ>/`` (``out/<scenario id>/d<δ>/`` with several roads;
    RL), what a ``trained`` submission takes.
    """
    import shutil

    from carp_bench.baselines import SHIPPED_SCENARIO
    from carp_bench.training.jobs import run_jobs
    from carp_bench.training.rl import export_self_contained, select_best
    from carp_bench.training.rl import ship as ship_run

    roads = _roads(scenario)
    if ship and list(roads) != [SHIPPED_SCENARIO]:
        raise ValueError(f"--ship is for {SHIPPED_SCENARIO} only (got --scenario "
                         f"{' '.join(roads)}); use --out DIR for a trained folder")
    if ship and what == "dti" and len(seeds) > 1:
        raise ValueError(f"--ship of dti takes one seed (got {list(seeds)}); allowed: --seed K")
    if base_speed is not None:  # the residual's base: constant advice (a one-level PCP)
        if base is not None or what not in ("rp", "ta-rp", "perp"):
            raise ValueError(f"base_speed={base_speed!r} is invalid for {what}"
                             f"{' with a base folder' if base is not None else ''}; allowed: "
                             "a base speed for rp, ta-rp and perp, without a base folder")
        from carp_bench.baselines import constant_pcp, write_constant_base

        for given in roads.values():  # one base serves every road: in each one's range
            constant_pcp(base_speed, given)
        base = str(write_constant_base(base_speed, next(iter(roads.values())),
                                       Path(run_dir) / "bases"))
    jobs = train_jobs(what, hold_steps, seeds, scenario=scenario, updates=updates,
                      timesteps=timesteps, num_envs=num_envs, algo=algo, backend=backend,
                      base=base, reward=reward, start_from=start_from, trait=trait, epochs=epochs,
                      episodes_per_value=episodes_per_value, run_dir=run_dir, resume=resume,
                      tensorboard=tensorboard, train_num_advised=train_num_advised,
                      log_std_init=log_std_init)
    if out is not None:  # before the training: an export folder must not hold a run
        for job in jobs:
            folder = (_per_road(out, _road(job), roads) / f"d{job.config.hold_steps}").resolve()
            if job.path.resolve().is_relative_to(folder):
                raise ValueError(f"out={str(out)!r} would put the exported folder {folder} "
                                 f"around the run folder {job.path} (its checkpoints, which "
                                 "a submission refuses); allowed: an --out outside "
                                 f"--run-dir {str(run_dir)!r}'s runs, e.g. my-{what}")
    runs = run_jobs(jobs, executor, workers, address, progress=progress)
    best, shipped, exported = {}, [], []
    for job, run in zip(jobs, runs):
        if what == "dti" and ship:
            dest = ship_run(job.path, job.name, job.config.hold_steps)
            shutil.copy2(job.path / "latents.safetensors", dest / "latents.safetensors")
            shipped.append(dest)
    if what != "dti":
        for road, hold in ((road, hold) for road in roads for hold in hold_steps):
            chosen = select_best([r["summary"] for j, r in zip(jobs, runs)
                                  if (_road(j), j.config.hold_steps) == (road, hold)])
            best[road, hold] = chosen
            if ship:
                shipped.append(ship_run(Path(chosen["path"]), what, hold))
            if out is not None:
                exported.append(export_self_contained(
                    Path(chosen["path"]), _per_road(out, road, roads) / f"d{hold}",
                    Path(base) if base else None))
    return TrainReport(what, tuple(jobs), tuple(runs), best, tuple(shipped), tuple(exported))
