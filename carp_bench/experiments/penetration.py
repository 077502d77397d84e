"""Penetration-rate experiments: many advised vehicles, one sweep, a CSV and a plot.

``carp-bench penetration --policy rp,osl,idm --rates 0.025,0.05,0.1,0.25,0.5,1.0
--hold-steps 50 --episodes 20 --out DIR`` runs, for every policy and rate, ``episodes``
episodes in which ``round(rate x N)`` vehicles (at least one, placed as ``--placement``)
each get the single-vehicle policy's advice for their own vehicle and have their own
simulated driver (traits sampled per driver). ``idm`` gives no advice, so its curve is
the unadvised ring. The same episode seeds are used for every policy and rate.

Figures per episode: all vehicles' mean speed, speed spread across vehicles and time
(the std of all vehicles' speeds over the horizon), the mean ego CF over the advised
vehicles, collisions, and with the SUMO backend fuel per km. The CSV has one row per
(policy, rate) with the mean and a 95 % bootstrap confidence interval of the mean
(2000 resamples, seeded) of each figure; ``episodes.csv`` has every episode.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from carp_bench.scenarios import DEFAULT_SCENARIO, Scenario
from carp_bench.world import DEFAULT_BACKEND, backend_class

__all__ = ["PenetrationTask", "run_penetration_task", "penetration_sweep",
           "penetration_tasks", "run_sweep_tasks", "summarise_sweep", "sweep_columns",
           "write_csv", "plot_sweep", "sweep_figure", "rate_ticks", "figures", "FIGURES",
           "PenetrationRun", "run_penetration", "format_sweep"]


def figures(measures_emissions: bool = False) -> dict[str, str]:
    """The per-episode figures the sweep reports, key -> label (labels from the metrics
    table, :data:`carp_bench.scoring.metrics.METRICS`); fuel per km where the backend
    ``measures_emissions``."""
    from carp_bench.scoring.metrics import metric

    out = {"system_mean_speed_mps": metric("system_mean_speed_mps").label,
           "system_speed_std_mps": metric("system_speed_std_mps").label,
           "ego_cf_mean": f"{metric('cf').label}, mean over the advised vehicles",
           "collisions": f"{metric('collided').label} per episode"}
    if measures_emissions:
        out["system_fuel_per_km_mg"] = metric("system_fuel_per_km_mg").label
    return out


#: The figures on a backend without an emission model.
FIGURES = figures()


@dataclass(frozen=True)
class PenetrationTask:
    """A chunk of episodes of one (policy, rate); plain data, so any executor can run it.

    ``scenario`` is the scenario itself (so a worker runs it whether or not it has it
    registered: a user's or a test's own scenario) or a registered id; ``options`` are
    the policy's ``make_policy`` options as ``(name, value)`` pairs."""

    policy: str
    scenario: Scenario | str
    hold_steps: int
    rate: float
    placement: str
    seeds: tuple[int, ...]
    first_episode: int
    backend: str = DEFAULT_BACKEND
    options: tuple[tuple[str, object], ...] = ()


def run_penetration_task(task: PenetrationTask) -> list[dict]:
    """Run one task through :func:`carp_bench.runner.run_episodes`; one record per episode
    (``status`` ``"failed"`` with the ``reason`` when the policy or the simulator failed)."""
    from carp_bench.baselines import load_builtin_policies
    from carp_bench.envs.placement import resolve_num_advised
    from carp_bench.policies import make_policy
    from carp_bench.runner import EpisodeSpec, run_episodes
    from carp_bench.scenarios import get_scenario

    load_builtin_policies()  # a worker process knows the same policies as its parent
    scenario = get_scenario(task.scenario)
    k = resolve_num_advised(None, task.rate, scenario.num_vehicles)
    policy = make_policy(task.policy, scenario, task.hold_steps, **dict(task.options))
    specs = [EpisodeSpec(task.first_episode + i, int(seed)) for i, seed in enumerate(task.seeds)]
    records = []
    for run in run_episodes(policy, scenario, task.hold_steps, specs, num_advised=k,
                            placement=task.placement, backend=task.backend):
        rec = {"policy": task.policy, "rate": task.rate, "num_advised": k,
               "episode": run["episode"], "seed": run["seed"], "hold_steps": task.hold_steps,
               "placement": task.placement, "backend": task.backend, "status": run["status"]}
        if run["status"] != "ok":
            rec["reason"] = run["reason"]
            records.append(rec)
            continue
        egos = run.get("advised", [run])
        rec.update({"system_mean_speed_mps": run["system_mean_speed_mps"],
                    "system_speed_std_mps": run["system_speed_std_mps"],
                    "system_speed_spread_mps": run["system_speed_spread_mps"],
                    "ego_cf_mean": float(np.mean([e["cf"] for e in egos])),
                    "ego_mu_mean": float(np.mean([e["mu"] for e in egos])),
                    "collisions": int(run["collided"])})
        if backend_class(task.backend).measures_emissions:
            rec["system_fuel_per_km_mg"] = run["system_fuel_per_km_mg"]
        records.append(rec)
    return records


def penetration_sweep(policies: Sequence[str], rates: Sequence[float], hold_steps: int = 50,
                      episodes: int = 20, seed: int = 0, scenario: str = DEFAULT_SCENARIO,
                      placement: str = "even", backend: str = DEFAULT_BACKEND,
                      executor: str = "local", workers: int | None = None,
                      address: str | None = None, chunk: int = 10,
                      progress: bool = True,
                      policy_options: Mapping[str, Mapping] | None = None) -> list[dict]:
    """Every policy at every rate; records sorted by (policy, rate, episode).

    ``scenario`` is a registered id or a :class:`~carp_bench.scenarios.Scenario` (the
    tasks carry it, so the workers need not have it registered); ``policy_options`` maps
    a policy name to its ``make_policy`` options, e.g. ``{"perp": {"weights_of":
    "carp/Ring-v0"}}`` to run the ring's shipped weights on another scenario. The tasks
    are :func:`penetration_tasks`'s (every argument checked before any episode runs),
    run by :func:`run_sweep_tasks`."""
    tasks = penetration_tasks(policies, rates, hold_steps, episodes, seed, scenario,
                              placement, backend, chunk, policy_options)
    return run_sweep_tasks(tasks, executor, workers, address, progress)


def penetration_tasks(policies: Sequence[str], rates: Sequence[float], hold_steps: int = 50,
                      episodes: int = 20, seed: int = 0, scenario: str = DEFAULT_SCENARIO,
                      placement: str = "even", backend: str = DEFAULT_BACKEND,
                      chunk: int = 10,
                      policy_options: Mapping[str, Mapping] | None = None
                      ) -> list[PenetrationTask]:
    """The tasks of :func:`penetration_sweep` (arguments as there), ``chunk`` episodes
    each, in (policy, rate, episode) order; a ``ValueError`` for a bad argument."""
    from carp_bench.envs.core import validate_hold_steps
    from carp_bench.envs.placement import PLACEMENTS, resolve_num_advised
    from carp_bench.envs.seeding import episode_seeds
    from carp_bench.scenarios import get_scenario
    from carp_bench.validation import distinct

    sc = get_scenario(scenario)
    validate_hold_steps(hold_steps, sc)
    if placement not in PLACEMENTS:
        raise ValueError(f"placement={placement!r} is invalid; allowed: {list(PLACEMENTS)}")
    for rate in rates:
        resolve_num_advised(None, rate, sc.num_vehicles)  # validates the rate
    if not policies:
        raise ValueError("policies is empty; allowed: one or more policy names")
    distinct([float(r) for r in rates], "rates", "rate")
    distinct(policies, "policies", "policy")
    policy_options = dict(policy_options or {})
    unknown = sorted(set(policy_options) - set(policies))
    if unknown:
        raise ValueError(f"policy_options names {unknown}, not among the policies; allowed: "
                         f"{list(policies)}")
    seeds = episode_seeds(seed, episodes)
    return [PenetrationTask(p, sc, hold_steps, float(r), placement,
                            tuple(seeds[i:i + chunk]), i, backend,
                            tuple(sorted(policy_options.get(p, {}).items())))
            for p in policies for r in rates for i in range(0, len(seeds), chunk)]


def run_sweep_tasks(tasks: Sequence[PenetrationTask], executor: str = "local",
                    workers: int | None = None, address: str | None = None,
                    progress: bool = True) -> list[dict]:
    """Every episode record of ``tasks`` (:func:`penetration_tasks`) run on ``executor``
    (as in :func:`carp_bench.executors.map_unordered`), sorted by (policy, rate,
    episode)."""
    from tqdm.auto import tqdm

    from carp_bench.executors import map_unordered

    records: list[dict] = []
    with tqdm(total=len(tasks) * 1, desc="penetration sweep", unit="task",
              disable=not progress) as bar:
        for result in map_unordered(run_penetration_task, tasks, executor, workers, address):
            records.extend(result)
            bar.update(1)
    records.sort(key=lambda r: (r["policy"], r["rate"], r["episode"]))
    return records


def summarise_sweep(records: Sequence[dict], reps: int = 2000, seed: int = 0) -> list[dict]:
    """One row per (policy, rate): mean and 95 % bootstrap CI of each figure over the
    episodes that did not fail (``failed`` counts the others). A figure of one episode has
    its mean and no CI (no ``_ci_low`` / ``_ci_high``: a blank cell in the CSV, no band in
    the plot), not the zero-width interval a bootstrap of one value gives."""
    from carp_bench.scoring.stats import stratified_bootstrap_ci

    rows = []
    keys = sorted({(r["policy"], r["rate"]) for r in records})
    for policy, rate in keys:
        everyone = [r for r in records if r["policy"] == policy and r["rate"] == rate]
        group = [r for r in everyone if r.get("status", "ok") == "ok"]
        row = {"policy": policy, "rate": rate, "num_advised": everyone[0]["num_advised"],
               "episodes": len(group), "failed": len(everyone) - len(group)}
        if not group:
            rows.append(row)
            continue
        for key in figures(backend_class(group[0]["backend"]).measures_emissions):
            x = np.array([r[key] for r in group], dtype=float)
            row[f"{key}_mean"] = float(x.mean())
            if len(x) > 1:
                row[f"{key}_ci_low"], row[f"{key}_ci_high"] = stratified_bootstrap_ci(
                    x, np.zeros(len(x)), statistic=np.mean, reps=reps, seed=seed)
        rows.append(row)
    return rows


def sweep_columns(measures_emissions: bool = False) -> list[str]:
    """The columns of ``penetration.csv`` (:func:`summarise_sweep`'s keys), the same
    whichever rows have one episode (no CI) or none that did not fail (no figures)."""
    return (["policy", "rate", "num_advised", "episodes", "failed"]
            + [f"{key}_{part}" for key in figures(measures_emissions)
               for part in ("mean", "ci_low", "ci_high")])


def write_csv(rows: Sequence[dict], path: str | Path,
              columns: Sequence[str] | None = None) -> Path:
    """``rows`` as CSV, floats to 6 significant digits; ``columns`` in order (a row's
    missing keys are blank cells), or every key of the rows in their first order."""
    path = Path(path)
    columns = list(columns or dict.fromkeys(k for row in rows for k in row))
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    return path


def plot_sweep(rows: Sequence[dict], path: str | Path, title: str = "") -> Path:
    """A panel per figure against the penetration rate (log axis), mean with 95 % CI
    bands; with the SUMO backend also fuel per km. Written to ``path`` (PNG)."""
    from carp_bench.plots import save_figure

    return save_figure(sweep_figure(rows, title), path, dpi=90)


def sweep_figure(rows: Sequence[dict], title: str = ""):
    """The matplotlib figure of :func:`plot_sweep`. The x ticks are the swept rates,
    written as typed (``0.025``), thinned where they would crowd (:func:`rate_ticks`)."""
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

    from carp_bench.plots import _pyplot

    plt = _pyplot()
    shown = {key: label for key, label in figures(measures_emissions=True).items()
             if any(f"{key}_mean" in r for r in rows)}
    fig, axes = plt.subplots(1, len(shown), figsize=(4.2 * len(shown), 3.6))
    axes = np.atleast_1d(axes)
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    ticks = rate_ticks([r["rate"] for r in rows])
    for ax, (key, label) in zip(axes, shown.items()):
        for policy in policies:
            rs = sorted((r for r in rows if r["policy"] == policy and f"{key}_mean" in r),
                        key=lambda r: r["rate"])  # a (policy, rate) whose episodes all failed has none
            x = np.array([r["rate"] for r in rs])
            y = np.array([r[f"{key}_mean"] for r in rs])
            ax.plot(x, y, marker="o", ms=3, label=policy)
            ax.fill_between(x, [r.get(f"{key}_ci_low", np.nan) for r in rs],
                            [r.get(f"{key}_ci_high", np.nan) for r in rs], alpha=0.2)
        ax.set_xscale("log")
        # the log axis's own labels (3x10^-2, 4x10^-2, ... on minor ticks) overlap for
        # rates within about a decade: label the swept rates instead
        ax.xaxis.set_major_locator(FixedLocator(ticks))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xlabel("penetration rate")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def rate_ticks(rates: Sequence[float], max_ticks: int = 7) -> list[float]:
    """The rates to label on a log axis: every distinct rate, sorted, less those closer
    (in log distance) to the previous label than ``1 / (max_ticks - 1)`` of the span; the
    smallest and the largest are always labelled."""
    values = sorted({float(r) for r in rates})
    if len(values) <= 2:
        return values
    logs = np.log10(values)
    gap = (logs[-1] - logs[0]) / (max_ticks - 1)
    kept = [0]
    for i in range(1, len(values)):
        if logs[i] - logs[kept[-1]] >= gap - 1e-9:
            kept.append(i)
    last = len(values) - 1
    if kept[-1] != last:  # the largest replaces a label too close to it
        if len(kept) > 1 and logs[last] - logs[kept[-1]] < gap:
            kept[-1] = last
        else:
            kept.append(last)
    return [values[i] for i in kept]


@dataclass(frozen=True)
class PenetrationRun:
    """What :func:`run_penetration` did: every episode's record, one summary row per
    (policy, rate) (:func:`summarise_sweep`) and the files written."""

    records: list
    rows: list
    csv: Path
    episodes_csv: Path
    png: Path


def run_penetration(policies: Sequence[str], rates: Sequence[float], out: str | Path,
                    hold_steps: int = 50, episodes: int = 20, seed: int = 0,
                    scenario: str = DEFAULT_SCENARIO, placement: str = "even",
                    backend: str = DEFAULT_BACKEND, executor: str = "local",
                    workers: int | None = None,
                    address: str | None = None, progress: bool = True) -> PenetrationRun:
    """What ``carp-bench penetration`` does: :func:`penetration_sweep` (arguments as
    there), then ``out/episodes.csv`` (every episode), ``out/penetration.csv`` (the
    summary rows) and ``out/penetration.png`` (:func:`plot_sweep`). The plot needs the
    ``viz`` extra: without it, :class:`~carp_bench.extras.MissingExtraError` before any
    episode runs."""
    from carp_bench.extras import require_extras

    require_extras("viz", for_what="carp-bench penetration (its plot)")
    out = Path(out)
    tasks = penetration_tasks(policies, rates, hold_steps, episodes, seed, scenario,
                              placement, backend)  # a refused argument makes no folder
    try:  # before the sweep: a folder that cannot be made must not cost its episodes
        out.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ValueError(f"out={str(out)!r} is not a folder and cannot be made (a file is in "
                         "the way); allowed: a folder path") from None
    records = run_sweep_tasks(tasks, executor, workers, address, progress)
    rows = summarise_sweep(records)
    episodes_csv = write_csv(records, out / "episodes.csv")
    csv_path = write_csv(rows, out / "penetration.csv",
                         sweep_columns(backend_class(backend).measures_emissions))
    png = plot_sweep(rows, out / "penetration.png",
                     f"{scenario}, δ={hold_steps}, {episodes} episodes, {placement} placement")
    return PenetrationRun(records, rows, csv_path, episodes_csv, png)


def format_sweep(rows: Sequence[dict]) -> str:
    """The summary rows as the CLI's table: per (policy, rate) the advised vehicles, the
    all-vehicle mean speed and speed std (σ over every vehicle and step, the board's
    "all-vehicle σ", not its "speed spread"), the mean ego CF (each with its 95 % CI) and
    collisions per episode, and the episodes that failed. A figure of one episode has no
    interval ("(one episode)"); a (policy, rate) whose every episode failed has no figures
    ("–")."""
    from carp_bench.tables import format_table

    def cell(row, key, digits=2):
        if f"{key}_mean" not in row:
            return "–"
        mean = f"{row[key + '_mean']:.{digits}f}"
        if row["episodes"] < 2:
            return f"{mean} (one episode)"
        return (f"{mean} [{row[key + '_ci_low']:.{digits}f}, "
                f"{row[key + '_ci_high']:.{digits}f}]")

    table = [{"policy": r["policy"], "rate": f"{r['rate']:g}", "k": str(r["num_advised"]),
              "speed": cell(r, "system_mean_speed_mps"), "spread": cell(r, "system_speed_std_mps"),
              "cf": cell(r, "ego_cf_mean"),
              "coll": f"{r['collisions_mean']:.2f}" if "collisions_mean" in r else "–",
              "failed": str(r["failed"])} for r in rows]
    return format_table(table, [("policy", "policy"), ("rate", "rate"), ("k", "advised"),
                                ("speed", "all-vehicle μ [m/s] (95% CI)"),
                                ("spread", "all-vehicle σ [m/s]"), ("cf", "mean ego CF"),
                                ("coll", "collisions/ep"), ("failed", "failed")])
