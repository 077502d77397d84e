"""The penetration tasks' headroom table: every policy on each version-1 road of several
lanes against the two nulls, paired over the board's episodes.

A road of several lanes is a task only where a privileged reference beats the nulls
(SPEC section 12); this table shows it, and where each other policy (the rules, the ring's
baselines transferred, the road's own learned advisors) stands. A row is one policy at one
hold length on one board: its mean system score and, against ``idm`` and against
``best-constant``, the mean paired difference of the system score over the episodes both
scored with its 95 % bootstrap interval
(:func:`~carp_bench.leaderboard.verdicts.paired_difference`, seeded), and the verdicts.
Read from the boards' result files (``carp-bench reproduce tasks``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

__all__ = ["TASK_SCENARIOS", "headroom_rows", "format_headroom", "trained_rows",
           "format_trained"]

#: The penetration tasks, in the README's order.
TASK_SCENARIOS: tuple[str, ...] = ("carp/RingTwoLane-v1", "carp/Highway-v1", "carp/Merge-v1")


def headroom_rows(results: Sequence[dict], holds: Sequence[int] = (50, 70, 100),
                  scenarios: Sequence[str] = TASK_SCENARIOS) -> list[dict]:
    """One row per (board, hold, policy other than a null): ``board``, ``hold``, ``policy``,
    ``privileged``, ``learned``, ``score`` (mean system score), ``vs_idm`` and
    ``vs_best_constant`` (``(mean, low, high)`` paired differences, or None), and
    ``beats_nulls`` (both intervals above 0). Rows of a board sorted by score, best first."""
    from carp_bench.leaderboard.protocol import board_score
    from carp_bench.leaderboard.verdicts import _published, is_learned, paired_difference, verdict
    from carp_bench.policies import NULL_POLICIES

    rows = []
    for board in scenarios:
        score = board_score(board)
        by_name = _published(results, board)
        nulls = {n: by_name.get(n) for n in NULL_POLICIES}
        for hold in holds:
            mine = []
            for name, result in by_name.items():
                entry = result["results"].get(str(hold))
                if name in NULL_POLICIES or entry is None:
                    continue
                pairs = {n: (paired_difference(result, ref, hold, score) if ref else None)
                         for n, ref in nulls.items()}
                mine.append({"board": board, "hold": hold, "policy": name,
                             "privileged": bool(result["submission"].get("observe_traits")),
                             "learned": is_learned(result),
                             "score": entry["aggregates"][score]["mean"],
                             "vs_idm": pairs["idm"], "vs_best_constant": pairs["best-constant"],
                             "beats_nulls": all(verdict(p) == "beats" for p in pairs.values())})
            rows += sorted(mine, key=lambda r: -r["score"])
    return rows


def format_headroom(rows: Sequence[dict], markdown: bool = False) -> str:
    """The rows as one table per board and hold length (text, or Markdown)."""
    from carp_bench.tables import format_table, markdown_table

    def pair(p) -> str:
        return "—" if p is None else f"{p[0]:+.3f} [{p[1]:+.3f}, {p[2]:+.3f}]"

    columns = [("policy", "policy"), ("score", "system score"), ("idm", "− idm [95 % CI]"),
               ("best", "− best-constant [95 % CI]"), ("verdict", "beats both nulls")]
    out = []
    for key in dict.fromkeys((r["board"], r["hold"]) for r in rows):
        table = [{"policy": r["policy"] + (" 🔑" if r["privileged"] else "")
                  + (" (learned)" if r["learned"] else ""),
                  "score": f"{r['score']:.3f}", "idm": pair(r["vs_idm"]),
                  "best": pair(r["vs_best_constant"]), "verdict": "yes" if r["beats_nulls"] else "no"}
                 for r in rows if (r["board"], r["hold"]) == key]
        out.append(f"{key[0]}, δ = {key[1]}: system score, paired over the board's episodes "
                   "(🔑 observes the true traits)\n\n"
                   + (markdown_table if markdown else format_table)(table, columns))
    return "\n\n".join(out)


def trained_rows(submissions_dir: str | Path,
                 scenarios: Sequence[str] = TASK_SCENARIOS) -> list[dict]:
    """One row per advisor trained on a task road itself (a ``trained`` submission under
    ``submissions_dir/<scenario id>/``, at δ = 50): ``board``, ``policy``, ``what`` (the
    trainer and its base), ``privileged``, ``samples`` (advisor holds trained on),
    ``train_s`` (the training's wall time [s], as its config recorded it) and ``command``
    where the config keeps it."""
    rows = []
    for board in scenarios:
        root = Path(submissions_dir) / board
        for manifest_path in sorted(root.glob("*/manifest.json")):
            manifest = json.loads(manifest_path.read_text())
            if manifest.get("kind") != "trained" or manifest.get("scenario") != board:
                continue
            folder = manifest_path.parent / manifest["policy"]["50"]["path"]
            config = json.loads((folder / "config.json").read_text())
            if config.get("scenario") != board:
                continue  # trained elsewhere: the transfer table's, not this one's
            rows.append({"board": board, "policy": manifest["name"], "what": _trainer(folder, config),
                         "privileged": bool(manifest.get("observe_traits")
                                            or config.get("observe_traits")),
                         "samples": int(config.get("timesteps", config.get("total_timesteps", 0))),
                         "train_s": float(config["train_seconds"]),
                         "command": config.get("command", "")})
    return rows


def _trainer(folder: Path, config: dict) -> str:
    """What trained the policy of ``config``, and over which base."""
    if config.get("kind") == "pcp":
        return (f"shared advisor ({config.get('algo', '').upper()}, reward "
                f"{config.get('reward')}, {config.get('n_copies')} rings)")
    base_config = folder / (config.get("base_path") or "base") / "config.json"
    base = json.loads(base_config.read_text()) if base_config.is_file() else {}
    if "constant_advice_mps" in base:
        over = f"over constant {base['constant_advice_mps']:g} m/s (the road's v*)"
    else:
        over = f"over {base.get('scenario', 'the ring')}'s pcp-osl"
    start = " fine-tuned from a ring run" if config.get("start_from") else ""
    name = {"rp": "RP", "ta-rp": "TA-RP", "perp": "PeRP"}.get(config["variant"], config["variant"])
    rings = f"{config.get('num_envs')} rings"
    if config.get("train_num_advised"):
        rings += f" of {config['train_num_advised']} advised"
    return (f"{name} ({config.get('algo', '').upper()}, reward "
            f"{config.get('reward')}, {rings}) {over}{start}")


def format_trained(rows: Sequence[dict], markdown: bool = False) -> str:
    """The rows as one table (text, or Markdown)."""
    from carp_bench.tables import format_table, markdown_table

    columns = [("board", "road"), ("policy", "policy"), ("what", "trained as"),
               ("samples", "samples (advisor holds)"), ("time", "training time (the run kept)")]
    table = [{"board": r["board"], "policy": r["policy"] + (" 🔑" if r["privileged"] else ""),
              "what": r["what"], "samples": f"{r['samples']:,}",
              "time": f"{r['train_s']:.0f} s ({r['train_s'] / 60:.1f} min)"} for r in rows]
    return (markdown_table if markdown else format_table)(table, columns)
