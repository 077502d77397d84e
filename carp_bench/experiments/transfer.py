"""The transfer table: every policy on every road, read from the scenarios' boards.

Rows are policies, columns scenarios; a cell is the policy's IQM CF with its 95 %
stratified-bootstrap CI under that scenario's published protocol, at one hold length
(the board's own numbers: ``carp-bench submit --builtin all --scenario ID`` scores them,
``carp-bench verify`` re-scores them). The learned baselines (PCP, RP, TA-RP, PeRP, the
DTI) were trained on ``carp/Ring-v0`` only, so their cells off the ring are a transfer: the
same weights, observations normalised by each scenario's own ``h_max_m`` and
``max_advice_mps``.
"""

from __future__ import annotations

from typing import Sequence

__all__ = ["TRANSFER_SCENARIOS", "transfer_table", "format_transfer_table"]

#: The columns, in order: the paper's ring first.
TRANSFER_SCENARIOS: tuple[str, ...] = ("carp/Ring-v0", "carp/RingTwoLane-v0", "carp/Merge-v0",
                                       "carp/Highway-v0")


def transfer_table(results: Sequence[dict], hold: int = 50,
                   scenarios: Sequence[str] = TRANSFER_SCENARIOS) -> dict[str, dict[str, dict]]:
    """``{policy: {scenario: {"iqm", "lo", "hi", "mean", "system_mu", "privileged"}}}`` from the
    published, complete results at hold length ``hold`` of each scenario's own board (not
    a further protocol's, such as the history board)."""
    from carp_bench.leaderboard.protocol import board_of

    table: dict[str, dict[str, dict]] = {}
    for r in results:
        if (board_of(r) not in scenarios or not r["protocol"].get("published")
                or not r.get("complete") or str(hold) not in r["results"]):
            continue
        agg = r["results"][str(hold)]["aggregates"]
        cf = agg["cf"]
        table.setdefault(r["submission"]["name"], {})[r["scenario"]] = {
            "iqm": cf["iqm"], "lo": cf["iqm_ci"][0], "hi": cf["iqm_ci"][1], "mean": cf["mean"],
            "system_mu": agg["system_mean_speed_mps"]["mean"],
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
    title = (f"IQM CF [95 % CI] at δ = {hold}, each scenario's board protocol "
             "(* best in its column; 🔑 observes the true traits)")
    text = (markdown_table if markdown else format_table)(rows, columns)
    return title + "\n\n" + text
