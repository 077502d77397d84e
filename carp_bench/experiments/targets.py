"""Do the learned baselines beat the rules with the same information? (issues 10 and 26)

Read from a board's results (``leaderboards/<scenario id>/*.json``; the headline targets
were set on ``carp/Ring-v0``): its episodes (the protocol's seed root, 100 per δ, traits
stratified) are the test set, read only to score. Training and selection read the
scenario's development protocol (:mod:`carp_bench.development`, SPEC section 13): the
training rings' stream (:func:`~carp_bench.development.training_seeder`), the validation
episodes that pick a seed, the OSL sweep's and the DTI datasets', every seed in
``[2**32, 2**33)`` where no board seed lies (``tests/test_development.py`` fails if a
training or selection path draws any other). The weights shipped before version 1 were
trained and picked on episodes of the old rule (rings from ``EpisodeSeeder((run_seed,
ring))``, validation run seed 10 000: seeds below 2**32, disjoint from the board's but not
from its range). The headline targets (:data:`TARGETS`), for each hold length δ:

* **TA-RP vs oracle-offset** (both see the true traits): TA-RP's mean CF at least the
  oracle's minus 0.1, and at every offset at least the oracle's minus 0.3;
* **PeRP vs adaptive-offset** (neither sees the traits; PeRP infers them through DTI):
  PeRP's mean CF above the rule's;
* **RP above both nulls** (``idm``, no advice, and ``best-constant``), and RP and PeRP
  above ``idm`` at every offset.

Each check gives the figures and whether it holds; CIs are the board's IQM bootstrap
intervals (overall) and mean ± 1.96 std / sqrt(n) (per offset). A mean check also gives
the paired difference (:func:`~carp_bench.leaderboard.verdicts.paired_difference`): every
policy on the board plays the same episode seeds, so the per-episode differences of CF,
averaged, with a 95 % bootstrap interval over episodes, say whether a "beats" is more than
noise (``ci_holds``).

Beyond the headline, every learned result of a board is judged against the nulls and the
rule with its information (:func:`~carp_bench.leaderboard.verdicts.policy_verdicts`,
printed by :func:`format_verdicts`); the board labels those that do not beat one.
"""

from __future__ import annotations

import math

from carp_bench.leaderboard.verdicts import PAIRED_RESAMPLES, paired_difference

__all__ = ["TARGETS", "check_targets", "format_targets", "paired_difference", "PAIRED_RESAMPLES",
           "format_verdicts"]

#: ``(policy, reference, kind, margin)``: ``kind`` "mean" compares mean CFs, "offsets"
#: compares every offset's mean CF; the policy must reach ``reference + margin`` (the
#: margin is negative for "within").
TARGETS = (
    ("ta-rp", "oracle-offset", "mean", -0.1),
    ("ta-rp", "oracle-offset", "offsets", -0.3),
    ("perp", "adaptive-offset", "mean", 0.0),
    ("rp", "idm", "mean", 0.0),
    ("rp", "best-constant", "mean", 0.0),
    ("rp", "idm", "offsets", 0.0),
    ("perp", "idm", "mean", 0.0),
    ("perp", "idm", "offsets", 0.0),
)


def _half_width(cell: dict) -> float:
    return 1.96 * cell["std"] / math.sqrt(max(cell["episodes"], 1))


def check_targets(results: list[dict], holds=(50, 70, 100), scenario: str = "carp/Ring-v0"
                  ) -> list[dict]:
    """One row per (target, δ): ``policy``, ``reference``, ``kind``, ``hold``, ``margin``,
    ``policy_cf``/``reference_cf`` (mean, or the worst offset's), ``worst_offset``,
    ``policy_ci``/``reference_ci`` ((IQM, low, high) for "mean"; the 95 % half-width of
    the offset's mean for "offsets"), ``gap`` (policy − reference − margin at its worst;
    >= 0 holds, > 0 for a strict "beats"), ``paired`` (:func:`paired_difference` for
    "mean"; ``None`` for "offsets" or without episode records), ``holds`` (on the means) and
    ``ci_holds`` (on the paired interval: its lower end above the margin, at or above it
    for a "within"; ``None`` without a paired difference). Targets whose policies have no
    result are left out."""
    from carp_bench.experiments.table1 import cf_by_offset
    from carp_bench.leaderboard.protocol import board_of

    by_name = {r["submission"]["name"]: r for r in results if board_of(r) == scenario}
    by_offset = cf_by_offset(results, holds, scenario)
    rows = []
    for policy, reference, kind, margin in TARGETS:
        if policy not in by_name or reference not in by_name:
            continue
        for d in holds:
            p = by_name[policy]["results"].get(str(d))
            q = by_name[reference]["results"].get(str(d))
            if p is None or q is None:
                continue
            row = {"policy": policy, "reference": reference, "kind": kind, "hold": d,
                   "margin": margin}
            if kind == "mean":
                pc, qc = p["aggregates"]["cf"], q["aggregates"]["cf"]
                row.update(policy_cf=pc["mean"], reference_cf=qc["mean"],
                           policy_ci=(pc["iqm"], *pc["iqm_ci"]),
                           reference_ci=(qc["iqm"], *qc["iqm_ci"]),
                           worst_offset=None, gap=pc["mean"] - qc["mean"] - margin,
                           paired=paired_difference(by_name[policy], by_name[reference], d))
            else:
                po, qo = by_offset[policy][d], by_offset[reference][d]
                gaps = {o: po[o]["mean"] - qo[o]["mean"] - margin for o in po if o in qo}
                worst = min(gaps, key=gaps.get)
                row.update(policy_cf=po[worst]["mean"], reference_cf=qo[worst]["mean"],
                           policy_ci=_half_width(po[worst]), reference_ci=_half_width(qo[worst]),
                           worst_offset=worst, gap=gaps[worst], paired=None)
            strict = margin == 0.0  # "beats" is strict; "within" admits equality
            row["holds"] = row["gap"] > 0 if strict else row["gap"] >= 0
            paired = row["paired"]
            row["ci_holds"] = (None if paired is None else
                               paired[1] > margin if strict else paired[1] >= margin)
            rows.append(row)
    return rows


def _statement(row: dict) -> str:
    p, r = row["policy"], row["reference"]
    claim = f"{p} ≥ {r} − {-row['margin']:g}" if row["margin"] < 0 else f"{p} > {r}"
    return claim + (" (mean CF)" if row["kind"] == "mean" else " at every offset")


def _cell(cf: float, ci) -> str:
    if ci is None:
        return f"{cf:.2f}"
    if isinstance(ci, (list, tuple)):
        return f"{cf:.2f} (IQM {ci[0]:.2f} [{ci[1]:.2f}, {ci[2]:.2f}])"
    return f"{cf:.2f} ± {ci:.2f}"


def format_targets(rows: list[dict], markdown: bool = False) -> str:
    from carp_bench.tables import format_table, markdown_table

    table = []
    for r in rows:
        where = "" if r["worst_offset"] is None else f"worst offset {r['worst_offset']:+g} m/s: "
        table.append({"target": _statement(r), "hold": str(r["hold"]),
                      "figures": where + f"{_cell(r['policy_cf'], r['policy_ci'])} vs "
                                         f"{_cell(r['reference_cf'], r['reference_ci'])}",
                      "paired": ("—" if r.get("paired") is None else
                                 "{:+.2f} [{:+.2f}, {:+.2f}]".format(*r["paired"])),
                      "gap": f"{r['gap']:+.2f}", "holds": "yes" if r["holds"] else "no",
                      "ci": {None: "—", True: "yes", False: "no"}[r.get("ci_holds")]})
    cols = [("target", "target"), ("hold", "δ"), ("figures", "policy vs reference CF"),
            ("paired", "paired difference [95 % CI]"), ("gap", "margin to the target"),
            ("holds", "holds"), ("ci", "holds with the CI")]
    return markdown_table(table, cols) if markdown else format_table(table, cols)


_ROLE = {"null": "null", "rule": "rule with its information"}


def format_verdicts(rows: list[dict], markdown: bool = False) -> str:
    """The per-policy verdicts (:func:`~carp_bench.leaderboard.verdicts.policy_verdicts`)
    as a table: policy, δ, reference (and its role), both mean CFs, the paired difference
    with its 95 % CI and the verdict."""
    from carp_bench.tables import format_table, markdown_table

    table = [{"policy": r["policy"] + (" (privileged)" if r["privileged"] else ""),
              "hold": str(r["hold"]), "reference": f"{r['reference']} ({_ROLE[r['role']]})",
              "figures": f"{r['policy_cf']:.2f} vs {r['reference_cf']:.2f}",
              "paired": ("—" if r["paired"] is None else
                         "{:+.2f} [{:+.2f}, {:+.2f}]".format(*r["paired"])),
              "verdict": r["verdict"]} for r in rows]
    cols = [("policy", "policy"), ("hold", "δ"), ("reference", "reference"),
            ("figures", "mean CF, policy vs reference"),
            ("paired", "paired difference [95 % CI]"), ("verdict", "verdict")]
    return markdown_table(table, cols) if markdown else format_table(table, cols)
