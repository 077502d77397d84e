"""Claims about recipes, not runs (issue 26): every training seed of a from-scratch run
scored on the board protocol's episodes (``carp-bench reproduce recipes``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from carp_bench.experiments.recipes import recipe_table, score_recipes
from carp_bench.scoring.stats import t_interval, t_quantile

EPISODES = 6
#: The tests of the session's tiny run go to one xdist worker (with test_from_scratch.py's
#: and test_development.py's), so that it is trained once and nobody waits for it.
SHARES_TINY_RUN = pytest.mark.xdist_group("tiny-scratch")


@pytest.fixture(scope="module")
def tiny_copy(tiny_scratch):
    """A finished tiny run on carp/Ring-v1 (δ = 100): the session's (TINY_BUDGET,
    tests/scratch_run.py), which these tests only read."""
    return Path(tiny_scratch["out"])


@pytest.fixture(scope="module")
def scores(tiny_copy):
    before = {p: p.stat().st_mtime_ns for p in tiny_copy.rglob("*")}
    scored = score_recipes(tiny_copy, episodes=EPISODES, progress=False)
    assert {p: p.stat().st_mtime_ns for p in tiny_copy.rglob("*")} == before  # DIR only read
    return scored


@SHARES_TINY_RUN
@pytest.mark.slow
def test_every_seed_is_scored_on_the_board_protocols_episodes(tiny_copy, scores):
    from carp_bench.baselines import load_trained
    from carp_bench.evaluation import evaluate
    from carp_bench.leaderboard.protocol import get_protocol

    state = json.loads((tiny_copy / "progress.json").read_text())
    budget = state["budget"]
    protocol = get_protocol("carp/Ring-v1")
    assert scores["protocol"] == protocol.full_id and scores["backend"] == "numba"
    assert scores["episodes"] == [e.seed for e in protocol.episodes[:EPISODES]]
    expected = {"pcp": budget["pcp_seeds"], "pcp-osl": budget["pcp_osl_seeds"],
                **{v: budget["residual_seeds"] for v in ("rp", "ta-rp", "perp")}}
    for name, seeds in expected.items():
        cell = scores["policies"][name][100]
        assert list(cell["seeds"]) == [f"seed{k}" for k in seeds]
        assert all(len(cfs) == EPISODES and None not in cfs for cfs in cell["seeds"].values())
        assert cell["shipped"] == state["done"][f"{name}-d100"]["best"] and cell["shipped_matches"]
        # the shipped seed, loaded from the self-contained shipped folder, scores the same
        shipped = evaluate(load_trained(tiny_copy / name, 100, "carp/Ring-v1"), "carp/Ring-v1",
                           100, seeds=scores["episodes"],
                           traits=[e.traits for e in protocol.episodes[:EPISODES]],
                           progress=False).episodes
        assert [r["cf"] for r in shipped] == cell["seeds"][cell["shipped"]]
    assert {"idm", "adaptive-offset", "oracle-offset"} <= set(scores["references"])


@SHARES_TINY_RUN
@pytest.mark.slow
def test_the_recipe_table_is_the_arithmetic_of_its_seeds(scores):
    rows = {r["policy"]: r for r in recipe_table(scores)}
    for name, row in rows.items():
        cell = scores["policies"][name][100]
        per_seed = {s: float(np.mean(v)) for s, v in cell["seeds"].items()}
        assert row["seeds"] == pytest.approx(per_seed)
        assert row["mean"] == pytest.approx(np.mean(list(per_seed.values())))
        assert row["shipped"] == cell["shipped"]
        assert row["shipped_cf"] == pytest.approx(per_seed[cell["shipped"]])
        if len(per_seed) < 2:  # one seed: no spread, no interval, no verdict
            assert row["std"] is None and row["ci"] is None
            assert not any(c["holds"] for c in row["comparisons"])
            continue
        values = np.array(list(per_seed.values()))
        assert row["std"] == pytest.approx(values.std(ddof=1))
        half = t_quantile(0.975, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values))
        assert row["ci"] == pytest.approx((values.mean() - half, values.mean() + half))
        for c in row["comparisons"]:
            ref = np.array(scores["references"][c["reference"]][100])
            diffs = {s: float(np.mean(np.array(v) - ref)) for s, v in cell["seeds"].items()}
            assert c["per_seed"] == pytest.approx(diffs)
            assert c["mean"] == pytest.approx(row["mean"] - ref.mean())


@SHARES_TINY_RUN
@pytest.mark.slow
def test_the_verdict_flips_when_the_margin_moves(scores):
    for row in recipe_table(scores):
        for c in row["comparisons"]:
            if c["ci"] is None:
                continue
            low = c["ci"][0]
            again = {(r["policy"], k["reference"]): k for r in recipe_table(scores, low - 0.01)
                     for k in r["comparisons"]}
            assert again[row["policy"], c["reference"]]["holds"]
            again = {(r["policy"], k["reference"]): k for r in recipe_table(scores, low + 0.01)
                     for k in r["comparisons"]}
            assert not again[row["policy"], c["reference"]]["holds"]


def test_the_recipe_fails_where_only_the_shipped_seed_beats_the_reference():
    """The shipped seed beats the reference by 0.5 on every episode; the other two seeds
    lose: the recipe's mean over seeds is below the reference and its verdict fails."""
    n = 4
    scores = {"policies": {"rp": {50: {"shipped": "seed0", "shipped_matches": True, "seeds": {
        "seed0": [6.0] * n, "seed1": [5.0] * n, "seed2": [5.1] * n}}}},
        "references": {"idm": {50: [5.5] * n}, "adaptive-offset": {50: [5.2] * n}}}
    (row,) = recipe_table(scores)
    vs = {c["reference"]: c for c in row["comparisons"]}
    assert set(vs) == {"idm", "adaptive-offset"}  # best-constant was not scored
    assert vs["idm"]["per_seed"] == pytest.approx({"seed0": 0.5, "seed1": -0.5, "seed2": -0.4})
    assert vs["idm"]["mean"] == pytest.approx(-0.4 / 3) and not vs["idm"]["holds"]
    assert row["shipped_cf"] == 6.0 and row["mean"] == pytest.approx(16.1 / 3)
    # a margin the interval clears, and one it does not
    low = vs["adaptive-offset"]["ci"][0]
    assert {c["reference"]: c["holds"] for c in recipe_table(scores, low - 1e-6)[0]["comparisons"]} \
        == {"idm": False, "adaptive-offset": True}


def test_the_t_interval_and_quantile():
    # Student's t 0.975-quantiles (the classic tables) and the normal limit
    for df, q in ((1, 12.7062), (2, 4.3027), (4, 2.7764), (9, 2.2622), (29, 2.0452)):
        assert t_quantile(0.975, df) == pytest.approx(q, abs=1e-4)
    assert t_quantile(0.975, 10_000) == pytest.approx(1.95996, abs=1e-3)
    assert t_quantile(0.025, 3) == pytest.approx(-t_quantile(0.975, 3))
    x = [1.0, 2.0, 4.0]
    t = t_interval(x)
    half = t_quantile(0.975, 2) * np.std(x, ddof=1) / math.sqrt(3)
    assert (t["low"], t["high"]) == pytest.approx((7 / 3 - half, 7 / 3 + half))
    assert t_interval([3.0])["low"] is None
    with pytest.raises(ValueError, match="df=0 is invalid; allowed: an integer >= 1"):
        t_quantile(0.9, 0)
    scipy_stats = pytest.importorskip("scipy.stats")
    for df in (1, 2, 5, 50):
        assert t_quantile(0.975, df) == pytest.approx(scipy_stats.t.ppf(0.975, df), abs=1e-9)


@SHARES_TINY_RUN
@pytest.mark.slow
def test_the_cli_prints_the_recipes_with_the_backend(tiny_copy, capsys):
    from carp_bench.cli import main
    from carp_bench.experiments.reproduce import reproduce

    assert main(["reproduce", "recipes", "--out", str(tiny_copy), "--episodes", "3",
                 "--backend", "numpy", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "backend numpy (as the protocol)" in text and "holds for the recipe" in text
    assert "seed0" in text and "0*:" in text  # the shipped seed is starred
    with pytest.raises(ValueError, match="`reproduce recipes` needs --out DIR"):
        reproduce("recipes")
