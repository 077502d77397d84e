"""The package's Python API does what the commands do: ``leaderboard.board.submit`` is
``carp-bench submit``, ``experiments.reproduce`` is ``carp-bench reproduce``, and the
traits ``evaluate --offset`` fixes come through the one seeding path of an episode."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from carp_bench.cli import main
from carp_bench.leaderboard.scorer import dumps_aggregates

REPO = Path(__file__).resolve().parents[1]
BOARD = REPO / "leaderboards"
TRIAL = dict(episodes=2, hold_steps=[50], executor="serial")
#: each runs a command's whole path (a submit, a reproduce, a sweep) both ways: integration
#: tests, in the whole suite and CI
SLOW = pytest.mark.slow


def _quiet(*_):
    pass


@SLOW
def test_submit_writes_the_manifest_and_result_the_cli_writes(tmp_path, monkeypatch, capsys):
    from carp_bench.leaderboard.board import submit

    monkeypatch.chdir(tmp_path)  # a trial run's default place is ./runs/leaderboard
    report = submit(builtin=["osl"], leaderboard_dir=tmp_path / "api", log=_quiet, **TRIAL)
    assert main(["submit", "--builtin", "osl", "--leaderboard-dir", str(tmp_path / "cli"),
                 "--episodes", "2", "--hold-steps", "50", "--executor", "serial",
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out
    manifest = "submissions/carp/Ring-v1/osl/manifest.json"  # the default scenario's
    assert (tmp_path / "api" / manifest).read_text() == (tmp_path / "cli" / manifest).read_text()
    (outcome,) = report.outcomes
    # a reduced protocol's result goes under ./runs/leaderboard, not onto the board
    assert outcome.out == Path("runs/leaderboard/carp/Ring-v1/osl.json")
    assert not outcome.ranked and outcome.complete and report.status == 0
    assert report.board is None  # nothing ranked: the board is not re-rendered
    assert "(reduced protocol carp/Ring-v1/leaderboard@1+" in printed
    cli = json.loads(outcome.out.read_text())  # the CLI's run wrote the same file after
    assert cli["episodes"] == outcome.result["episodes"]
    assert dumps_aggregates(cli) == dumps_aggregates(outcome.result)


@SLOW
def test_only_missing_skips_an_up_to_date_result_as_the_cli_does(tmp_path, monkeypatch, capsys):
    from carp_bench.leaderboard.board import submit

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "osl.json"
    first = submit(builtin=["osl"], leaderboard_dir=tmp_path, out=out, log=_quiet, **TRIAL)
    assert not first.outcomes[0].skipped
    stamp = out.stat().st_mtime_ns
    started, messages = [], []
    again = submit(builtin=["osl"], leaderboard_dir=tmp_path, out=out, only_missing=True,
                   log=messages.append, on_start=started.append, **TRIAL)
    assert again.outcomes[0].skipped and again.outcomes[0].result is None
    assert started == [] and out.stat().st_mtime_ns == stamp
    assert messages == [f"osl: {out} is up to date (same submission and protocol)"]
    assert main(["submit", "--builtin", "osl", "--leaderboard-dir", str(tmp_path), "--out",
                 str(out), "--only-missing", "--episodes", "2", "--hold-steps", "50",
                 "--no-progress"]) == 0
    assert messages[0] in capsys.readouterr().out and out.stat().st_mtime_ns == stamp
    # another protocol (one episode more) is not up to date: scored again
    third = submit(builtin=["osl"], leaderboard_dir=tmp_path, out=out, only_missing=True,
                   log=_quiet, **{**TRIAL, "episodes": 3})
    assert not third.outcomes[0].skipped and len(third.outcomes[0].result["episodes"]) == 3


@SLOW
def test_submit_resumes_a_partial_run_and_matches_an_uninterrupted_one(tmp_path, monkeypatch):
    """An interrupted run (one batch of two scored) resumes: the batch is kept, not scored
    again, and the result is the one an uninterrupted run writes."""
    from carp_bench.leaderboard.board import plan_submissions, score_job
    from carp_bench.leaderboard.scorer import score

    monkeypatch.chdir(tmp_path)
    trial = dict(episodes=26, hold_steps=[50])  # batches of 25 and 1
    (job,) = plan_submissions(builtin=["osl"], leaderboard_dir=tmp_path,
                              out=tmp_path / "a.json", log=_quiet, **trial)
    stopped = score(job.submission, job.protocol, executor="serial", out=job.out, stop_after=1)
    assert stopped["interrupted"] and stopped["batches_done"] == 1
    chunks = []
    resumed = score_job(job, executor="serial", log=_quiet,
                        on_chunk=lambda chunk, done, total: chunks.append((done, total)))
    assert resumed.resumed == 1 and chunks == [(2, 2)]  # only the second batch ran
    (fresh,) = plan_submissions(builtin=["osl"], leaderboard_dir=tmp_path,
                                out=tmp_path / "b.json", log=_quiet, **trial)
    whole = score_job(fresh, executor="serial", log=_quiet)
    assert whole.resumed == 0
    assert resumed.result["episodes"] == whole.result["episodes"]
    assert dumps_aggregates(resumed.result) == dumps_aggregates(whole.result)
    # resume=False starts over: a partial file's batch is scored again
    score(job.submission, job.protocol, executor="serial", out=job.out, stop_after=1)
    chunks.clear()
    again = score_job(job, executor="serial", resume=False, log=_quiet,
                      on_chunk=lambda chunk, done, total: chunks.append((done, total)))
    assert again.resumed == 0 and chunks == [(1, 2), (2, 2)]
    assert again.result["episodes"] == whole.result["episodes"]


def test_submit_refuses_before_scoring_anything(tmp_path, monkeypatch):
    """A reserved name among several submissions stops the whole call before the first is
    scored, as the CLI does."""
    from carp_bench.leaderboard.board import submit
    from carp_bench.leaderboard.submission import SubmissionError, write_manifest

    monkeypatch.chdir(tmp_path)
    fake = tmp_path / "fake"
    write_manifest(fake, name="idm", authors=["Mallory"], contact="m@example.org",
                   scenario="carp/Ring-v0", hold_steps=[50], kind="builtin",
                   policy={"name": "osl"})
    started = []
    with pytest.raises(SubmissionError, match="reserved for the built-in policy 'idm'"):
        submit([fake], builtin=["osl"], leaderboard_dir=tmp_path, log=_quiet,
               on_start=started.append, **TRIAL)
    assert started == [] and not (tmp_path / "runs").exists()
    with pytest.raises(ValueError, match="--out takes one submission only"):
        submit(builtin=["osl", "idm"], leaderboard_dir=tmp_path, out=tmp_path / "x.json",
               log=_quiet, **TRIAL)


@SLOW
def test_an_incomplete_result_gives_status_1(tmp_path, monkeypatch):
    from carp_bench.leaderboard.board import submit
    from carp_bench.leaderboard.submission import write_manifest

    monkeypatch.chdir(tmp_path)
    root = tmp_path / "broken"
    root.mkdir()
    (root / "broken_policy.py").write_text(
        "from carp_bench.policies import Advisor\n"
        "class Broken(Advisor):\n"
        "    name = 'broken'\n"
        "    def advise(self, obs):\n"
        "        raise RuntimeError('no advice')\n"
        "def make(scenario, hold_steps, **options):\n"
        "    return Broken()\n")
    write_manifest(root, name="broken", authors=["Test User"], contact="t@example.org",
                   scenario="carp/Ring-v0", hold_steps=[50], kind="entry_point",
                   policy={"entry_point": "broken_policy:make", "path": ".", "options": {}})
    report = submit([root], trust_code=True, leaderboard_dir=tmp_path,
                    out=tmp_path / "broken.json", log=_quiet, **TRIAL)
    (outcome,) = report.outcomes
    assert report.status == 1 and not outcome.complete
    assert [r["reason"] for r in outcome.failed] == ["advise() raised RuntimeError: no advice"] * 2
    assert json.loads((tmp_path / "broken.json").read_text())["complete"] is False


@SLOW
@pytest.mark.parametrize("table", ["per-offset", "transfer", "targets"])
def test_reproduce_gives_the_cli_report(table, capsys, tmp_path):
    from carp_bench.experiments.reproduce import reproduce

    md = tmp_path / "table.md"
    rep = reproduce(table, leaderboard_dir=BOARD, holds=(50,), markdown_path=md)
    text = md.read_text()
    assert rep.written == (md,) and rep.table == table and rep.data
    assert main(["reproduce", table, "--leaderboard-dir", str(BOARD), "--hold-steps", "50",
                 "--markdown", str(md)]) == 0
    assert capsys.readouterr().out == rep.text + "\n"
    assert md.read_text() == text


def test_reproduce_refuses_what_the_cli_refuses(tmp_path):
    from carp_bench.experiments.reproduce import reproduce

    with pytest.raises(ValueError, match="table='table2' is invalid; allowed:"):
        reproduce("table2")
    with pytest.raises(ValueError, match="--from-scratch needs `reproduce table1` and --out"):
        reproduce("table1", from_scratch=True)
    with pytest.raises(ValueError, match="no published board results under"):
        reproduce("targets", leaderboard_dir=tmp_path)


def test_fixed_traits_keep_what_the_episode_seed_draws(short_ring):
    """``evaluate --offset`` fixes the offset; every other trait is the one the episode
    draws without it (RingCore's draw from the episode's traits stream)."""
    from carp_bench.envs.seeding import episode_seeds
    from carp_bench.evaluation import evaluate, fixed_traits
    from carp_bench.policies import ConstantAdvice

    sc = short_ring(horizon=100)
    seeds = episode_seeds(3, 8)
    sampled = evaluate(ConstantAdvice(8.0), sc, 50, 8, 3, progress=False).episodes
    fixed = fixed_traits(seeds, offset_mps=-5.0)
    assert [[t.offset_mps for t in ep] for ep in fixed] == [[-5.0]] * 8
    assert [ep[0].reaction_time_s for ep in fixed] == \
        [e["traits"]["reaction_time_s"] for e in sampled]
    both = fixed_traits(seeds, offset_mps=2.5, reaction_time_s=4.0)
    assert {(ep[0].reaction_time_s, ep[0].offset_mps) for ep in both} == {(4.0, 2.5)}
    assert fixed_traits(seeds) is None  # nothing fixed: sampled as usual
    with pytest.raises(ValueError, match="offset_mps=1.0 is invalid; allowed:"):
        fixed_traits(seeds, offset_mps=1.0)
    # several advised vehicles: each its own draw, in RingCore's order
    many = fixed_traits(seeds[:1], offset_mps=0.0, num_advised=3)
    assert len(many[0]) == 3


@SLOW
def test_evaluate_cli_fixes_the_traits_fixed_traits_gives(tmp_path, short_ring):
    from carp_bench.envs.seeding import episode_seeds
    from carp_bench.evaluation import fixed_traits

    sc = short_ring(horizon=100)
    out = tmp_path / "e.json"
    assert main(["evaluate", "osl", "--scenario", sc.id, "--hold-steps", "50", "--episodes",
                 "6", "--seed", "7", "--reaction-time", "3", "--json", str(out),
                 "--no-progress"]) == 0
    recorded = [e["traits"] for e in json.loads(out.read_text())["episodes"]]
    expected = fixed_traits(episode_seeds(7, 6), reaction_time_s=3.0)
    assert recorded == [{"reaction_time_s": t[0].reaction_time_s, "offset_mps": t[0].offset_mps}
                        for t in expected]


@pytest.mark.needs("viz")
@SLOW
def test_run_penetration_writes_what_the_cli_writes(tmp_path, capsys, short_ring):
    from carp_bench.experiments.penetration import format_sweep, run_penetration

    short = short_ring()  # Ring-v0's 40 vehicles, 400 steps an episode: the files are the point
    run = run_penetration(["osl", "idm"], [0.025, 0.5], tmp_path / "api", hold_steps=100,
                          episodes=2, scenario=short.id, executor="serial", progress=False)
    assert [(r["policy"], r["rate"]) for r in run.rows] == [
        ("idm", 0.025), ("idm", 0.5), ("osl", 0.025), ("osl", 0.5)]
    assert len(run.records) == 8 and run.png.stat().st_size > 10_000
    assert main(["penetration", "--policy", "osl,idm", "--rates", "0.025,0.5", "--episodes", "2",
                 "--hold-steps", "100", "--executor", "serial", "--scenario", short.id,
                 "--out", str(tmp_path / "cli"), "--no-progress"]) == 0
    assert format_sweep(run.rows) in capsys.readouterr().out
    for name in ("penetration.csv", "episodes.csv"):
        assert (tmp_path / "cli" / name).read_text() == (tmp_path / "api" / name).read_text()
