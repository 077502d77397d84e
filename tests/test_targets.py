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
