"""Claims about recipes, not runs: every training seed of a from-scratch run, scored on a
board's episodes (``carp-bench reproduce recipes --out DIR``).

A from-scratch run (:mod:`carp_bench.experiments.from_scratch`) trains each learned
baseline with several seeds on the development protocol, ships the one that scores best
on its validation episodes to ``DIR/<name>/d<δ>/`` and keeps every seed's run under
``DIR/runs/<name>/d<δ>/seed<k>/``. One seed's score says how that run came out; a claim
about the recipe (SPEC section 13, issue 26) needs every seed:

* :func:`score_recipes` scores every seed of every finished learned step, and the
  references, on the same episodes: the scenario's board protocol
  (:func:`~carp_bench.leaderboard.protocol.get_protocol`: its episodes' seeds and traits),
  through the one runner (:func:`carp_bench.evaluation.evaluate`). The protocol names the
  numpy backend; the compiled default backend gives the same metrics to 1e-12
  (``tests/test_conformance.py``) several times faster, and the output says which ran.
  A residual's run folder is not self-contained (its config names the base PCP it was
  trained on only as ``trained_base_path``), so each seed is loaded from a copy of its
  weights and config in a temporary folder, pointed at the run's own base
  (``DIR/pcp-osl/d<δ>``) and DTI models (``DIR/dti-*/d<δ>``); ``DIR`` is only read, and
  scoring needs no training extra.
* :func:`recipe_table` summarises them per (policy, δ): each seed's mean CF, the mean
  over seeds, the std across seeds and a 95 % Student t interval over seeds
  (:func:`~carp_bench.scoring.stats.t_interval`), the seed that shipped (read from
  ``DIR/progress.json``: chosen on the development protocol, never on these episodes),
  and against each reference (the nulls and the rule with the policy's information,
  :func:`~carp_bench.leaderboard.verdicts.references_of`) the paired difference per seed
  (its mean CF minus the reference's over the episodes both scored) and the recipe's
  verdict: it holds only if the t interval over seeds of those differences lies above the
  margin (at or above it for a "within" target, a negative margin), not when the shipped
  seed alone does. A recipe of one seed has no interval, and no verdict holds for it.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Sequence

from carp_bench.world import DEFAULT_BACKEND

__all__ = ["MARGINS", "score_recipes", "recipe_table", "format_recipes", "seed_folders"]

#: The margin a recipe must clear against a reference, where it is not 0 ("beats"): the
#: headline target TA-RP ≥ oracle-offset − 0.1 (issue 10).
MARGINS = {("ta-rp", "oracle-offset"): -0.1}

#: The from-scratch budget's field that lists each learned baseline's training seeds.
_SEED_FIELD = {"pcp": "pcp_seeds", "pcp-osl": "pcp_osl_seeds", "rp": "residual_seeds",
               "ta-rp": "residual_seeds", "perp": "residual_seeds"}


def _state(out: Path) -> dict:
    path = out / "progress.json"
    if not path.is_file():
        raise ValueError(f"out={str(out)!r} is invalid; allowed: the folder of a `carp-bench "
                         "reproduce table1 --from-scratch` run (it has progress.json)")
    return json.loads(path.read_text())


def seed_folders(out: str | Path, holds: Sequence[int] | None = None) -> dict:
    """Every finished learned step of the run in ``out``: ``{(name, δ): {"shipped": "seed<k>",
    "seeds": {"seed<k>": run folder}}}``, the seeds the run's budget lists
    (``progress.json``), in plan order; steps not finished yet are left out."""
    from carp_bench.experiments.from_scratch import LEARNED

    out = Path(out)
    state = _state(out)
    holds = [int(d) for d in (holds if holds is not None else state["holds"])]
    found = {}
    for name in LEARNED:
        for d in holds:
            step = state["done"].get(f"{name}-d{d}")
            if step is None:
                continue
            seeds = {}
            for k in state["budget"][_SEED_FIELD[name]]:
                run = out / "runs" / name / f"d{d}" / f"seed{k}"
                if not (run / "policy.safetensors").is_file() or not (run / "config.json").is_file():
                    raise ValueError(f"{run} has no policy.safetensors and config.json, though "
                                     f"{name} at δ={d} is finished; allowed: a run whose every "
                                     "seed's folder is kept under runs/")
                seeds[f"seed{k}"] = run
            found[(name, d)] = {"shipped": step["best"], "seeds": seeds}
    return found


def _load_seed(out: Path, name: str, d: int, run: Path, scratch: Path, scenario: str):
    """A seed's policy: a PCP from its run folder as it is; a residual from a copy of its
    weights and config under ``scratch`` whose config names the run's own base PCP
    (``out/pcp-osl/d<δ>``) and DTI models (``out/dti-*/d<δ>``) by absolute path (the run
    folder's config names them only as ``trained_*``, and its ``base_path`` would load
    the package's shipped base instead)."""
    from carp_bench.baselines import RESIDUAL_BASE, load_trained
    from carp_bench.experiments.from_scratch import _dti_dirs

    if name in ("pcp", "pcp-osl"):
        return load_trained(run, d, scenario)
    dest = scratch / name / f"d{d}" / run.name
    dest.mkdir(parents=True)
    shutil.copy2(run / "policy.safetensors", dest / "policy.safetensors")
    config = json.loads((run / "config.json").read_text())
    config["base_path"] = str((out / RESIDUAL_BASE / f"d{d}").resolve())
    config["dti_paths"] = {t: str(Path(f).resolve()) for t, f in _dti_dirs(out, name, d).items()}
    (dest / "config.json").write_text(json.dumps(config, indent=1))
    return load_trained(dest, d, scenario)


def _as_result(name: str) -> dict:
    """A learned baseline of the run as :mod:`~carp_bench.leaderboard.verdicts` sees a
    board's result: its name, and whether it observes the true traits (TA-RP)."""
    return {"submission": {"name": name, "kind": "builtin", "observe_traits": name == "ta-rp"}}


def _references(names: Sequence[str]) -> list[str]:
    """The references the learned baselines ``names`` are judged against, in order."""
    from carp_bench.leaderboard.verdicts import references_of

    refs: list[str] = []
    for name in names:
        refs += [r for r, _ in references_of(_as_result(name)) if r not in refs]
    return refs


def score_recipes(out: str | Path, scenario: str | None = None, holds: Sequence[int] | None = None,
                  episodes: int | None = None, backend: str = DEFAULT_BACKEND,
                  progress: bool = True) -> dict:
    """Score every training seed of every finished learned step of the run in ``out``
    (:func:`seed_folders`) and the references on the board protocol's episodes of
    ``scenario`` (default: the run's), at ``holds`` (default: the run's), the first
    ``episodes`` of the protocol (default: all) on ``backend``.

    Returns ``{"out", "scenario", "protocol" (the board protocol's id),
    "protocol_episodes" (how many it has), "backend", "episodes": [episode seeds scored],
    "policies": {name: {δ: {"shipped", "shipped_matches", "seeds": {"seed<k>": [CF or
    None per episode]}}}}, "references": {name: {δ: [CF or None]}}, "skipped": [why]}``.
    A failed episode's CF is None. ``shipped_matches``: the shipped folder's weights are
    the shipped seed's, byte for byte.
    """
    from tqdm.auto import tqdm

    from carp_bench.baselines import load_builtin_policies
    from carp_bench.evaluation import evaluate
    from carp_bench.leaderboard.protocol import get_protocol
    from carp_bench.policies import make_policy

    out = Path(out)
    state = _state(out)
    scenario = scenario or state["scenario"]
    board = get_protocol(scenario)
    protocol = board if episodes is None else board.subset(episodes=episodes)
    found = seed_folders(out, holds)
    if not found:
        raise ValueError(f"{out} has no finished learned step at δ={list(holds or state['holds'])}; "
                         "allowed: a run with at least one (progress.json's done)")
    run_holds = sorted({d for _, d in found})
    seeds = [e.seed for e in protocol.episodes]
    traits = [e.traits for e in protocol.episodes]
    load_builtin_policies()

    def cfs(policy, d):
        records = evaluate(policy, scenario, d, seeds=seeds, traits=traits, backend=backend,
                           progress=False).episodes
        return [r["cf"] if r["status"] == "ok" else None for r in records]

    refs = _references(sorted({n for n, _ in found}))
    n_calls = sum(len(v["seeds"]) for v in found.values()) + len(refs) * len(run_holds)
    bar = tqdm(total=n_calls, desc="recipes", unit="policy", disable=not progress)
    result = {"out": str(out), "scenario": scenario, "protocol": board.full_id,
              "protocol_episodes": len(board.episodes),
              "backend": backend, "episodes": seeds, "policies": {}, "references": {},
              "skipped": []}
    try:
        for ref in refs:
            for d in run_holds:
                bar.set_postfix_str(f"{ref} δ={d}")
                try:
                    policy = make_policy(ref, scenario, d)
                except ValueError as err:
                    result["skipped"].append(f"{ref} at δ={d}: {err}")
                    bar.update(1)
                    continue
                result["references"].setdefault(ref, {})[d] = cfs(policy, d)
                bar.update(1)
        with tempfile.TemporaryDirectory(prefix="carp-recipes-") as scratch:
            for (name, d), entry in found.items():
                shipped = entry["shipped"]
                same = ((out / name / f"d{d}" / "policy.safetensors").read_bytes()
                        == (entry["seeds"][shipped] / "policy.safetensors").read_bytes()
                        if shipped in entry["seeds"] else False)
                cell = {"shipped": shipped, "shipped_matches": same, "seeds": {}}
                for seed, run in entry["seeds"].items():
                    bar.set_postfix_str(f"{name} δ={d} {seed}")
                    policy = _load_seed(out, name, d, run, Path(scratch), scenario)
                    cell["seeds"][seed] = cfs(policy, d)
                    bar.update(1)
                result["policies"].setdefault(name, {})[d] = cell
    finally:
        bar.close()
    return result


def _mean(values) -> float | None:
    ok = [v for v in values if v is not None]
    return sum(ok) / len(ok) if ok else None


def _paired(policy_cfs, reference_cfs) -> float | None:
    """Mean over the episodes both scored of policy CF minus reference CF."""
    diff = [a - b for a, b in zip(policy_cfs, reference_cfs) if a is not None and b is not None]
    return sum(diff) / len(diff) if diff else None


def recipe_table(scores: dict, margin: float | None = None, confidence: float = 0.95) -> list[dict]:
    """Per (policy, δ) of :func:`score_recipes`' ``scores``, one row: ``policy``, ``hold``,
    ``seeds`` (``{"seed<k>": mean CF}``), ``mean``, ``std`` (across seeds, ddof 1),
    ``ci`` (``(low, high)``, the t interval over seeds; ``None`` with one seed),
    ``shipped``, ``shipped_cf``, ``shipped_matches`` and ``comparisons``: per reference
    scored, ``reference``, ``role``, ``reference_cf``, ``margin`` (``margin`` if given, else
    :data:`MARGINS` or 0), ``per_seed`` (``{"seed<k>": paired difference}``), ``mean``,
    ``ci`` and ``holds`` (the interval's lower end above the margin; at or above it for a
    negative margin; False without an interval)."""
    from carp_bench.leaderboard.verdicts import references_of
    from carp_bench.scoring.stats import t_interval

    rows = []
    for name, per_hold in scores["policies"].items():
        for d, cell in per_hold.items():
            per_seed = {s: _mean(v) for s, v in cell["seeds"].items()}
            stats = t_interval([v for v in per_seed.values() if v is not None], confidence)
            row = {"policy": name, "hold": int(d), "seeds": per_seed, "mean": stats["mean"],
                   "std": stats["std"],
                   "ci": None if stats["low"] is None else (stats["low"], stats["high"]),
                   "shipped": cell["shipped"], "shipped_cf": per_seed.get(cell["shipped"]),
                   "shipped_matches": cell["shipped_matches"], "comparisons": []}
            for ref, role in references_of(_as_result(name)):
                ref_cfs = scores["references"].get(ref, {}).get(d)
                if ref_cfs is None:
                    continue
                m = margin if margin is not None else MARGINS.get((name, ref), 0.0)
                diffs = {s: _paired(v, ref_cfs) for s, v in cell["seeds"].items()}
                t = t_interval([v for v in diffs.values() if v is not None], confidence)
                ci = None if t["low"] is None else (t["low"], t["high"])
                holds = ci is not None and (ci[0] > m if m >= 0 else ci[0] >= m)
                row["comparisons"].append({"reference": ref, "role": role,
                                           "reference_cf": _mean(ref_cfs), "margin": m,
                                           "per_seed": diffs, "mean": t["mean"], "ci": ci,
                                           "holds": holds})
            rows.append(row)
    return sorted(rows, key=lambda r: (r["policy"], r["hold"]))


def _signed(x) -> str:
    return "—" if x is None else f"{x:+.2f}"


def format_recipes(rows: list[dict], markdown: bool = False) -> tuple[str, str]:
    """Two tables: the recipes (per policy and δ: each seed's mean CF, the shipped one
    starred, mean, std and t interval over seeds) and their verdicts (per reference: the
    paired difference per seed, its mean and t interval over seeds, the margin, holds)."""
    from carp_bench.tables import format_table, markdown_table

    fmt = markdown_table if markdown else format_table
    recipes, verdicts = [], []
    for r in rows:
        seeds = ", ".join(f"{s[4:]}{'*' if s == r['shipped'] else ''}: "
                          f"{'—' if v is None else f'{v:.2f}'}" for s, v in r["seeds"].items())
        recipes.append({"policy": r["policy"], "hold": str(r["hold"]), "seeds": seeds,
                        "mean": f"{r['mean']:.2f}",
                        "std": "—" if r["std"] is None else f"{r['std']:.2f}",
                        "ci": "—" if r["ci"] is None else f"[{r['ci'][0]:.2f}, {r['ci'][1]:.2f}]",
                        "shipped": r["shipped"] + ("" if r["shipped_matches"] else
                                                   " (≠ the shipped folder's weights)")})
        for c in r["comparisons"]:
            target = (f"≥ {c['reference']} − {-c['margin']:g}" if c["margin"] < 0 else
                      f"> {c['reference']}" + (f" + {c['margin']:g}" if c["margin"] else ""))
            verdicts.append({
                "policy": r["policy"], "hold": str(r["hold"]),
                "target": f"{target} ({'null' if c['role'] == 'null' else 'rule'})",
                "per_seed": ", ".join(f"{s[4:]}: {_signed(v)}" for s, v in c["per_seed"].items()),
                "mean": _signed(c["mean"]),
                "ci": "—" if c["ci"] is None else f"[{c['ci'][0]:+.2f}, {c['ci'][1]:+.2f}]",
                "holds": "yes" if c["holds"] else "no"})
    first = fmt(recipes, [("policy", "policy"), ("hold", "δ"),
                          ("seeds", "mean CF per training seed (* shipped)"),
                          ("mean", "mean over seeds"), ("std", "std across seeds"),
                          ("ci", "95 % t interval over seeds"), ("shipped", "shipped seed")])
    second = fmt(verdicts, [("policy", "policy"), ("hold", "δ"), ("target", "target"),
                            ("per_seed", "paired difference per seed"),
                            ("mean", "mean over seeds"), ("ci", "95 % t interval over seeds"),
                            ("holds", "holds for the recipe")])
    return first, second
