"""The transfer tables: every policy on every road, read from the scenarios' boards.

Rows are policies, columns scenarios; a cell is the policy's IQM of the board's score
(:func:`~carp_bench.leaderboard.protocol.board_score`: the advised vehicle's CF on the
rings and on version 0 of every road, the system score on version 1 of the roads of
several lanes) with its 95 % stratified-bootstrap CI under that scenario's published
protocol, at one hold length (the board's own numbers: ``carp-bench submit --builtin all
--scenario ID`` scores them, ``carp-bench verify`` re-scores them). Two tables, one per
version (:data:`TRANSFER_VERSIONS`): a policy trained on one road is scored on the others
with the same weights (a transfer; observations normalised by each scenario's own
``h_max_m`` and ``max_advice_mps``): the ring's baselines (PCP, RP, TA-RP, PeRP, the DTI)
on every road, a road's own ones on the ring.
"""

from __future__ import annotations

from typing import Sequence

__all__ = ["TRANSFER_SCENARIOS", "TRANSFER_SCENARIOS_V1", "TRANSFER_VERSIONS",
           "transfer_table", "format_transfer_table"]

#: The columns of version 0, in order: the paper's ring first.
TRANSFER_SCENARIOS: tuple[str, ...] = ("carp/Ring-v0", "carp/RingTwoLane-v0", "carp/Merge-v0",
                                       "carp/Highway-v0")
#: The columns of version 1: the ring, then the penetration tasks.
TRANSFER_SCENARIOS_V1: tuple[str, ...] = ("carp/Ring-v1", "carp/RingTwoLane-v1", "carp/Merge-v1",
                                          "carp/Highway-v1")
#: The tables of ``carp-bench reproduce transfer``, by version, version 1 first.
TRANSFER_VERSIONS: dict[int, tuple[str, ...]] = {1: TRANSFER_SCENARIOS_V1, 0: TRANSFER_SCENARIOS}


def transfer_table(results: Sequence[dict], hold: int = 50,
                   scenarios: Sequence[str] = TRANSFER_SCENARIOS) -> dict[str, dict[str, dict]]:
    """``{policy: {scenario: {"iqm", "lo", "hi", "mean", "score", "system_mu",
    "privileged"}}}`` from the published, complete results at hold length ``hold`` of each
    scenario's own board (not a further protocol's, such as the history board); ``score``
    names the board's score the cell holds."""
    from carp_bench.leaderboard.protocol import board_of, board_score

    scores = {s: board_score(s) for s in scenarios}
    table: dict[str, dict[str, dict]] = {}
    for r in results:
        if (board_of(r) not in scenarios or not r["protocol"].get("published")
                or not r.get("complete") or str(hold) not in r["results"]):
            continue
        agg = r["results"][str(hold)]["aggregates"]
        score = scores[board_of(r)]
        cf = agg[score]
        table.setdefault(r["submission"]["name"], {})[r["scenario"]] = {
            "iqm": cf["iqm"], "lo": cf["iqm_ci"][0], "hi": cf["iqm_ci"][1], "mean": cf["mean"],
            "score": score, "system_mu": agg["system_mean_speed_mps"]["mean"],
            "privileged": bool(r["submission"].get("observe_traits"))}
    return table


def format_transfer_table(table: dict[str, dict[str, dict]], hold: int = 50,
                          scenarios: Sequence[str] = TRANSFER_SCENARIOS,
                          markdown: bool = False) -> str:
    """The table as text (or Markdown): rows sorted by their first scenario's IQM, the
    best cell of each column marked with ``*``; a policy that observes the true traits
    gets a 🔑."""
    from carp_bench.tables import format_table, markdown_table

    first = scenarios[0]
    names = sorted(table, key=lambda n: -table[n].get(first, {"iqm": float("-inf")})["iqm"])
    best = {s: max((table[n][s]["iqm"] for n in names if s in table[n]), default=None)
            for s in scenarios}

    def cell(name: str, s: str) -> str:
        c = table[name].get(s)
        if c is None:
            return "—"
        star = "*" if c["iqm"] == best[s] else ""
        return f"{c['iqm']:.2f}{star} [{c['lo']:.2f}, {c['hi']:.2f}]"

    columns = [("policy", "policy")] + [(s, s.split("/", 1)[1]) for s in scenarios]
    rows = []
    for n in names:
        key = " 🔑" if any(c["privileged"] for c in table[n].values()) else ""
        rows.append({"policy": n + key, **{s: cell(n, s) for s in scenarios}})
    from carp_bench.leaderboard.protocol import board_score
    from carp_bench.scoring.metrics import metric

    what = ", ".join(f"{s.split('/', 1)[1]}: {metric(board_score(s)).label}" for s in scenarios
                     if board_score(s) != "cf")
    title = (f"IQM of the board's score [95 % CI] at δ = {hold}, each scenario's board protocol "
             f"(CF{'; ' + what if what else ''}; * best in its column; 🔑 observes the true "
             "traits)")
    text = (markdown_table if markdown else format_table)(rows, columns)
    return title + "\n\n" + text
