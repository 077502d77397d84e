"""The nulls of every board (SPEC section 11): ``idm`` and ``best-constant``, the best
constant advice for the board's score, found by ``constant_sweep`` on the development
protocol."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from carp_bench.baselines import load_builtin_policies

REPO = Path(__file__).resolve().parents[1]
BOARDS = REPO / "leaderboards"


@pytest.fixture(autouse=True)
def _policies():
    load_builtin_policies()


def test_best_constant_advises_the_scenarios_speed_or_the_one_given():
    from carp_bench.policies import make_policy
    from carp_bench.scenarios import get_scenario

    sc = get_scenario("carp/Ring-v0").replace(id="test/NullRing-v0", best_constant_mps=12.5)
    policy = make_policy("best-constant", sc, 50)
    assert policy.name == "best-constant" and policy.describe()["speed_mps"] == 12.5
    np.testing.assert_array_equal(policy.advise(np.zeros((3, 4))), [12.5] * 3)
    given = make_policy("best-constant", sc, 50, speed_mps=9.0)
    np.testing.assert_array_equal(given.advise(np.zeros((2, 4))), [9.0, 9.0])


def test_best_constant_without_a_known_speed_names_the_field_and_the_sweep():
    from carp_bench.policies import make_policy
    from carp_bench.scenarios import get_scenario

    sc = get_scenario("carp/Ring22-v0")
    assert sc.best_constant_mps is None
    with pytest.raises(ValueError, match=r"best_constant_mps is None.*pass --speed.*"
                                         r"carp-bench constant-sweep --scenario carp/Ring22-v0"):
        make_policy("best-constant", sc, 50)


def test_a_constant_sweep_picks_the_argmax_of_its_own_table_on_development_seeds(short_ring):
    from carp_bench.development import development_seeds, is_development_seed
    from carp_bench.evaluation import constant_sweep

    sc = short_ring(warmup=100, horizon=200)
    speeds = [2.0, 7.0, 30.0]
    res = constant_sweep(sc, speeds, [50, 100], 4, progress=False)
    scores = [c["score"] for c in res["curve"]]
    assert len(set(scores)) == 3  # the speeds score differently, so the argmax means something
    assert res["best_speed_mps"] == speeds[int(np.argmax(scores))]
    assert res["runner_up_speed_mps"] == speeds[int(np.argsort(scores)[-2])]
    best, runner = (next(c for c in res["curve"] if c["speed_mps"] == s)
                    for s in (res["best_speed_mps"], res["runner_up_speed_mps"]))
    diff = np.subtract(best["scores"], runner["scores"])
    assert res["paired_difference"]["mean"] == pytest.approx(diff.mean())
    # an episode's score is its CF averaged over the hold lengths
    for c in res["curve"]:
        assert c["score"] == pytest.approx(np.mean(c["scores"]))
        assert c["score"] == pytest.approx(np.mean(list(c["cf_by_hold"].values())))
    # the episodes that ran are the development protocol's sweep stream, none a board's
    assert res["seeds"] == development_seeds(sc, 4, "sweep")
    assert all(is_development_seed(s) for s in res["seeds"])


def test_the_boards_score_averages_over_its_protocols_hold_lengths():
    from carp_bench.leaderboard.protocol import board_hold_steps, get_protocol

    assert board_hold_steps("carp/Highway-v0") == list(get_protocol("carp/Highway-v0").hold_steps)
    assert board_hold_steps("carp/Highway-v0") == [50]
    assert board_hold_steps("carp/Ring22-v0") == [50, 70, 100]  # no board


def test_constant_sweep_cli_prints_the_table_and_the_paired_difference(capsys, short_ring):
    from carp_bench.cli import main

    sc = short_ring(warmup=100, horizon=200)
    assert main(["constant-sweep", "--scenario", sc.id, "--speeds", "3,30", "--episodes", "2",
                 "--hold-steps", "50", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "<- best" in out and "runner-up" in out and "development stream 'sweep'" in out
    assert "paired over the same episodes" in out


def _board_dirs() -> list[Path]:
    """Every board folder under leaderboards/: one that holds a result file."""
    return sorted({p.parent for p in BOARDS.rglob("*.json")
                   if "submissions" not in p.relative_to(BOARDS).parts
                   and json.loads(p.read_text()).get("format", "").startswith("carp-bench-result/")})


def test_every_board_has_both_nulls():
    """The acceptance "nulls on every board" (issue 26): every board folder (every road,
    version and variant) holds a complete, published ``idm`` and ``best-constant`` result
    at every hold length its protocol scores."""
    from carp_bench.leaderboard.protocol import board_protocols
    from carp_bench.leaderboard.render import load_results

    boards = _board_dirs()
    assert len(boards) >= 5  # the four v0 roads and the ring's history board at least
    results = load_results(BOARDS)
    protocols = board_protocols()
    missing = []
    for folder in boards:
        board = folder.relative_to(BOARDS).as_posix()
        holds = protocols[board].hold_steps
        for name in ("idm", "best-constant"):
            r = next((r for r in results if r["_path"] == f"{board}/{name}.json"), None)
            if r is None or not r["complete"] or list(r["hold_steps"]) != list(holds) \
                    or r["protocol"]["hash"] != protocols[board].hash:
                missing.append(f"{board}: {name}")
    assert not missing, f"boards without an up-to-date null: {missing}"


def test_the_board_marks_the_nulls_and_only_them():
    from carp_bench.leaderboard.render import NULL_MARK, load_results, render_markdown

    board = render_markdown(load_results(BOARDS))
    rows = [line for line in board.splitlines() if line.startswith("| ") and "](carp/" in line]
    marked = {line.split("[")[1].split("]")[0] for line in rows if NULL_MARK in line}
    listed = {line.split("[")[1].split("]")[0] for line in rows}
    assert marked == {"idm", "best-constant"} and {"osl", "rp", "oracle-offset"} <= listed


def test_a_submission_cannot_pass_as_a_null(tmp_path):
    """Only the built-ins are nulls: the names are theirs (a submission named ``idm`` is
    refused), and a result of another kind is not marked whatever its name."""
    from carp_bench.leaderboard.render import is_null
    from carp_bench.leaderboard.submission import SubmissionError, check_board_entry, write_manifest
    from carp_bench.leaderboard.submission import load_submission

    planted = {"submission": {"kind": "onnx", "name": "best-constant"}}
    assert not is_null(planted) and is_null({"submission": {"kind": "builtin", "name": "idm"}})
    sub_dir = tmp_path / "fake"
    write_manifest(sub_dir, name="best-constant", authors=["someone"], contact="x@example.org",
                   scenario="carp/Ring-v0", hold_steps=[50], kind="entry_point",
                   policy={"entry_point": "mine:make"})
    (sub_dir / "mine.py").write_text("def make(**_):\n    raise RuntimeError\n")
    with pytest.raises(SubmissionError, match="reserved for the built-in policy 'best-constant'"):
        check_board_entry(load_submission(sub_dir), tmp_path / "best-constant.json")
