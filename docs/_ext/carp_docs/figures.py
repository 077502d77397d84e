"""Markdown fragments of the measured figures, from committed JSON, for pages to include
(``_generated/fragments/``, which Sphinx reads only through the pages that include them).

* ``table1.md``: our Table 1 beside the paper's (``baselines/table1.json``, written by
  ``carp-bench reproduce table1``) and the paper's claims checked on it;
* ``per_offset.md``: CF per driver offset, from the ``carp/Ring-v0`` board's results;
* ``targets.md``: the learned baselines against the rules with the same information,
  from the same results;
* ``performance.md`` and ``test_suite.md``: the dated measurements in ``docs/data/``.
"""

from __future__ import annotations

import json
from pathlib import Path

from carp_docs.util import REPO, md_cell, write_if_changed

__all__ = ["generate", "table1", "per_offset", "targets", "recipes", "from_scratch_time", "transfer", "tasks", "performance", "suite_times", "extras"]

DATA = REPO / "docs" / "data"


def _nbsp(table: str) -> str:
    """``mean ± std`` kept on one line in a table cell."""
    return table.replace(" ± ", "\u00a0±\u00a0")


def _int_keys(ours: dict) -> dict:
    return {name: {int(h): s for h, s in per.items()} for name, per in ours.items()}


def table1(path: Path = REPO / "baselines" / "table1.json") -> str:
    from carp_bench.experiments.table1 import format_table1

    path = Path(path)
    if not path.is_file():
        return f"*`{path.relative_to(REPO)}` is not written yet (`carp-bench reproduce table1`).*\n"
    data = json.loads(path.read_text())
    ours = _int_keys(data["ours"])
    out = [f"*Generated from `{path.relative_to(REPO)}` on {data.get('scenario', 'carp/Ring-v0')} "
           f"({data.get('episodes', '?')} episodes per "
           f"cell, run seed {data.get('seed', '?')}).*", "", _nbsp(format_table1(ours, markdown=True)), ""]
    claims = data.get("claims") or []
    if claims:
        out += ["The paper's claims on this table, RP against each PCP:", "",
                "| δ | PCP | RP vs PCP, mean CF | ≥ 8 %? | CF std RP vs PCP | steadier? | "
                "RP − OSL | > 0? |", "|---|---|---|---|---|---|---|---|"]
        yes = {True: "yes", False: "no"}
        for c in claims:
            out.append(f"| {c['hold']} | `{c['pcp']}` | {c['rp_vs_pcp_pct']:+.1f} % | "
                       f"{yes[c['rp_gain_ok']]} | {c['rp_std']:.2f} vs {c['pcp_std']:.2f} | "
                       f"{yes[c['spread_ok']]} | {c['rp_vs_osl']:+.2f} | {yes[c['osl_ok']]} |")
        out.append("")
    return "\n".join(out)


def _ring_results(leaderboard_dir: Path):
    from carp_bench.leaderboard.render import load_results

    return load_results(leaderboard_dir)


def per_offset(results, scenario: str = "carp/Ring-v0") -> str:
    from carp_bench.experiments.table1 import cf_by_offset, format_cf_by_offset

    ours = cf_by_offset(results, scenario=scenario)
    if not ours:
        return f"*No results on the {scenario} board yet.*\n"
    return (f"*Generated from the {scenario} board's result files (100 protocol episodes per "
            "δ, 14–15 per offset); mean ± std, the paper's per-intent figure in parentheses "
            "where it has one.*\n\n" + _nbsp(format_cf_by_offset(ours)) + "\n")


def targets(results, scenario: str = "carp/Ring-v0") -> str:
    from carp_bench.experiments.targets import check_targets, format_targets

    rows = check_targets(results, scenario=scenario)
    if not rows:
        return f"*No results on the {scenario} board yet.*\n"
    held = sum(r["holds"] for r in rows)
    return (f"*Generated from the {scenario} board's result files: {held} of {len(rows)} "
            "targets hold.*\n\n" + _nbsp(format_targets(rows, markdown=True)) + "\n")


def recipes(path: Path = REPO / "baselines" / "recipes_ring-v1.json") -> str:
    """Every training seed of the from-scratch run the version-1 weights were shipped from,
    scored on the board's episodes (``carp-bench reproduce recipes --json``)."""
    from carp_bench.experiments.recipes import format_recipes

    path = Path(path)
    if not path.is_file():
        return f"*`{path.relative_to(REPO)}` is not written yet (`carp-bench reproduce recipes`).*\n"
    data = json.loads(path.read_text())
    first, second = format_recipes(data["rows"], markdown=True)
    return (f"*Generated from `{path.relative_to(REPO)}` (`carp-bench reproduce recipes`: "
            "every training seed scored on the board protocol's episodes).*\n\n"
            + _nbsp(first) + "\n\n" + _nbsp(second) + "\n")


def transfer(results) -> str:
    """Every policy on every road: the IQM of each board's score at δ = 50 from each road's
    own board, one table per version (version 1 first)."""
    from carp_bench.experiments.transfer import (TRANSFER_VERSIONS, format_transfer_table,
                                                 transfer_table)

    parts = []
    for version, scenarios in TRANSFER_VERSIONS.items():
        table = transfer_table(results, 50, scenarios)
        if table:
            parts.append(f"**Version {version}.** "
                         + _nbsp(format_transfer_table(table, 50, scenarios, markdown=True)))
    if not parts:
        return "*No results on the roads' boards yet.*\n"
    return ("*Generated from the boards' result files (`carp-bench reproduce transfer`).*\n\n"
            + "\n\n".join(parts) + "\n")


def tasks(results) -> str:
    """The penetration tasks' headroom table, from their boards."""
    from carp_bench.experiments.tasks import format_headroom, headroom_rows

    rows = headroom_rows(results, (50,))
    if not rows:
        return "*No results on the penetration tasks' boards yet.*\n"
    return ("*Generated from the boards' result files (`carp-bench reproduce tasks`; "
            "δ = 50, the task boards' hold length).*\n\n" + _nbsp(format_headroom(rows, markdown=True))
            + "\n")


def tasks_trained(leaderboard_dir: Path) -> str:
    """The advisors trained on the task roads themselves: trainer, samples, training time
    (from each submission's config)."""
    from carp_bench.experiments.tasks import format_trained, trained_rows

    rows = trained_rows(leaderboard_dir / "submissions")
    if not rows:
        return "*No advisor trained on the task roads is on their boards yet.*\n"
    return ("*Generated from the task boards' trained submissions (their `config.json`: the "
            "samples and the wall time of the training run, on the development machine, "
            "2 cores).*\n\n" + _nbsp(format_trained(rows, markdown=True)) + "\n")


def _md_table(columns, rows) -> list[str]:
    return (["| " + " | ".join(md_cell(c) for c in columns) + " |", "|" + "---|" * len(columns)]
            + ["| " + " | ".join(c for c in row) + " |" for row in rows] + [""])


def performance(path: Path = DATA / "performance.json") -> str:
    data = json.loads(Path(path).read_text())
    out = [f"*Measured on {data['measured']} at commit `{data['commit']}` on "
           f"{data['machine']}.* {data['about']}", "", f"`{data['command']}`:", ""]
    for section in data["bench_peers"]:
        out += [f"**{section['title']}**", ""]
        if section["rows"]:
            out += ["| measurement | figure | beside |", "|---|---:|---|"]
            for row in section["rows"]:
                cells = row["cells"] + [""] * (3 - len(row["cells"]))
                label = "  " * row["indent"] + cells[0]
                out.append(f"| {md_cell(label)} | {md_cell(cells[1])} | {md_cell(cells[2])} |")
            out.append("")
    out += ["**Targets.** Each target against the run above (unless its row says "
            "otherwise).", ""] + _md_table(data["targets"]["columns"], data["targets"]["rows"])
    prof = data["training_profile"]
    out += [f"**Training profile** (`{prof['command']}`):", ""]
    out += _md_table(prof["columns"], prof["rows"])
    return "\n".join(out)


def suite_times(path: Path = DATA / "test_suite.json") -> str:
    data = json.loads(Path(path).read_text())
    out = [data["about"], "", f"*Machine: {data['machine']}. Targets: fast suite "
           f"{data['targets']['fast suite']}, whole suite {data['targets']['whole suite']}.*", "",
           "| measured | release | run | where | time | passed | skipped | note |",
           "|---|---|---|---|---:|---:|---:|---|"]
    for r in data["runs"]:
        out.append(f"| {r['measured']} | {r['release']} | `{md_cell(r['run'])}` | "
                   f"{md_cell(r['where'])} | {r['seconds']} s | {r['passed']} | {r['skipped']} | "
                   f"{md_cell(r.get('note', ''))} |")
    first = data.get("first_command")
    if first:
        out += ["", first["about"], "", f"*Target: {first['target']}.*", "",
                "| measured | commit | where | time | note |", "|---|---|---|---:|---|"]
        for r in first["runs"]:
            out.append(f"| {r['measured']} | {r['commit']} | {md_cell(r['where'])} | "
                       f"{r['seconds']} s | {md_cell(r.get('note', ''))} |")
    return "\n".join(out + [""])


def from_scratch_time(path: Path = DATA / "from_scratch_ring-v1.json") -> str:
    """The timed from-scratch run the version-1 weights were shipped from."""
    data = json.loads(Path(path).read_text())
    steps = "; ".join(f"{k} {v:.0f} s" for k, v in data["steps"].items() if v is not None)
    first, second = data["segments_s"]
    return (f"*Measured on {data['measured']} at commit `{data['commit']}` on {data['machine']}.* "
            f"{data['about']}\n\n`{data['command']}`: **{data['total_s'] / 60:.1f} min** of wall "
            f"time in all ({first / 60:.1f} min until the interruption, {second / 60:.1f} min "
            f"resumed). Each step's share of its round, as `progress.json` records it for the "
            f"resumed run: {steps}.\n")


#: What each extra of pyproject.toml is for (an extra missing here shows its packages only).
EXTRAS = {
    "sumo": "`backend=\"sumo\"` (libsumo) and `backend=\"traci\"`: the rings on a real SUMO",
    "train": "training the baselines (Stable-Baselines3, sb3-contrib, SuperSuit, torch)",
    "viz": "figures: speed-time diagrams, the boards' CI plots, the penetration plot",
    "leaderboard": "scoring ONNX submissions (onnxruntime) and exporting torch models to ONNX",
    "ray": "`--executor ray`: episodes on a local Ray or a cluster",
    "human": "a person drives (pygame window, speedometer), questionnaires, study analysis",
    "highway": "`backend=\"highway\"`: highway-env's road and lane changes as a reference",
    "bench": "the benchmark scripts' peers (highway-env's highway-fast-v0)",
    "fast": "kept for older install lines: numba (now a core dependency)",
    "dev": "the test suite (pytest, pytest-xdist, pytest-timeout)",
    "docs": "building this site and its browser tests (Sphinx, Furo, MyST, selenium)",
    "all": "every extra above",
}


def extras(path: Path = REPO / "pyproject.toml") -> str:
    """The extras table, read from ``pyproject.toml``."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib

    project = tomllib.loads(Path(path).read_text())["project"]
    out = ["*Read from the package's `pyproject.toml`.*", "",
           "| extra | for | installs |", "|---|---|---|",
           f"| (core) | every scenario and backend but SUMO and highway-env, the shipped "
           f"baselines, the CLI | {', '.join(f'`{d}`' for d in project['dependencies'])} |"]
    for name, deps in project["optional-dependencies"].items():
        what = EXTRAS.get(name, "")
        out.append(f"| `{name}` | {md_cell(what)} | {', '.join(f'`{d}`' for d in deps)} |")
    return "\n".join(out + [""])


def generate(out: Path, leaderboard_dir: Path = REPO / "leaderboards") -> list[Path]:
    results = _ring_results(leaderboard_dir)
    parts = {"extras.md": extras(), "table1.md": table1(), "per_offset.md": per_offset(results),
             "targets.md": targets(results),
             "table1_v1.md": table1(REPO / "baselines" / "table1_ring-v1.json"),
             "per_offset_v1.md": per_offset(results, "carp/Ring-v1"),
             "targets_v1.md": targets(results, "carp/Ring-v1"), "recipes_v1.md": recipes(),
             "from_scratch_v1.md": from_scratch_time(), "transfer.md": transfer(results), "tasks_v1.md": tasks(results),
             "tasks_trained.md": tasks_trained(leaderboard_dir),
             "performance.md": performance(),
             "test_suite.md": suite_times()}
    return [write_if_changed(out / "fragments" / name, text) for name, text in parts.items()]
