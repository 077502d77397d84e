"""``carp-bench reproduce`` from Python: one function per table, and :func:`reproduce`,
which picks one by name as the command does.

Each returns a :class:`Reproduction`: the report the command prints (``text``), the
numbers behind it (``data``) and the files it wrote. Nothing here prints.

Example::

    from carp_bench.experiments.reproduce import reproduce
    rep = reproduce("targets", leaderboard_dir="leaderboards")
    print(rep.text)
    ring = rep.data["carp/Ring-v0"]
    ring["targets"]        # the headline targets: policy, reference, paired CI, holds
    ring["verdicts"]       # every learned result vs the nulls and its rule: paired CI, verdict
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from carp_bench.experiments.table1 import HOLDS, TABLE1_POLICIES
from carp_bench.tables import write_output
from carp_bench.validation import distinct

__all__ = ["TABLES", "TABLE_ARGUMENTS", "table_arguments", "Reproduction", "reproduce", "reproduce_table1_report", "per_offset_report",
           "transfer_report", "targets_report", "from_scratch_report", "version1_report",
           "recipes_report", "tasks_report"]

#: The tables :func:`reproduce` knows, as ``carp-bench reproduce`` names them.
TABLES = ("table1", "per-offset", "transfer", "targets", "version1", "recipes", "tasks")


#: The arguments of :func:`reproduce` each table reads (``"table1 --from-scratch"``: with
#: ``from_scratch``), besides ``table`` and ``progress``; ``carp-bench reproduce`` refuses
#: an option the table would ignore. ``json_path`` is every table's: a table without a JSON
#: of its own writes its ``data``.
TABLE_ARGUMENTS = {
    "table1": ("holds", "episodes", "seed", "policies", "json_path", "markdown_path",
               "write_readmes", "scenario"),
    "table1 --from-scratch": ("out", "holds", "budget", "episodes", "json_path", "ship",
                              "executor", "workers", "address", "scenario"),
    "per-offset": ("leaderboard_dir", "holds", "policies", "json_path", "markdown_path"),
    "transfer": ("leaderboard_dir", "holds", "json_path", "markdown_path"),
    "targets": ("leaderboard_dir", "holds", "json_path", "markdown_path", "scenario"),
    "tasks": ("leaderboard_dir", "holds", "json_path", "markdown_path"),
    "version1": ("episodes", "holds", "json_path"),
    "recipes": ("out", "scenario", "holds", "episodes", "backend", "json_path",
                "markdown_path"),
}


def table_arguments(table: str, from_scratch: bool = False) -> tuple[str, ...]:
    """The arguments of :func:`reproduce` that ``table`` reads (:data:`TABLE_ARGUMENTS`)."""
    return TABLE_ARGUMENTS[f"{table} --from-scratch" if from_scratch else table]


@dataclass(frozen=True)
class Reproduction:
    """A reproduced table: ``text`` (what ``carp-bench reproduce`` prints), ``data`` (its
    numbers; the shape is the table's, see each function) and ``written`` (the files
    written, in order)."""

    table: str
    text: str
    data: object
    written: tuple[Path, ...] = ()


def _board_results(leaderboard_dir: str | Path, ring_only: bool) -> list[dict]:
    from carp_bench.leaderboard.protocol import board_of
    from carp_bench.leaderboard.render import load_results

    results = load_results(leaderboard_dir)
    if not ring_only:
        return results
    results = [r for r in results
               if board_of(r) == "carp/Ring-v0" and r["protocol"].get("published")]
    if not results:
        raise ValueError(f"no published carp/Ring-v0 results under {leaderboard_dir}")
    return results


def _write(path: str | Path | None, text: str) -> tuple[Path, ...]:
    """``(path,)`` once ``text`` is written there; ``()`` for no path."""
    return () if path is None else (write_output(path, text),)


def transfer_report(leaderboard_dir: str | Path = "leaderboards", holds: Sequence[int] = HOLDS,
                    markdown_path: str | Path | None = None) -> Reproduction:
    """Every policy on every road, from the boards' published results, one table per
    version and hold length, version 1 first
    (:data:`~carp_bench.experiments.transfer.TRANSFER_VERSIONS`; Markdown tables where
    ``markdown_path`` is given, also written there). ``data``: ``{version: {δ:
    transfer_table}}`` (:func:`~carp_bench.experiments.transfer.transfer_table`)."""
    from carp_bench.experiments.transfer import (TRANSFER_VERSIONS, format_transfer_table,
                                                 transfer_table)

    results = _board_results(leaderboard_dir, ring_only=False)
    texts, data = [], {}
    for version, scenarios in TRANSFER_VERSIONS.items():
        for hold in holds:
            table = transfer_table(results, hold, scenarios)
            if not table:
                raise ValueError(f"no published results at δ={hold} under {leaderboard_dir} "
                                 f"for version {version}")
            data.setdefault(version, {})[hold] = table
            texts.append(f"Version {version}. "
                         + format_transfer_table(table, hold, scenarios,
                                                 markdown=markdown_path is not None))
    written = _write(markdown_path, "\n\n".join(texts) + "\n")
    return Reproduction("transfer", "".join(t + "\n\n" for t in texts).rstrip("\n") + "\n",
                        data, written)


def tasks_report(leaderboard_dir: str | Path = "leaderboards", holds: Sequence[int] = HOLDS,
                 markdown_path: str | Path | None = None) -> Reproduction:
    """The penetration tasks' headroom: every policy on each version-1 road of several
    lanes against ``idm`` and ``best-constant``, paired over the board's episodes
    (:func:`~carp_bench.experiments.tasks.headroom_rows`). ``data``: the rows."""
    from carp_bench.experiments.tasks import (format_headroom, format_trained, headroom_rows,
                                              trained_rows)

    rows = headroom_rows(_board_results(leaderboard_dir, ring_only=False), holds)
    if not rows:
        raise ValueError(f"no published results of the penetration tasks under {leaderboard_dir}")
    trained = trained_rows(Path(leaderboard_dir) / "submissions")

    def text(markdown: bool) -> str:
        out = format_headroom(rows, markdown=markdown)
        if trained:
            out += ("\n\nAdvisors trained on the task roads themselves (🔑 observes the true "
                    "traits):\n\n" + format_trained(trained, markdown=markdown))
        return out + "\n"

    written = _write(markdown_path, text(True))
    return Reproduction("tasks", text(False), rows, written)


def targets_report(leaderboard_dir: str | Path = "leaderboards", holds: Sequence[int] = HOLDS,
                   markdown_path: str | Path | None = None, scenario: str | None = None
                   ) -> Reproduction:
    """Whether the learned baselines beat the rules with the same information and the
    nulls, on each board's episodes: every board under ``leaderboard_dir`` with published
    results (a scenario's own and its variants, e.g. ``carp/Ring-v0/history``), or those of
    ``scenario``. Per board, the headline targets
    (:func:`~carp_bench.experiments.targets.check_targets`) and every learned result
    against ``idm``, ``best-constant`` and its same-information rule with a paired 95 % CI
    and a verdict (:func:`~carp_bench.leaderboard.verdicts.policy_verdicts`). ``data``:
    ``{board: {"targets": rows, "verdicts": rows}}``, boards in the README's order."""
    from carp_bench.experiments.targets import check_targets, format_targets, format_verdicts
    from carp_bench.leaderboard.protocol import board_of
    from carp_bench.leaderboard.render import board_order
    from carp_bench.leaderboard.verdicts import policy_verdicts

    results = [r for r in _board_results(leaderboard_dir, ring_only=False)
               if r["protocol"].get("published")]
    boards = board_order({board_of(r) for r in results})
    if scenario is not None:
        boards = [b for b in boards if b == scenario or b.startswith(scenario + "/")]
    if not boards:
        raise ValueError(f"no published {scenario or 'board'} results under {leaderboard_dir}"
                         + ("" if scenario is None else "; allowed: a scenario with a board "
                            f"there ({board_order({board_of(r) for r in results})})"))
    md = markdown_path is not None
    data, tables = {}, []
    for board in boards:
        targets = check_targets(results, tuple(holds), board)
        verdicts = policy_verdicts(results, board, tuple(holds))
        data[board] = {"targets": targets, "verdicts": verdicts}
        if not targets and not verdicts:
            continue
        part = [f"## {board}" if md else f"{board}:", ""]
        if targets:
            paired = [r for r in targets if r["ci_holds"] is not None]
            part += ["The headline targets:", "", format_targets(targets, markdown=md), "",
                     f"{sum(r['holds'] for r in targets)} of {len(targets)} targets hold on the "
                     f"means; {sum(r['ci_holds'] for r in paired)} of the {len(paired)} with a "
                     "paired difference hold with its CI", ""]
        if verdicts:
            part += ["Every learned result against the nulls and the rule with its "
                     "information (verdict from the paired 95 % CI: beats = above 0):", "",
                     format_verdicts(verdicts, markdown=md), "",
                     f"{sum(r['beats'] for r in verdicts)} of {len(verdicts)} comparisons beat "
                     "the reference", ""]
        tables.append("\n".join(part))
    text = ("The learned baselines against the rules with the same information and the "
            "nulls, on each board's episodes (disjoint from training and selection):\n\n"
            + "\n".join(tables))
    return Reproduction("targets", text.rstrip("\n"), data,
                        _write(markdown_path, "\n".join(tables).rstrip("\n") + "\n"))


def recipes_report(out: str | Path, scenario: str | None = None,
                   holds: Sequence[int] | None = None, episodes: int | None = None,
                   backend: str | None = None, margin: float | None = None, *,
                   json_path: str | Path | None = None, markdown_path: str | Path | None = None,
                   progress: bool = True) -> Reproduction:
    """Every training seed of the from-scratch run in ``out`` scored on the board
    protocol's episodes of ``scenario`` (default: the run's), the mean and spread over
    seeds, the shipped seed, and the recipe's verdict against the nulls and the rule with
    its information (:mod:`carp_bench.experiments.recipes`). ``backend``: default the
    compiled default backend; ``margin`` overrides every target's margin. ``data``:
    ``{"scores": score_recipes(...), "rows": recipe_table(...)}``; ``json_path`` gets it."""
    from carp_bench.experiments.recipes import format_recipes, recipe_table, score_recipes
    from carp_bench.world import DEFAULT_BACKEND

    start = time.time()
    scores = score_recipes(out, scenario, holds, episodes, backend or DEFAULT_BACKEND,
                           progress=progress)
    rows = recipe_table(scores, margin)
    md = markdown_path is not None
    first, second = format_recipes(rows, markdown=md)
    comparisons = [c for r in rows for c in r["comparisons"]]
    same = ("the compiled execution, whose metrics equal the protocol's numpy to 1e-12, "
            "tests/test_conformance.py" if scores["backend"] != "numpy" else "as the protocol")
    lines = [f"Every training seed of {out} on the first {len(scores['episodes'])} of the "
             f"{scores['protocol_episodes']} episodes of the board protocol "
             f"{scores['protocol']} (their seeds and traits), backend {scores['backend']} "
             f"({same}); {time.time() - start:.0f} s. The shipped "
             "seed was chosen on the development protocol's validation episodes "
             "(progress.json), not on these.", "", first, "",
             "A target holds for the recipe only if the 95 % t interval over training seeds "
             "of the paired difference (seed's CF minus the reference's, over the same "
             "episodes) lies above the margin:", "", second, "",
             f"{sum(c['holds'] for c in comparisons)} of {len(comparisons)} hold for the recipe"]
    lines += [f"skipped {why}" for why in scores["skipped"]]
    data = {"scores": scores, "rows": rows}
    written = _write(json_path, json.dumps(data, indent=1))
    written += _write(markdown_path, first + "\n\n" + second + "\n")
    return Reproduction("recipes", "\n".join(lines), data, written)


def version1_report(episodes: int = 60, hold_steps: int = 50,
                    scenarios: Sequence[str] = ("carp/Ring-v0", "carp/Ring-v1"),
                    speeds: Sequence[float] = (35.0, 20.0)) -> Reproduction:
    """Can the score be bought by advising a high speed? Constant advice against ``idm``,
    paired, with the advised vehicle's and the humans' median time headways, on each
    scenario's development episodes (:func:`~carp_bench.experiments.version1.buy_the_score`).
    ``data``: one result per scenario."""
    from carp_bench.experiments.version1 import buy_the_score, format_buy_the_score

    data = [buy_the_score(sc, speeds, hold_steps, episodes) for sc in scenarios]
    text = (f"Constant advice against no advice (idm), paired over {episodes} development "
            f"episodes at δ = {hold_steps} (stream 'search'); headways are medians over the "
            "horizon's steps above 1 m/s:\n\n" + format_buy_the_score(data))
    return Reproduction("version1", text, data)


def per_offset_report(leaderboard_dir: str | Path = "leaderboards", holds: Sequence[int] = HOLDS,
                      policies: Sequence[str] = TABLE1_POLICIES,
                      markdown_path: str | Path | None = None) -> Reproduction:
    """CF per driver offset from the carp/Ring-v0 board, beside the paper's per-intent
    table. ``data``: :func:`~carp_bench.experiments.table1.cf_by_offset`."""
    from carp_bench.experiments.table1 import cf_by_offset, format_cf_by_offset

    data = cf_by_offset(_board_results(leaderboard_dir, ring_only=True), tuple(holds))
    table = format_cf_by_offset(data, tuple(holds), policies)
    text = ("CF by driver offset on the board's protocol (mean ± std; the paper's mean in "
            "parentheses):\n\n" + table)
    return Reproduction("per-offset", text, data, _write(markdown_path, table + "\n"))


def reproduce_table1_report(episodes: int = 100, seed: int = 0, holds: Sequence[int] = HOLDS,
                            policies: Sequence[str] = TABLE1_POLICIES, *,
                            json_path: str | Path | None = None,
                            markdown_path: str | Path | None = None,
                            write_readmes: bool = False, progress: bool = True,
                            scenario: str = "carp/Ring-v0") -> Reproduction:
    """Score every baseline (``policies``) at each hold length on ``episodes`` episodes of
    run seed ``seed`` of ``scenario`` (a shipped baseline: the weights trained there) and
    check the paper's claims on the table. ``data``: ``{"ours":
    {policy: {δ: {"cf", "mu", "sigma", "seconds"}}}, "claims": [...]}``. ``json_path``
    gets the table and claims, ``markdown_path`` the table in Markdown;
    ``write_readmes`` rewrites each shipped baseline's README with these scores."""
    from carp_bench.experiments.table1 import claims, format_table1, reproduce_table1, write_readmes as readmes

    holds = tuple(holds)
    t = time.time()
    ours = reproduce_table1(episodes, seed, holds, policies, progress=progress,
                            scenario=scenario)
    lines = [f"Table 1 on {scenario} (numpy backend): CF / μ / σ, mean ± std over "
             f"{episodes} episodes (run seed {seed}, sampled traits), ours beside the "
             "paper's (SUMO)", format_table1(ours, holds)]
    checks = []
    for pcp in ("pcp", "pcp-osl"):
        if not all(p in ours for p in ("rp", pcp, "osl")):
            continue
        rows = claims(ours, holds, pcp)
        checks += rows
        label = {"pcp": "the paper's recipe", "pcp-osl": "RP's base"}[pcp]
        lines.append(f"\nthe paper's claims on our table, RP against {pcp} ({label}):")
        for c in rows:
            lines.append(
                f"  δ={c['hold']}: RP vs PCP CF {c['rp_vs_pcp_pct']:+.1f}% "
                f"({'ok' if c['rp_gain_ok'] else 'NOT'} ≥ 8%); CF std RP {c['rp_std']:.2f} vs "
                f"PCP {c['pcp_std']:.2f} ({'ok' if c['spread_ok'] else 'NOT'} smaller); RP − "
                f"OSL {c['rp_vs_osl']:+.2f} ({'ok' if c['osl_ok'] else 'NOT'} > 0)")
    lines.append(f"\n{time.time() - t:.0f} s")
    written = _write(json_path, json.dumps(
        {"ours": {k: {str(d): v for d, v in per.items()} for k, per in ours.items()},
         "claims": checks, "episodes": episodes, "seed": seed, "scenario": scenario},
        indent=1))
    written += _write(markdown_path, format_table1(ours, holds, markdown=True) + "\n")
    if write_readmes:
        from carp_bench.experiments.from_scratch import ScratchBudget

        # off carp/Ring-v0 the weights come from a from-scratch run: its budget's seeds
        seeds = None if scenario == "carp/Ring-v0" else ScratchBudget().pcp_osl_seeds
        paths = readmes(ours, holds, episodes, seed, scenario, seeds)
        lines += [f"wrote {p}" for p in paths]
        written += tuple(paths)
    return Reproduction("table1", "\n".join(lines), {"ours": ours, "claims": checks}, written)


def from_scratch_report(out: str | Path, holds: Sequence[int] = HOLDS, budget="shipped", *,
                        episodes: int | None = None, json_path: str | Path | None = None,
                        ship: bool = False, executor: str = "serial", workers: int | None = None,
                        address: str | None = None, progress: bool = True,
                        scenario: str | None = None) -> Reproduction:
    """Table 1 trained from scratch into ``out`` (or resumed there), then scored:
    :func:`~carp_bench.experiments.from_scratch.run_from_scratch` with ``budget`` (a
    :class:`~carp_bench.experiments.from_scratch.ScratchBudget`, or ``"shipped"`` /
    ``"tiny"``; ``episodes`` overrides its scored episodes) and ``executor`` /
    ``workers`` / ``address`` for its training runs, on ``scenario`` (default: the
    default scenario, :data:`~carp_bench.scenarios.DEFAULT_SCENARIO`). ``data``: the run's state
    (``progress.json``); ``json_path`` gets it too. ``ship`` (maintainers) then makes
    the run's policies the package's shipped baselines."""
    from carp_bench.experiments.from_scratch import BUDGETS, run_from_scratch, ship_from_scratch
    from carp_bench.experiments.table1 import PAPER_TABLE1
    from carp_bench.tables import format_table

    label = budget if isinstance(budget, str) else "custom"
    if isinstance(budget, str):
        if budget not in BUDGETS:
            raise ValueError(f"budget={budget!r} is invalid; allowed: {sorted(BUDGETS)} or a "
                             "ScratchBudget")
        budget = BUDGETS[budget]
    if episodes is not None and episodes != budget.score_episodes:
        budget = dataclasses.replace(budget, score_episodes=episodes)
    from carp_bench.scenarios import DEFAULT_SCENARIO

    scenario = scenario or DEFAULT_SCENARIO
    out, holds = Path(out), tuple(holds)
    start = time.time()
    state = run_from_scratch(out, holds, budget, progress=progress, executor=executor,
                             workers=workers, address=address, scenario=scenario)
    score = state["done"]["score"]
    rows = []
    for name, per in score["ours"].items():
        for d, s in per.items():
            paper = PAPER_TABLE1.get(name, {}).get(int(d))
            shipped = score["shipped"].get(name, {}).get(d)
            rows.append({"policy": name, "hold": d,
                         "ours": f"{s['cf']['mean']:.2f} ± {s['cf']['std']:.2f}",
                         "shipped": (f"{shipped['cf']['mean']:.2f} ± {shipped['cf']['std']:.2f}"
                                     if shipped else "-"),
                         "paper": f"{paper[0][0]:.2f} ± {paper[0][1]:.2f}" if paper else "-"})
    train_s = sum(v["seconds"] for k, v in state["done"].items() if k != "score")
    lines = [f"Table 1 on {scenario} from scratch in {out} ({label} budget; trained in {train_s / 60:.1f} "
             f"min, scored in {score['seconds']:.0f} s; this call {time.time() - start:.0f} s). "
             f"Mean CF ± std over {budget.score_episodes} episodes (run seed 0):",
             format_table(rows, [("policy", "policy"), ("hold", "δ"),
                                 ("ours", "CF (from scratch)"), ("shipped", "CF (shipped)"),
                                 ("paper", "CF (paper)")]),
             f"evaluate or submit a trained one: carp-bench evaluate {out / 'rp'} "
             f"--hold-steps {' '.join(map(str, holds))}",
             f"every training seed on the board's episodes: carp-bench reproduce recipes "
             f"--out {out}"]
    written = _write(json_path, json.dumps(state, indent=1))
    if ship:
        shipped_to = ship_from_scratch(out, holds, scenario=scenario)
        lines += [f"shipped {dest}" for dest in shipped_to]
        written += tuple(shipped_to)
    return Reproduction("table1", "\n".join(lines), state, written)


def reproduce(table: str, *, leaderboard_dir: str | Path = "leaderboards",
              holds: Sequence[int] = HOLDS, episodes: int = 100, seed: int = 0,
              policies: Sequence[str] = TABLE1_POLICIES, from_scratch: bool = False,
              out: str | Path | None = None, budget="shipped", ship: bool = False,
              json_path: str | Path | None = None, markdown_path: str | Path | None = None,
              write_readmes: bool = False, executor: str = "serial",
              workers: int | None = None, address: str | None = None,
              progress: bool = True, scenario: str | None = None,
              backend: str | None = None) -> Reproduction:
    """What ``carp-bench reproduce TABLE`` does, by the table's name (:data:`TABLES`):

    * ``table1``: :func:`reproduce_table1_report` (``episodes``, ``seed``, ``holds``,
      ``policies``); with ``from_scratch``, :func:`from_scratch_report` into ``out``
      (needed) with ``budget``, ``executor``, ``workers``, ``address`` and ``ship``
      (``episodes`` other than 100 overrides the budget's scored episodes);
    * ``per-offset``, ``transfer``, ``targets``, ``tasks``: from the results under ``leaderboard_dir``
      (:func:`per_offset_report`, :func:`transfer_report`, :func:`targets_report`,
      :func:`tasks_report`; targets
      of ``scenario``'s boards only where it is given);
    * ``version1``: :func:`version1_report` (``episodes``, one hold length: ``holds`` of
      one value, or the default, whose first, 50, it runs);
    * ``recipes``: :func:`recipes_report` of the from-scratch run in ``out`` (needed), on
      ``scenario``'s board protocol (default: the run's), ``holds`` the run has, the first
      ``episodes`` (100: all), on ``backend`` (default: the compiled default).

    ``json_path`` is written by every table (those without a JSON of their own write
    ``{"table", "data"}``), ``markdown_path`` where the table has one
    (:data:`TABLE_ARGUMENTS` lists what each table reads).
    """
    if table not in TABLES:
        raise ValueError(f"table={table!r} is invalid; allowed: {list(TABLES)}")
    distinct(holds, "holds", "hold length")
    if from_scratch:
        if table != "table1" or out is None:
            raise ValueError("--from-scratch needs `reproduce table1` and --out DIR")
        return from_scratch_report(out, holds, budget, episodes=None if episodes == 100 else episodes,
                                   json_path=json_path, ship=ship, executor=executor,
                                   workers=workers, address=address, progress=progress,
                                   scenario=scenario)
    if table == "recipes":
        if out is None:
            raise ValueError("`reproduce recipes` needs --out DIR (a from-scratch run)")
        return recipes_report(out, scenario, holds, None if episodes == 100 else episodes,
                              backend, json_path=json_path, markdown_path=markdown_path,
                              progress=progress)
    if table in ("transfer", "tasks", "targets", "version1", "per-offset"):
        if table == "transfer":
            rep = transfer_report(leaderboard_dir, holds, markdown_path)
        elif table == "tasks":
            rep = tasks_report(leaderboard_dir, holds, markdown_path)
        elif table == "targets":
            rep = targets_report(leaderboard_dir, holds, markdown_path, scenario)
        elif table == "version1":
            if len(holds) != 1 and tuple(holds) != tuple(HOLDS):
                raise ValueError(f"holds={list(holds)!r} is invalid for "
                                 "version1, which runs at one hold length; allowed: one value "
                                 "(default 50)")
            rep = version1_report(episodes, holds[0])
        else:
            rep = per_offset_report(leaderboard_dir, holds, policies, markdown_path)
        if json_path is None:  # these tables have no JSON of their own: their data
            return rep
        written = _write(json_path, json.dumps({"table": table, "data": rep.data}, indent=1))
        return dataclasses.replace(rep, text=rep.text + "".join(f"\nwrote {p}" for p in written),
                                   written=rep.written + written)
    return reproduce_table1_report(episodes, seed, holds, policies, json_path=json_path,
                                   markdown_path=markdown_path, write_readmes=write_readmes,
                                   progress=progress, scenario=scenario or "carp/Ring-v0")
