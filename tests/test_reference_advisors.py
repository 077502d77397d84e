"""SPEC section 10's reference advisors: their arithmetic, and what they do on the ring."""

import numpy as np
import pytest

from carp_bench.baselines import AdaptiveOffset, OracleOffset
from carp_bench.behaviour.driver import OFFSETS_MPS, DriverTraits
from carp_bench.policies import make_policy
from carp_bench.runner import EpisodeSpec, run_episodes
from carp_bench.scenarios import get_scenario

RING = get_scenario("carp/Ring-v0")


def _obs(v_ego, v_lead, gap, offset=None):
    """Advisor observations (float32, as the harness hands them out) from SI values."""
    cols = [np.atleast_1d(v_ego) / 35.0, np.atleast_1d(v_lead) / 35.0, np.atleast_1d(gap) / 654.0]
    if offset is not None:
        cols += [np.full_like(cols[0], 4.0 / 6.0), (np.atleast_1d(offset) + 7.5) / 15.0]
    return np.stack(cols, axis=1).astype(np.float32)


def test_oracle_advises_the_osl_speed_less_the_true_offset():
    oracle = make_policy("oracle-offset", RING, 50)
    assert oracle.observe_traits and oracle.osl_speed_mps == RING.osl_speed_mps == 7.5
    offsets = np.array(OFFSETS_MPS)
    advice = oracle.advise(_obs(np.full(7, 6.0), np.full(7, 6.0), np.full(7, 20.0), offsets))
    assert advice == pytest.approx(7.5 - offsets, abs=1e-5)  # 15 m/s for -7.5, 0 for +7.5
    # clipped to [0, A_max]
    assert OracleOffset(RING, 2.0).advise(_obs(6.0, 6.0, 20.0, 7.5)) == pytest.approx([0.0])


def test_adaptive_rule_updates_only_on_free_holds():
    rule = AdaptiveOffset(RING, 7.5)
    rule.reset(1)
    assert rule.advise(_obs(3.0, 3.0, 5.0)) == pytest.approx([7.5])  # no evidence yet
    # drove freely at 10 m/s under 7.5 advice: offset sample 2.5, gain 0.8 -> m_hat 2.0
    assert rule.advise(_obs(10.0, 11.0, 50.0)) == pytest.approx([5.5], abs=1e-5)
    assert rule.offset_estimate_mps == pytest.approx([2.0], abs=1e-5)
    # held up (gap 5 m < 10 m): the estimate stays
    assert rule.advise(_obs(1.0, 1.0, 5.0)) == pytest.approx([5.5], abs=1e-5)
    # leader slower than aimed (5.5 + 2.0) - 2: the estimate stays
    assert rule.advise(_obs(4.0, 5.0, 50.0)) == pytest.approx([5.5], abs=1e-5)
    # free again at 6.5 m/s: aimed 7.5, sample error -1.0 -> m_hat 2.0 - 0.8 = 1.2
    assert rule.advise(_obs(6.5, 8.0, 30.0)) == pytest.approx([6.3], abs=1e-5)


@pytest.mark.slow  # whole episodes
@pytest.mark.parametrize("offset", [-5.0, 5.0])
def test_adaptive_rule_learns_the_drivers_offset_on_the_ring(offset):
    rule = make_policy("adaptive-offset", RING, 100)
    traits = DriverTraits(reaction_time_s=3.0, offset_mps=offset)
    records = run_episodes(rule, RING, 100, [EpisodeSpec(i, 40 + i, traits) for i in range(4)])
    assert all(r["status"] == "ok" for r in records)
    # the last estimate of each ring is near the true offset
    assert rule.offset_estimate_mps == pytest.approx(np.full(4, offset), abs=1.0)
    # and correcting for it beats OSL advice followed blindly: an undershooting driver no
    # longer crawls (CF), an overshooting one no longer rides the wave (sigma)
    blind = run_episodes(make_policy("osl", RING, 100), RING, 100,
                         [EpisodeSpec(i, 40 + i, traits) for i in range(4)])
    mean = lambda recs, key: np.mean([r[key] for r in recs])  # noqa: E731
    if offset < 0:
        assert mean(records, "cf") > mean(blind, "cf") + 3.0
    else:
        assert mean(records, "sigma") < 0.7 * mean(blind, "sigma")


def test_policies_that_observe_true_traits_are_marked_privileged_on_the_board(tmp_path):
    from pathlib import Path

    from carp_bench.leaderboard.board import builtin_manifest
    from carp_bench.leaderboard.render import PRIVILEGED_MARK, load_results, render_markdown
    from carp_bench.leaderboard.submission import load_submission

    # a built-in's manifest says whether the policy observes the traits ...
    for name, privileged in (("ta-rp", True), ("oracle-offset", True), ("rp", False),
                             ("adaptive-offset", False)):
        sub = load_submission(builtin_manifest(name, "carp/Ring-v0", tmp_path))
        assert sub.observe_traits is privileged, name
    # ... and the committed board marks exactly those policies
    results = load_results(Path(__file__).resolve().parents[1] / "leaderboards")
    board = render_markdown(results)
    rows = [line for line in board.splitlines() if line.startswith("| ") and "](carp/" in line]
    marked = {line.split("[")[1].split("]")[0] for line in rows if PRIVILEGED_MARK in line}
    listed = {line.split("[")[1].split("]")[0] for line in rows}
    privileged = {r["submission"]["name"] for r in results if r["submission"].get("observe_traits")}
    assert marked == privileged and {"rp", "perp", "adaptive-offset"} <= listed - marked
    # the built-ins above, and the road-trained TA-RPs (trained submissions that say so)
    assert {"ta-rp", "oracle-offset", "ta-rp-own", "ta-rp-merge"} <= marked


def test_cf_by_offset_agrees_with_each_results_overall_cf():
    from pathlib import Path

    from carp_bench.experiments.table1 import PAPER_CF_BY_OFFSET, cf_by_offset, format_cf_by_offset
    from carp_bench.leaderboard.render import load_results

    results = load_results(Path(__file__).resolve().parents[1] / "leaderboards")
    table = cf_by_offset(results)  # carp/Ring-v0's, the only board with the paper's table
    from carp_bench.leaderboard.protocol import board_of

    ring = [r for r in results if board_of(r) == "carp/Ring-v0"]  # not its history board
    assert len(ring) >= 8 and len(ring) < len(results)  # the other boards are left out
    for r in ring:
        for d in (50, 70, 100):
            cells = table[r["submission"]["name"]][d]
            assert sorted(cells) == sorted(OFFSETS_MPS)
            n = sum(c["episodes"] for c in cells.values())
            weighted = sum(c["mean"] * c["episodes"] for c in cells.values()) / n
            assert n == 100
            assert weighted == pytest.approx(r["results"][str(d)]["aggregates"]["cf"]["mean"])
    text = format_cf_by_offset(table)
    rp_row = next(line for line in text.splitlines() if line.startswith("| rp |"))
    assert f"({PAPER_CF_BY_OFFSET['rp'][-7.5][0][0]:.2f})" in rp_row  # the paper's 6.75
