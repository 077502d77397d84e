"""The targets check of issue 10 (``carp-bench reproduce targets``) on hand-made results."""

from __future__ import annotations

import pytest

from carp_bench.experiments.targets import check_targets, format_targets

OFFSETS = (-7.5, 0.0, 7.5)


def _result(name: str, mean: float, per_offset: dict[float, float], board="carp/Ring-v0"):
    rows = [{"offset_mps": o, "episodes": 10, "cf": {"mean": cf, "std": 0.1}}
            for o, cf in per_offset.items()]
    entry = {"aggregates": {"cf": {"mean": mean, "iqm": mean, "iqm_ci": [mean - 0.1, mean + 0.1]},
                            "per_trait": {"offset_mps": rows}}}
    return {"submission": {"name": name}, "scenario": "carp/Ring-v0", "board": board,
            "results": {"50": entry}}


def _rows(**results):
    return {(r["policy"], r["reference"], r["kind"]): r
            for r in check_targets(list(results.values()), holds=(50,))}


def test_each_target_compares_the_right_pair_with_its_margin():
    rows = _rows(
        ta=_result("ta-rp", 6.46, {-7.5: 6.3, 0.0: 6.4, 7.5: 6.21}),
        oracle=_result("oracle-offset", 6.55, {-7.5: 6.5, 0.0: 6.5, 7.5: 6.5}),
        perp=_result("perp", 6.2, {-7.5: 5.3, 0.0: 6.4, 7.5: 6.0}),
        adaptive=_result("adaptive-offset", 6.3, {-7.5: 6.0, 0.0: 6.5, 7.5: 6.0}),
        rp=_result("rp", 5.8, {-7.5: 5.6, 0.0: 5.7, 7.5: 5.50}),
        idm=_result("idm", 5.5, {-7.5: 5.4, 0.0: 5.5, 7.5: 5.5}))
    # TA-RP: 6.46 >= 6.55 - 0.1 holds; its worst offset is 0.29 below: within 0.3
    assert rows["ta-rp", "oracle-offset", "mean"]["holds"]
    offs = rows["ta-rp", "oracle-offset", "offsets"]
    assert offs["worst_offset"] == 7.5 and offs["gap"] == pytest.approx(0.01) and offs["holds"]
    # PeRP below the adaptive rule fails; above idm on the mean, but not at -7.5
    assert not rows["perp", "adaptive-offset", "mean"]["holds"]
    assert rows["perp", "idm", "mean"]["holds"]
    assert rows["perp", "idm", "offsets"]["worst_offset"] == -7.5
    assert not rows["perp", "idm", "offsets"]["holds"]
    # "beats" is strict: RP equal to idm at +7.5 does not beat it
    assert rows["rp", "idm", "offsets"]["worst_offset"] == 7.5
    assert not rows["rp", "idm", "offsets"]["holds"]
    text = format_targets(list(rows.values()), markdown=True)
    assert text.count("\n") == len(rows) + 1 and "| no |" in text and "| yes |" in text


def test_a_mean_target_gives_the_paired_difference_over_shared_episodes():
    """The paired difference averages policy minus reference CF over the episode seeds both
    played at that hold (others and failed episodes left out); its bootstrap interval is
    seeded and contains the mean, and is a point when every difference is equal."""
    from carp_bench.experiments.targets import paired_difference

    def episodes(cfs, hold=50, first_seed=0):
        return [{"seed": first_seed + i, "hold_steps": hold, "cf": c, "status": "ok"}
                for i, c in enumerate(cfs)]

    perp = _result("perp", 6.4, {0.0: 6.4})
    adaptive = _result("adaptive-offset", 6.3, {0.0: 6.3})
    perp["episodes"] = episodes([6.5, 6.1, 6.9, 6.0]) + episodes([1.0], hold=70)
    adaptive["episodes"] = (episodes([6.3, 6.2, 6.4]) + episodes([9.0], first_seed=10)
                            + [{"seed": 3, "hold_steps": 50, "cf": None, "status": "failed"}])
    mean, low, high = paired_difference(perp, adaptive, 50)
    assert mean == pytest.approx((0.2 - 0.1 + 0.5) / 3)  # seeds 0-2; 3 failed, 10 unshared
    assert low <= mean <= high and low < high
    assert paired_difference(perp, adaptive, 50) == (mean, low, high)
    adaptive["episodes"] = episodes([6.4, 6.0, 6.8, 5.9])
    assert paired_difference(perp, adaptive, 50) == pytest.approx((0.1, 0.1, 0.1))
    assert paired_difference(perp, adaptive, 100) is None
    row = _rows(perp=perp, adaptive=adaptive)["perp", "adaptive-offset", "mean"]
    assert row["paired"] == pytest.approx((0.1, 0.1, 0.1))
    assert "+0.10 [+0.10, +0.10]" in format_targets([row], markdown=True)


def test_results_of_other_boards_and_missing_policies_are_left_out():
    rows = check_targets([_result("ta-rp", 7.0, {0.0: 7.0}, board="carp/Ring-v0/history"),
                          _result("oracle-offset", 6.5, {0.0: 6.5}),
                          _result("rp", 5.8, {0.0: 5.8}), _result("idm", 5.5, {0.0: 5.5})],
                         holds=(50, 70))
    assert {(r["policy"], r["reference"]) for r in rows} == {("rp", "idm")}
    assert {r["hold"] for r in rows} == {50}


def test_the_boards_episodes_are_disjoint_from_training_and_selection_seeds():
    """The targets are read from the board's episodes: none of them is an episode a
    baseline is trained or selected on. Those come from the development protocol
    (training rings of run seeds 0-4, 64 rings, 400 episodes each; the validation, sweep
    and DTI streams), whose every seed lies in [2**32, 2**33), above every board seed.
    ``tests/test_development.py`` checks that the training paths draw nothing else."""
    from carp_bench.development import development_seeds, is_development_seed, training_seeder
    from carp_bench.leaderboard.protocol import get_protocol

    used = set()
    for stream in ("validation", "sweep"):
        used.update(development_seeds("carp/Ring-v0", 100, stream))
    for run_seed in range(5):
        for ring in range(64):
            seeder = training_seeder("carp/Ring-v0", run_seed, ring)
            used.update(seeder() for _ in range(400))
        used.update(development_seeds("carp/Ring-v0", 7 * 40, "dti", run=run_seed))
    assert all(is_development_seed(s) for s in used)
    board = {e.seed for e in get_protocol("carp/Ring-v0").episodes}
    assert len(board) == len(get_protocol("carp/Ring-v0").episodes)
    assert not board & used
    assert not any(is_development_seed(s) for s in board)


# ---------------------------------------------------------------- per-policy verdicts (issue 26)
from pathlib import Path  # noqa: E402

BOARDS = Path(__file__).resolve().parents[1] / "leaderboards"


def _board_rows(board: str):
    from carp_bench.leaderboard.render import load_results
    from carp_bench.leaderboard.verdicts import policy_verdicts

    results = load_results(BOARDS)
    return results, policy_verdicts(results, board)


def test_every_learned_result_of_the_ring_board_meets_the_nulls_and_its_rule():
    """On the committed carp/Ring-v0 board every learned baseline is judged at every δ
    against both nulls and the rule with its information (oracle-offset for TA-RP, which
    sees the traits; adaptive-offset for the others), and each verdict is what its own
    paired interval says."""
    from carp_bench.experiments.targets import paired_difference
    from carp_bench.leaderboard.protocol import board_of

    results, rows = _board_rows("carp/Ring-v0")
    by_name = {r["submission"]["name"]: r for r in results if board_of(r) == "carp/Ring-v0"}
    assert {r["policy"] for r in rows} == {"pcp", "pcp-osl", "rp", "ta-rp", "perp"}
    for r in rows:
        assert r["paired"] == paired_difference(by_name[r["policy"]], by_name[r["reference"]],
                                                r["hold"])
        mean, low, high = r["paired"]
        assert low <= mean <= high
        assert r["verdict"] == ("beats" if low > 0 else "below" if high < 0 else "tie")
        assert r["beats"] == (low > 0)
    pairs = {(r["policy"], r["hold"], r["reference"]) for r in rows}
    for policy in ("pcp", "pcp-osl", "rp", "ta-rp", "perp"):
        rule = "oracle-offset" if policy == "ta-rp" else "adaptive-offset"
        assert {(policy, d, ref) for d in (50, 70, 100)
                for ref in ("idm", "best-constant", rule)} <= pairs
    # What the board's data say: RP does not beat the best constant advice at any δ
    rp_constant = [r for r in rows if r["policy"] == "rp" and r["reference"] == "best-constant"]
    assert len(rp_constant) == 3 and not any(r["beats"] for r in rp_constant)


def test_the_report_covers_every_board_and_prints_the_verdicts_with_their_intervals():
    from carp_bench.experiments.reproduce import targets_report
    from carp_bench.leaderboard.verdicts import policy_verdicts

    rep = targets_report(BOARDS)
    assert {"carp/Ring-v0", "carp/Highway-v0", "carp/Merge-v0", "carp/RingTwoLane-v0"} <= set(rep.data)
    rows = rep.data["carp/Ring-v0"]["verdicts"]
    # the headline: RP above both nulls is a target now, judged on the means and with the CI
    headline = {(t["policy"], t["reference"], t["kind"], t["hold"]): t
                for t in rep.data["carp/Ring-v0"]["targets"]}
    for d in (50, 70, 100):
        t = headline["rp", "best-constant", "mean", d]
        assert t["ci_holds"] == (t["paired"][1] > 0)
    table = rep.text.split("carp/Ring-v0:")[1].split("Every learned result")[1].split("\ncarp/")[0]
    for r in rows:
        line = next(line for line in table.splitlines()
                    if line.startswith(r["policy"]) and f"  {r['hold']}  " in line
                    and f"{r['reference']} (" in line)
        assert "{:+.2f} [{:+.2f}, {:+.2f}]".format(*r["paired"]) in line
        assert line.rstrip().endswith(r["verdict"])
    only = targets_report(BOARDS, scenario="carp/Merge-v0")
    assert list(only.data) == ["carp/Merge-v0"]
    assert only.data["carp/Merge-v0"]["verdicts"] == policy_verdicts(
        [r for r in _board_rows("carp/Merge-v0")[0]], "carp/Merge-v0", (50, 70, 100))


def test_the_board_labels_exactly_the_learned_results_that_do_not_beat_a_reference():
    """The README's rows carry the label exactly where the verdict from the board's own
    results fails: the rule's label where the rule is not beaten, the null's where a null
    is not (the docs pages: ``tests/test_docs.py``)."""
    from carp_bench.leaderboard.protocol import board_of
    from carp_bench.leaderboard.render import (
        NULL_LABEL, RULE_LABEL, _holds, load_results, ranked, render_markdown,
    )
    from carp_bench.leaderboard.verdicts import policy_verdicts

    results = load_results(BOARDS)
    readme = render_markdown(results)
    checked = 0
    for board in sorted({board_of(r) for r in results}):
        rows = policy_verdicts(results, board)
        section = readme.split(f"\n## {board}\n")[1].split("\n## ")[0]
        for hold in _holds([r for r in results if board_of(r) == board], board):
            table = section.split(f"### δ = {hold}\n")[1].split("\n\n")[0]
            for r, _ in ranked(results, board, hold):
                name = r["submission"]["name"]
                mine = [v for v in rows if v["policy"] == name and v["hold"] == hold]
                failed = {v["role"] for v in mine if not v["beats"]}
                line = next(line for line in table.splitlines() if f"[{name}](" in line)
                assert (RULE_LABEL in line) == ("rule" in failed), (board, hold, name)
                assert (NULL_LABEL in line) == ("null" in failed), (board, hold, name)
                checked += bool(failed)
    assert checked  # some learned result on the committed boards is labelled


def test_a_learned_result_that_beats_every_reference_carries_no_label():
    from carp_bench.leaderboard.verdicts import NULL_LABEL, RULE_LABEL, board_labels

    def result(name, cfs, **sub):
        return {"submission": {"name": name, "kind": "builtin", **sub}, "board": "carp/Ring-v0",
                "scenario": "carp/Ring-v0", "protocol": {"published": True},
                "results": {"50": {"aggregates": {"cf": {"mean": sum(cfs) / len(cfs)}}}},
                "episodes": [{"seed": i, "hold_steps": 50, "cf": c, "status": "ok"}
                             for i, c in enumerate(cfs)]}

    base = [5.0, 5.2, 4.9, 5.1, 5.3, 5.0]
    refs = [result("idm", base), result("best-constant", [c + 0.1 for c in base]),
            result("adaptive-offset", [c + 0.5 for c in base]),
            result("oracle-offset", [c + 0.5 for c in base], observe_traits=True)]
    good = result("perp", [c + 0.6 + 0.01 * i for i, c in enumerate(base)])
    meh = result("rp", [c + 0.3 + 0.01 * i for i, c in enumerate(base)])
    privileged = result("ta-rp", [c + 0.4 for c in base], observe_traits=True)
    labels = board_labels(refs + [good, meh, privileged], "carp/Ring-v0", 50)
    assert "perp" not in labels  # beats idm, best-constant and adaptive-offset
    assert labels["rp"] == [f"{RULE_LABEL} (adaptive-offset)"]  # above the nulls only
    assert labels["ta-rp"] == [f"{RULE_LABEL} (oracle-offset)"]
    assert not {"idm", "best-constant", "adaptive-offset", "oracle-offset"} & set(labels)
    below_null = result("pcp", [c - 0.2 for c in base])
    assert board_labels(refs + [below_null], "carp/Ring-v0", 50)["pcp"] == [
        f"{NULL_LABEL} (idm, best-constant)", f"{RULE_LABEL} (adaptive-offset)"]
    # with no reference on the board there is nothing to judge, and no label
    assert board_labels([meh], "carp/Ring-v0", 50) == {}
