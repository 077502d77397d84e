"""Table 1 from scratch: the pipeline's order, its resume, and that it writes only into DIR."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from carp_bench.experiments.from_scratch import TINY_BUDGET, plan_steps, run_from_scratch


def test_steps_come_in_dependency_order():
    keys = [k for k, _, _ in plan_steps((50, 100))]
    for d in (50, 100):
        # the residuals and the DTI data sit on pcp-osl; the paper-recipe pcp comes first
        assert keys.index(f"pcp-d{d}") < keys.index(f"pcp-osl-d{d}")
        base, perp = keys.index(f"pcp-osl-d{d}"), keys.index(f"perp-d{d}")
        assert base < keys.index(f"dti-reaction-d{d}") < perp
        assert base < keys.index(f"dti-offset-d{d}") < perp
        assert base < keys.index(f"rp-d{d}") and base < keys.index(f"ta-rp-d{d}")
    assert keys[-1] == "score"


def test_residual_budgets_give_every_hold_length_the_same_decisions():
    """The residuals train on as many advisor decisions at delta = 70 and 100 as at 50 (an
    update is one episode per ring, ceil(3000 / delta) decisions), not on fewer."""
    import math

    from carp_bench.experiments.from_scratch import SHIPPED_BUDGET

    for variant in ("rp", "ta-rp", "perp"):
        at50 = SHIPPED_BUDGET.updates(variant, 50) * 60
        for d in (70, 100):
            decisions = SHIPPED_BUDGET.updates(variant, d) * math.ceil(3000 / d)
            assert abs(decisions - at50) <= math.ceil(3000 / d) / 2, (variant, d)
    assert SHIPPED_BUDGET.updates("rp", 100) == 2 * SHIPPED_BUDGET.rp_updates
    assert SHIPPED_BUDGET.updates("ta-rp", 100) == 2 * SHIPPED_BUDGET.informed_updates
    # A run started from another hold's policy trains curriculum_share of that.
    share = SHIPPED_BUDGET.curriculum_share
    assert SHIPPED_BUDGET.updates("ta-rp", 100, started_from=True) == \
        round(2 * SHIPPED_BUDGET.informed_updates * share)


def test_the_curriculum_starts_a_later_hold_from_the_first_holds_best_run(tmp_path):
    """A curriculum variant at a later hold length starts from the checkpoint of its best
    run (by validation) at the first hold length; the first hold length and the other
    variants start afresh."""
    from carp_bench.experiments.from_scratch import SHIPPED_BUDGET, _curriculum_start

    assert SHIPPED_BUDGET.curriculum == ("ta-rp",)
    state = {"done": {"ta-rp-d50": {"best": "seed3"}, "rp-d50": {"best": "seed0"}}}
    holds = (50, 70, 100)
    for d in (70, 100):
        assert _curriculum_start(tmp_path, state, "ta-rp", d, holds, SHIPPED_BUDGET) == (
            tmp_path / "runs" / "ta-rp" / "d50" / "seed3" / "checkpoint.zip")
        assert _curriculum_start(tmp_path, state, "rp", d, holds, SHIPPED_BUDGET) is None
    assert _curriculum_start(tmp_path, state, "ta-rp", 50, holds, SHIPPED_BUDGET) is None


@pytest.fixture
def tiny_run(tiny_scratch):
    """The session's tiny run from scratch (δ = 100), interrupted before its RP step and
    resumed, from an empty working directory: what each step saw and left, for the tests
    below (the run trains PCP, two DTI models, RP, TA-RP and PeRP: it is done once, in
    tests/scratch_run.py, and shared with the other modules that check such a run)."""
    return {**tiny_scratch, "out": Path(tiny_scratch["out"])}


#: The tests of the shared run go to one xdist worker with those of test_recipes.py and
#: test_development.py (the first to need it trains it; the others wait for it otherwise).
SHARES_TINY_RUN = pytest.mark.xdist_group("tiny-scratch")


@SHARES_TINY_RUN
@pytest.mark.slow
def test_tiny_run_resumes_after_an_interrupt_and_writes_only_into_dir(tiny_run):
    out = tiny_run["out"]
    assert tiny_run.get("interrupted"), "the interrupt in on_step did not propagate"
    state = tiny_run["state_after_interrupt"]
    assert list(state["done"]) == ["pcp-d100", "pcp-osl-d100", "dti-reaction-d100",
                                   "dti-offset-d100"]
    # the finished steps are not run again, the rest are
    assert tiny_run["started"] == ["rp-d100", "ta-rp-d100", "perp-d100", "score"]
    assert (out / "pcp" / "d100" / "policy.safetensors").read_bytes() == \
        Path(tiny_run["pcp_after_interrupt"]).read_bytes()
    ours = tiny_run["state"]["done"]["score"]["ours"]
    assert set(ours) == {"pcp", "pcp-osl", "ta-rp", "rp", "perp", "osl", "idm",
                         "oracle-offset", "adaptive-offset"}
    # the residuals were trained on, and carry, pcp-osl (not the paper-recipe pcp)
    base = out / "rp" / "d100" / "base" / "policy.safetensors"
    assert base.read_bytes() == (out / "pcp-osl" / "d100" / "policy.safetensors").read_bytes()
    # self-contained residual folders: base PCP and DTI models inside, named relative
    perp = json.loads((out / "perp" / "d100" / "config.json").read_text())
    assert perp["base_path"] == "base" and perp["dti_paths"] == {"reaction": "dti-reaction",
                                                                 "offset": "dti-offset"}
    # nothing outside DIR: not the working directory, not the package's shipped weights
    assert tiny_run["cwd_after"] == []
    assert tiny_run["shipped_after"] == tiny_run["shipped_before"]
    # a run with other settings refuses to mix into this DIR
    with pytest.raises(ValueError, match="other settings"):
        run_from_scratch(out, (50,), TINY_BUDGET, progress=False)


@SHARES_TINY_RUN
@pytest.mark.slow
def test_a_trained_folder_is_evaluated_and_submitted_as_it_is(tiny_run, tmp_path, monkeypatch,
                                                              capsys):
    from carp_bench.baselines import load_trained
    from carp_bench.cli import main
    from carp_bench.leaderboard.submission import SubmissionError, load_submission

    out = tmp_path / "scratch"  # a copy of the finished run: this test edits its files
    shutil.copytree(tiny_run["out"], out)
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", str(out / "perp"), "--hold-steps", "100", "--episodes", "2",
                 "--no-progress"]) == 0
    assert main(["submit", str(out / "perp"), "--episodes", "2", "--hold-steps", "100",
                 "--leaderboard-dir", str(tmp_path / "board"), "--no-progress"]) == 0
    sub = load_submission(out / "perp")
    assert sub.kind == "trained" and sub.name == "scratch-perp"
    # the hash covers the base PCP and the DTI models inside the folder
    (out / "perp" / "d100" / "base" / "summary.json").write_text('{"touched": 1}')
    assert load_submission(out / "perp").hash != sub.hash
    # a folder whose base PCP lies outside it is refused
    cfg_path = out / "rp" / "d100" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["base_path"] = "../../pcp/d100"
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="outside"):
        load_trained(out / "rp", 100, within=out / "rp")
    capsys.readouterr()
    assert main(["submit", str(out / "rp"), "--episodes", "2", "--hold-steps", "100",
                 "--leaderboard-dir", str(tmp_path / "board"), "--no-progress"]) == 2
    assert "outside" in capsys.readouterr().err
    with pytest.raises(SubmissionError, match="outside"):
        load_submission(out / "rp")  # the manifest the submit wrote, refused the same way


@SHARES_TINY_RUN
@pytest.mark.slow
def test_a_finished_run_ships_in_the_current_layout(tiny_run, tmp_path):
    """``--ship`` (a maintainer's step): every learned baseline and DTI model is copied,
    the weights in the current MLP layout with the same numbers, a residual pointed at the
    shipped pcp-osl; an unfinished run is refused."""
    from carp_bench.experiments.from_scratch import ship_from_scratch
    from carp_bench.mlp import load_mlp

    out = tiny_run["out"]
    written = ship_from_scratch(out, (100,), dest_root=tmp_path / "shipped")
    assert {p.parent.name for p in written} == {"pcp", "pcp-osl", "rp", "ta-rp", "perp",
                                                 "dti-reaction", "dti-offset"}
    pcp = load_mlp(tmp_path / "shipped" / "pcp" / "d100" / "policy.safetensors")
    trained = load_mlp(out / "pcp" / "d100" / "policy.safetensors")
    assert pcp.output == "argmax" and len(pcp.advice_levels_mps) == 36
    for a, b in zip(pcp.weights, trained.weights):
        np.testing.assert_array_equal(a, b)
    perp = json.loads((tmp_path / "shipped" / "perp" / "d100" / "config.json").read_text())
    assert perp["base_path"] is None and perp["dti_paths"] == {}
    assert (tmp_path / "shipped" / "dti-offset" / "d100" / "latents.safetensors").is_file()
    with pytest.raises(ValueError, match="not finished"):
        ship_from_scratch(out, (50, 100), dest_root=tmp_path / "other")


def test_holds_per_episode_come_from_the_scenario_horizon():
    """An update is one episode per ring: ``Scenario.holds`` decisions, the last hold
    shorter when the hold does not divide the horizon."""
    from carp_bench.scenarios import Scenario, get_scenario

    ring = get_scenario("carp/Ring-v0")
    assert [ring.holds(d) for d in (50, 70, 100)] == [60, 43, 30]
    short = Scenario(id="test/Holds-v0", horizon_steps=600)
    assert short.holds(50) == 12 and short.holds(70) == 9
