"""The transfer table reads each road's board: one row per policy, one cell per road."""

from __future__ import annotations

import json
from pathlib import Path

from carp_bench.experiments.transfer import (TRANSFER_SCENARIOS, format_transfer_table,
                                             transfer_table)
from carp_bench.leaderboard.render import load_results

BOARD = Path(__file__).resolve().parents[1] / "leaderboards"


def test_cells_are_the_boards_numbers_and_missing_roads_are_marked():
    results = load_results(BOARD)
    table = transfer_table(results, 50)
    assert set(table["idm"]) == set(TRANSFER_SCENARIOS)
    for r in results:
        if r["submission"]["name"] == "idm" and r["scenario"] in TRANSFER_SCENARIOS:
            cf = r["results"]["50"]["aggregates"]["cf"]
            cell = table["idm"][r["scenario"]]
            assert (cell["iqm"], cell["lo"], cell["hi"]) == (cf["iqm"], *cf["iqm_ci"])
    assert "carp/Ring-v0" not in table["rp-own"]  # trained on the other roads only
    text = format_transfer_table(table, 50, markdown=True)
    rows = {line.split(" | ")[0].strip("| "): line for line in text.splitlines()
            if line.startswith("| ") and not line.startswith("| policy")}
    assert "—" in rows["rp-own"] and "oracle-offset 🔑" in rows
    best_highway = max(table, key=lambda n: table[n].get("carp/Highway-v0", {"iqm": -9})["iqm"])
    assert f"{table[best_highway]['carp/Highway-v0']['iqm']:.2f}*" in rows[best_highway]
    assert transfer_table(results, 70).keys().isdisjoint({"rp-own"})  # δ = 70: the ring only


def test_the_version1_table_holds_each_boards_own_score():
    """Version 1: the ring's cells are CF, the penetration tasks' the system score, each
    the board's own aggregate; the ring's learned baselines are on every road (a transfer
    of carp/Ring-v1's weights)."""
    from carp_bench.experiments.transfer import TRANSFER_SCENARIOS_V1
    from carp_bench.leaderboard.protocol import board_score

    results = load_results(BOARD)
    table = transfer_table(results, 50, TRANSFER_SCENARIOS_V1)
    checked = 0
    for r in results:
        if r["scenario"] not in TRANSFER_SCENARIOS_V1 or not r.get("complete"):
            continue
        score = board_score(r["scenario"])
        agg = r["results"]["50"]["aggregates"][score]
        cell = table[r["submission"]["name"]][r["scenario"]]
        assert cell["score"] == score
        assert (cell["iqm"], cell["lo"], cell["hi"], cell["mean"]) == (agg["iqm"], *agg["iqm_ci"],
                                                                      agg["mean"])
        checked += 1
    assert checked >= 4 * 6
    for name in ("rp", "ta-rp", "perp"):
        assert set(table[name]) == set(TRANSFER_SCENARIOS_V1), name
    for sid in TRANSFER_SCENARIOS_V1[1:]:
        manifest = json.loads((BOARD / "submissions" / sid / "rp" / "manifest.json").read_text())
        assert manifest["policy"]["options"] == {"weights_of": "carp/Ring-v1"}
    text = format_transfer_table(table, 50, TRANSFER_SCENARIOS_V1, markdown=True)
    assert "RingTwoLane-v1: system score" in text.splitlines()[0]
