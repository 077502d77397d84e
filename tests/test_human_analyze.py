"""Study analysis: tables in the paper's shape, the rm-ANOVA finds planted effects and
not absent ones, order effects, and the analyze command on a synthetic study."""

import numpy as np
import pytest

pytest.importorskip("statsmodels")
pytest.importorskip("pandas")

from carp_bench.human.analyze import (analyze_study, condition_table, format_condition_table,
                                      format_questionnaire_table, mean_ci, order_effects,
                                      questionnaire_table, rm_anova, synthetic_results)

ALPHA = 0.05
SEEDS = range(10)
N = 12  # participants per synthetic study (AnovaRM's OLS is the slow part)


def test_planted_policy_effect_is_detected_and_the_absent_hold_effect_is_not():
    hits, false_hits = 0, 0
    for seed in SEEDS:
        df = synthetic_results(N, policy_effect={"rp": 1.0, "perp": 0.8}, seed=seed)
        table = rm_anova(df)
        hits += table.loc["policy", "p"] < ALPHA
        false_hits += table.loc["hold_steps", "p"] < ALPHA
    assert hits == len(SEEDS)
    assert false_hits <= 2  # about 5 % expected


def test_no_effect_planted_means_none_detected_at_the_same_alpha():
    false_hits = sum(rm_anova(synthetic_results(N, seed=100 + s)).loc["policy", "p"] < ALPHA
                     for s in SEEDS)
    assert false_hits <= 2


def test_a_planted_hold_effect_is_detected():
    df = synthetic_results(hold_effect={50: -0.8, 70: 0.0, 100: 0.5}, seed=7)
    table = rm_anova(df)
    assert table.loc["hold_steps", "p"] < 1e-3
    assert table.loc["hold_steps", "df_num"] == 2 and table.loc["hold_steps", "df_den"] == 30


def test_incomplete_participants_are_dropped_and_named():
    df = synthetic_results(participants=6, policy_effect={"rp": 1.0}, seed=3)
    df = df.drop(df[(df.participant == "P02") & (df.position == 4)].index)
    table = rm_anova(df)
    assert table.attrs["dropped"] == ["P02"] and table.attrs["participants"] == 5


def test_order_effects():
    found = order_effects(synthetic_results(order_effect=0.15, seed=2))
    assert found["slope_p"] < ALPHA and found["slope_per_position"] == pytest.approx(0.15, abs=0.06)
    none_found = [order_effects(synthetic_results(seed=200 + s)) for s in range(10)]
    assert sum(o["slope_p"] < ALPHA for o in none_found) <= 2
    assert sum(o["p"] < ALPHA for o in none_found) <= 2


def test_tables_have_the_papers_shape():
    df = synthetic_results(policy_effect={"rp": 1.0}, seed=1)
    cond = condition_table(df)
    assert len(cond) == 9 and set(cond["n"]) == {16}
    r = cond[(cond.policy == "rp") & (cond.hold_steps == 70)].iloc[0]
    cf = df[(df.policy == "rp") & (df.hold_steps == 70)]["cf"]
    assert r["cf_mean"] == pytest.approx(cf.mean()) and r["cf_std"] == pytest.approx(cf.std(ddof=1))
    assert r["cf_ci_low"] < r["cf_mean"] < r["cf_ci_high"]
    # 95 % t-interval with 15 degrees of freedom: t = 2.131
    assert r["cf_ci_high"] - r["cf_mean"] == pytest.approx(2.1314 * cf.std(ddof=1) / 4, rel=1e-3)
    assert list(dict.fromkeys(cond["policy"])) == ["pcp", "perp", "rp"]  # alphabetical
    ordered = condition_table(df, policies=["pcp", "rp", "perp"])
    assert list(dict.fromkeys(ordered["policy"])) == ["pcp", "rp", "perp"]
    text = format_condition_table(cond)
    assert text.splitlines()[0].count("δ = 50") == 3 and len(text.splitlines()) == 2 + 3
    q = format_questionnaire_table(questionnaire_table(df))
    assert "Raw TLX (δ = 100)" in q and "SUS (δ = 70)" in q


def test_mean_ci_small_samples():
    s = mean_ci([2.0, 4.0])
    assert s["mean"] == 3.0 and s["std"] == pytest.approx(np.sqrt(2))
    assert np.isnan(mean_ci([1.0])["ci_low"])


def test_analyze_a_synthetic_study_folder(tmp_path):
    pytest.importorskip("matplotlib")
    df = synthetic_results(policy_effect={"rp": 1.0, "perp": 0.8}, seed=5)
    df.to_csv(tmp_path / "results.csv", index=False)
    report = analyze_study(tmp_path, figures=True)
    md = (tmp_path / "analysis" / "analysis.md").read_text()
    assert "| policy | yes" not in md  # the row is "| policy | F | df | p | yes |"
    policy_row = [line for line in md.splitlines() if line.startswith("| policy |") and "yes" in line]
    assert policy_row and report["anova"]["policy"]["p"] < ALPHA
    assert report["anova"]["hold_steps"]["p"] >= ALPHA
    assert (tmp_path / "analysis" / "cf_by_condition.png").stat().st_size > 5000
    with pytest.raises(ValueError, match=r"DIR '.*nowhere' is invalid; allowed: a study folder"):
        analyze_study(tmp_path / "nowhere")


def _study_csv(tmp_path, df):
    path = tmp_path / "results.csv"
    df.to_csv(path, index=False)
    return path


def test_a_cell_that_is_not_a_number_or_out_of_range_is_named_with_its_row(tmp_path):
    """Before: "could not convert string to float: 'abc'" (no column, no row), and a SUS
    of 250 averaged in."""
    df = synthetic_results(participants=4, seed=1)
    for column, value, shown, allowed in (("cf", "abc", "'abc'", "a finite number"),
                                          ("sus", 250, r"'250(\.0)?'", r"a number in \[0, 100\]"),
                                          ("hold_steps", "fifty", "'fifty'", "a finite number")):
        bad = df.astype({column: object}).copy()
        bad.loc[2, column] = value
        with pytest.raises(ValueError, match=rf"column '{column}', line 4 holds {shown}; "
                                             rf"allowed: {allowed}"):
            analyze_study(_study_csv(tmp_path, bad), figures=False)


def test_missing_cfs_and_a_single_value_are_said_not_hidden(tmp_path):
    df = synthetic_results(participants=4, seed=2)
    df.loc[0, "cf"] = np.nan
    report = analyze_study(_study_csv(tmp_path, df), figures=False)
    first = df.iloc[0]
    assert report["trials_without_cf"] == [f"{first.participant} {first.trial}"]
    assert "1 trial(s) have no CF and are left out of the CF statistics" in report["markdown"]
    assert "Left out of the ANOVA" in report["markdown"]
    one = synthetic_results(participants=1, policies=("osl", "idm"), hold_steps=(50,), seed=3)
    text = analyze_study(_study_csv(tmp_path, one), figures=False)["markdown"]
    assert "(one value)" in text and "nan" not in text


def test_order_effects_without_variance_within_positions_are_not_reported_as_infinite():
    """Two participants in a balanced 2-condition design: each position's residuals mirror
    each other, so F was inf and p 0 ("significant"); now the test says it cannot run."""
    from carp_bench.human.analyze import order_effects

    df = synthetic_results(participants=2, policies=("osl", "idm"), hold_steps=(50,), seed=0)
    with pytest.raises(ValueError, match="order effects cannot be tested: the residuals do not "
                                         "vary within a position"):
        order_effects(df)
    assert np.isfinite(order_effects(synthetic_results(participants=4, seed=0))["F"])
