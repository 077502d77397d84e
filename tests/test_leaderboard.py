"""Leaderboard: protocol data, statistics, determinism, resume, executors, verify, board."""

from __future__ import annotations

import functools
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from carp_bench.leaderboard.protocol import (OFFSET_ORDER_MPS, get_protocol, stratified_episodes,
                                             write_protocol_file)
from carp_bench.leaderboard.scorer import dumps_aggregates, dumps_result, score, verify
from carp_bench.scoring.stats import aggregate, iqm, stratified_bootstrap_ci
from test_leaderboard_support import read, safetensors_submission, tiny_protocol

REPO = Path(__file__).resolve().parents[1]
BOARD = REPO / "leaderboards"


# ---------------------------------------------------------------------- protocol
def test_published_protocol_is_the_documented_derivation():
    p = get_protocol("carp/Ring-v0")
    assert p.hold_steps == (50, 70, 100) and len(p.episodes) == 100
    assert p.to_dict() == write_protocol_file("carp/Ring-v0")
    assert list(p.episodes) == stratified_episodes(p.seed_root, 100)
    assert len({e.seed for e in p.episodes}) == 100


def test_protocol_traits_are_stratified():
    eps = get_protocol("carp/Ring-v0").episodes
    rt = [e.reaction_time_s for e in eps]
    off = [e.offset_mps for e in eps]
    assert {r: rt.count(r) for r in set(rt)} == {2.0: 20, 3.0: 20, 4.0: 20, 5.0: 20, 6.0: 20}
    counts = {o: off.count(o) for o in set(off)}
    assert counts == {o: (15 if abs(o) == 7.5 else 14) for o in OFFSET_ORDER_MPS}
    assert np.mean(off) == 0.0
    # Every block of 35 consecutive episodes holds each (reaction, offset) pair once.
    pairs = [(e.reaction_time_s, e.offset_mps) for e in eps[:35]]
    assert len(set(pairs)) == 35


def test_protocol_subset_is_marked_and_hash_changes():
    p = get_protocol("carp/Ring-v0")
    q = p.subset(episodes=10, hold_steps=[50])
    assert not q.is_published and q.full_id.endswith("+episodes=10+hold_steps=50")
    assert q.hash != p.hash and p.subset() is p


# ---------------------------------------------------------------------- statistics
def test_iqm_and_bootstrap_are_pure_and_deterministic():
    assert iqm(np.arange(8.0)) == pytest.approx(3.5)  # mean of 2, 3, 4, 5
    assert iqm([1.0, 2.0, 3.0]) == 2.0
    np.testing.assert_allclose(iqm(np.array([[0, 1, 2, 3], [4, 4, 4, 100.0]])), [1.5, 4.0])
    x = np.random.default_rng(0).normal(size=60)
    strata = np.arange(60) % 5
    a = stratified_bootstrap_ci(x, strata, seed=3)
    assert a == stratified_bootstrap_ci(x, strata, seed=3)
    assert a[0] < iqm(x) < a[1]
    # Constant strata: every resample equals the data, so the interval collapses.
    y = np.repeat([1.0, 2.0, 3.0, 4.0], 5)
    lo, hi = stratified_bootstrap_ci(y, y)
    assert lo == hi == iqm(y)


def test_aggregate_counts_failures_and_traits():
    def rec(i, status="ok"):
        r = {"status": status, "traits": {"reaction_time_s": 2.0 + i % 2, "offset_mps": 0.0}}
        if status == "ok":
            r.update(cf=float(i), mu=float(i), sigma=1.0, system_mean_speed_mps=1.0,
                     system_speed_spread_mps=0.5, advice_mean_abs_change_mps=0.1,
                     advice_jumps=i % 3, collided=False, sigma_floored=False)
        return r

    agg = aggregate([rec(i) for i in range(9)] + [rec(9, "failed")], reps=100)
    assert (agg["episodes"], agg["episodes_ok"], agg["complete"]) == (10, 9, False)
    assert agg["cf"]["mean"] == 4.0 and agg["advice_jumps"]["total"] == 9
    rows = {r["reaction_time_s"]: r["episodes"] for r in agg["per_trait"]["reaction_time_s"]}
    assert rows == {2.0: 5, 3.0: 4}


# ---------------------------------------------------------------------- determinism, resume
@pytest.fixture(scope="module")
def mlp_sub(tmp_path_factory):
    return safetensors_submission(tmp_path_factory.mktemp("sub") / "mlp")


@pytest.fixture(scope="module")
def reference(mlp_sub, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "mlp.json"
    score(mlp_sub, tiny_protocol(), executor="serial", out=out)
    return out


def test_scoring_twice_is_byte_identical(mlp_sub, reference, tmp_path):
    out = tmp_path / "again.json"
    score(mlp_sub, tiny_protocol(), executor="serial", out=out)
    first, second = read(reference), read(out)
    assert dumps_aggregates(first) == dumps_aggregates(second)
    assert reference.read_bytes() == out.read_bytes()


@pytest.mark.slow  # worker processes (whole suite, CI)
def test_local_processes_give_the_same_result(mlp_sub, reference, tmp_path):
    # Written beside the reference (a sibling folder), so the recorded submission path,
    # relative to the result's folder, is the same too.
    out = tmp_path / "mlp.json"
    result = score(mlp_sub, tiny_protocol(), executor="local", workers=2, out=out)
    assert dumps_result(result) == reference.read_text() == out.read_text()


def test_interrupted_run_resumes_without_losing_batches(mlp_sub, reference, tmp_path):
    out = tmp_path / "mlp.json"
    partial = tmp_path / "mlp.json.partial.jsonl"
    first = score(mlp_sub, tiny_protocol(), executor="serial", out=out, stop_after=1)
    assert first["interrupted"] and not out.exists()
    assert len(partial.read_text().splitlines()) == 2  # header + one batch
    with open(partial, "a") as f:
        f.write('{"key": "h50-e0003", "records": [')  # a line cut short by the kill
    ran = []
    score(mlp_sub, tiny_protocol(), executor="serial", out=out,
          on_chunk=lambda chunk, done, total: ran.append(chunk["key"]))
    assert ran == ["h50-e0003"] and not partial.exists()
    assert out.read_bytes() == reference.read_bytes()


def test_resume_scores_again_a_batch_whose_records_were_edited(mlp_sub, reference, tmp_path):
    """A partial batch whose CF is not its records' own μ − log10(σ) (edited after the
    interruption) is not taken: it and the batches after it are scored again."""
    out = tmp_path / "mlp.json"
    partial = tmp_path / "mlp.json.partial.jsonl"
    score(mlp_sub, tiny_protocol(), executor="serial", out=out, stop_after=1)
    header, chunk = partial.read_text().splitlines()
    chunk = json.loads(chunk)
    chunk["records"][0]["cf"] = 9.99
    partial.write_text(header + "\n" + json.dumps(chunk) + "\n")
    ran = []
    score(mlp_sub, tiny_protocol(), executor="serial", out=out,
          on_chunk=lambda chunk, done, total: ran.append(chunk["key"]))
    assert ran == ["h50-e0000", "h50-e0003"]
    assert out.read_bytes() == reference.read_bytes()


def test_resume_ignores_a_partial_run_of_another_submission(mlp_sub, tmp_path):
    out = tmp_path / "mlp.json"
    partial = tmp_path / "mlp.json.partial.jsonl"
    partial.write_text(json.dumps({"partial": "x"}) + "\n" + json.dumps({"key": "h50-e0000"}) + "\n")
    ran = []
    score(mlp_sub, tiny_protocol(), executor="serial", out=out,
          on_chunk=lambda chunk, done, total: ran.append(chunk["key"]))
    assert ran == ["h50-e0000", "h50-e0003"]


# ---------------------------------------------------------------------- verify
def test_verify_passes_on_a_fresh_result(mlp_sub, reference):
    report = verify(reference, submission=mlp_sub, protocol=tiny_protocol(), executor="serial")
    assert report.ok, str(report)
    assert "bit-identical" in str(report)


@pytest.mark.parametrize("tamper", ["episode", "aggregate", "submission"])
def test_verify_fails_on_a_tampered_result(mlp_sub, reference, tmp_path, tamper):
    data = read(reference)
    sub = mlp_sub
    if tamper == "episode":  # a better CF for one episode, aggregates left alone
        data["episodes"][2]["cf"] += 0.5
    elif tamper == "aggregate":  # a better mean CF, records left alone
        data["results"]["50"]["aggregates"]["cf"]["mean"] += 0.01
    else:  # the policy swapped after scoring
        sub = tmp_path / "other"
        shutil.copytree(mlp_sub, sub)
        safetensors_submission(sub, seed=99)
    bad = tmp_path / "tampered.json"
    bad.write_text(dumps_result(data))
    report = verify(bad, submission=sub, protocol=tiny_protocol(), executor="serial")
    assert not report.ok
    failed = {name for name, ok, _ in report.checks if not ok}
    expected = {"episode": "aggregates match the records", "aggregate": "aggregates match the records",
                "submission": "submission hash"}[tamper]
    assert expected in failed, str(report)


def test_verify_with_rescore_catches_edited_records_with_consistent_aggregates(
        mlp_sub, reference, tmp_path):
    from carp_bench.leaderboard.scorer import recompute_aggregates
    from carp_bench.scoring import congestion_factor

    data = read(reference)
    data["episodes"][0]["cf"] += 1.0
    for h, agg in recompute_aggregates(data, tiny_protocol()).items():
        data["results"][h]["aggregates"] = agg
    bad = tmp_path / "forged.json"
    bad.write_text(dumps_result(data))
    # a CF that is not its record's own μ − log10(σ) fails before any re-scoring
    for rescore in (False, True):
        report = verify(bad, submission=mlp_sub, protocol=tiny_protocol(), executor="serial",
                        rescore=rescore)
        assert [n for n, ok, _ in report.checks if not ok] == [
            "each record's CF is μ − log10(max(σ, 0.01))"], str(report)
    record = data["episodes"][0]  # a careful forger: μ too, so that the record holds together
    record["mu"] += 1.0
    record["cf"] = congestion_factor(record["mu"], record["sigma"])[0]
    for h, agg in recompute_aggregates(data, tiny_protocol()).items():
        data["results"][h]["aggregates"] = agg
    bad.write_text(dumps_result(data))
    assert verify(bad, submission=mlp_sub, protocol=tiny_protocol(), rescore=False).ok
    report = verify(bad, submission=mlp_sub, protocol=tiny_protocol(), executor="serial")
    assert not report.ok
    assert [n for n, ok, _ in report.checks if not ok] == ["re-scored records match"]


def test_verify_episodes_per_batch_rescores_the_first_episodes_of_each_batch(mlp_sub, reference):
    """Episodes 0 and 3 (the first of each batch of three), run as batches of one, give
    the records stored from the batches of three."""
    report = verify(reference, submission=mlp_sub, protocol=tiny_protocol(), executor="serial",
                    episodes_per_batch=1)
    assert report.ok, str(report)
    assert "(2 of 2 batches; the first 1 episode(s) of each, 2 in all)" in str(report)
    assert "bit-identical" in str(report)


@pytest.mark.parametrize("episode", [0, 3])
def test_verify_episodes_per_batch_catches_a_tampered_episode_record(mlp_sub, reference,
                                                                     tmp_path, episode):
    """A forged record of a re-scored episode (the first of its batch), with aggregates
    recomputed to match, fails the re-score check."""
    from carp_bench.leaderboard.scorer import recompute_aggregates

    from carp_bench.scoring import congestion_factor

    data = read(reference)
    record = data["episodes"][episode]
    record["mu"] += 0.25
    record["cf"] = congestion_factor(record["mu"], record["sigma"])[0]  # holding together
    for h, agg in recompute_aggregates(data, tiny_protocol()).items():
        data["results"][h]["aggregates"] = agg  # a careful forger
    bad = tmp_path / "forged.json"
    bad.write_text(dumps_result(data))
    report = verify(bad, submission=mlp_sub, protocol=tiny_protocol(), executor="serial",
                    episodes_per_batch=1)
    assert not report.ok
    assert [n for n, ok, _ in report.checks if not ok] == [
        "re-scored records match (2 of 2 batches; the first 1 episode(s) of each, 2 in all)"]
    assert f"[{episode // 3}].cf by 0.25" in str(report), str(report)


def test_verify_cli_takes_episodes_per_batch(mlp_sub, reference, capsys):
    from carp_bench.cli import main

    args = ["verify", str(reference), "--submission", str(mlp_sub), "--executor", "serial"]
    with pytest.raises(SystemExit):
        main(args + ["--episodes-per-batch", "0"])
    assert "--episodes-per-batch: '0' is invalid; allowed: an int >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(args + ["--sample", "0"])
    assert "--sample: '0' is invalid; allowed: an int >= 1" in capsys.readouterr().err
    with pytest.raises(ValueError, match="episodes_per_batch=0 is invalid"):
        verify(reference, submission=mlp_sub, protocol=tiny_protocol(), episodes_per_batch=0)
    with pytest.raises(SystemExit):
        main(args + ["--backend", "sumo"])
    assert "--backend: invalid choice: 'sumo' (choose from numpy, numba)" in \
        capsys.readouterr().err.replace("'numpy'", "numpy").replace("'numba'", "numba")
    from carp_bench.cli.leaderboard import _RESCORE_BACKENDS
    from carp_bench.leaderboard.scorer import RESCORE_BACKENDS

    assert _RESCORE_BACKENDS == RESCORE_BACKENDS


def test_verify_many_reports_each_file_as_verify_does(mlp_sub, reference, tmp_path):
    from carp_bench.leaderboard.scorer import verify_many

    data = read(reference)
    data["episodes"][4]["cf"] += 0.5  # the aggregates no longer match, nor the re-score
    bad = tmp_path / "tampered.json"
    bad.write_text(dumps_result(data))
    kw = dict(submission=mlp_sub, protocol=tiny_protocol(), executor="serial")
    shown = []
    reports = verify_many([reference, bad, reference], on_report=shown.append, **kw)
    assert [r.ok for r in reports] == [True, False, True] and shown == reports
    for path, report in zip([reference, bad], reports):
        assert report.checks == verify(path, **kw).checks


def test_verify_many_keeps_a_rescoring_that_raises_to_its_own_file(mlp_sub, reference, tmp_path,
                                                                  monkeypatch):
    """A re-scoring that raises (here: the worker cannot run one submission's batches)
    fails that file's report; the files before and after it are checked as usual."""
    import carp_bench.leaderboard.executors as executors
    from carp_bench.leaderboard.scorer import verify_many

    other = tmp_path / "other"
    shutil.copytree(mlp_sub, other)
    broken = tmp_path / "board" / "other.json"
    score(other, tiny_protocol(), executor="serial", out=broken)
    run_task, ran = executors.run_task, []

    def failing(task):
        ran.append(task.submission_root)
        if Path(task.submission_root).resolve() == other.resolve():
            raise ValueError("this worker cannot run it")
        return run_task(task)

    monkeypatch.setattr(executors, "run_task", failing)
    reports = verify_many([reference, broken, reference], protocol=tiny_protocol(),
                          executor="serial")
    assert [r.ok for r in reports] == [True, False, True], [str(r) for r in reports]
    failed = [(n, d) for n, ok, d in reports[1].checks if not ok]
    assert failed == [("result readable", "malformed result: ValueError: this worker cannot run it")]
    assert "bit-identical" in str(reports[2])
    # the shared run stopped at the first failing batch; then each file not yet done ran
    # alone (the broken one failing at its first batch again)
    assert [Path(r).resolve() == other.resolve() for r in ran].count(True) == 2


@functools.cache
def _committed_results() -> tuple[Path, ...]:
    return tuple(sorted(p for p in BOARD.rglob("*.json") if "submissions" not in p.parts))


def test_committed_board_holds_osl_and_idm():
    """The carp/Ring-v0 board holds osl and idm, and the README links every committed
    result, on every board (the history board's results sit in their own folder)."""
    from carp_bench.leaderboard.protocol import board_of

    results = {p: read(p) for p in _committed_results()}
    assert {"osl", "idm"} <= {r["submission"]["name"] for r in results.values()
                              if board_of(r) == "carp/Ring-v0"}
    readme = (BOARD / "README.md").read_text()
    for path, r in results.items():
        link = f"[{r['submission']['name']}]({path.relative_to(BOARD).as_posix()})"
        assert link in readme, link


@pytest.mark.parametrize("path", _committed_results(), ids=lambda p: p.name)
def test_committed_results_verify_without_rescore(path):
    report = verify(path, rescore=False)
    assert report.ok, str(report)


def _rescore_shares() -> int:
    """Into how many shares the committed results' re-scoring is cut: one per xdist
    worker (each share is an xdist group, so one worker re-scores it, once), else one."""
    return int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))


def _rescore_share(path: Path) -> int:
    # every n-th result: each share gets its part of every board (the multi-lane ones cost most)
    return _committed_results().index(path) % _rescore_shares()


def _by_rescored_hold(paths: list[Path]) -> dict[int, list[Path]]:
    """The results by the one hold length of theirs re-scored here: the i-th committed
    result of a board re-scores its (i mod n)-th, so every hold length of every board is
    re-scored by some result (each result's other hold lengths are checked without
    re-scoring, and by `carp-bench verify` in full)."""
    out: dict[int, list[Path]] = {}
    committed = _committed_results()
    for path in paths:
        holds = _committed_meta(path)[0]
        mates = [p for p in committed if p.parent == path.parent]
        out.setdefault(holds[mates.index(path) % len(holds)], []).append(path)
    return out


@functools.cache
def _committed_meta(path: Path) -> tuple[tuple[int, ...], str]:
    """A committed result's hold lengths and its protocol's backend (each file read once)."""
    result = read(path)
    return tuple(result["hold_steps"]), result["protocol"]["backend"]


@functools.cache
def _bit_identical_witnesses() -> frozenset[Path]:
    """The results re-scored on their protocol's own backend, to the bit: for each board
    and hold length, the first result that re-scores that hold length. The others re-score
    on the compiled execution (``backend="numba"``), which gives the same trajectories and
    sums that may differ in the last bits (tests/test_conformance.py holds the two
    executions together on every term): the same check of each result's records, for a
    tenth of the time on the boards that score on numpy."""
    seen, out = set(), set()
    for hold, paths in _by_rescored_hold(list(_committed_results())).items():
        for path in paths:
            if (path.parent, hold) not in seen:
                seen.add((path.parent, hold))
                out.add(path)
    return frozenset(out)


#: The tolerance (relative, absolute below 1) of a re-score on the compiled execution of
#: a result scored on numpy: the conformance test's bound on the sums over vehicles.
COMPILED_TOL = 1e-12


@pytest.fixture(scope="module")
def committed_reports():
    """``committed_reports(path)``: the committed result verified with the first episode
    of the first batch per hold length re-scored (the same every time), alone, against its
    stored record: on the protocol's backend for the witnesses of
    :func:`_bit_identical_witnesses`, on the compiled one for the others. The results of a
    share (all of them, outside xdist) are verified together, in one pool of workers (the
    cores this xdist worker may take: 1 under ``-n auto``, so in this process);
    `carp-bench verify` without --sample and --episodes-per-batch re-scores every batch in
    full, on the protocol's backend."""
    from carp_bench.executors import default_workers
    from carp_bench.leaderboard.scorer import verify_many

    workers = max(1, default_workers() // _rescore_shares())
    witnesses = _bit_identical_witnesses()
    reports: dict[Path, object] = {}

    def report_of(path: Path):
        if path not in reports:
            paths = [p for p in _committed_results() if _rescore_share(p) == _rescore_share(path)]
            shown = []
            with pytest.MonkeyPatch.context() as mp:
                mp.chdir(REPO)
                done, order = [], []
                for hold, mine in _by_rescored_hold(paths).items():
                    own = [p for p in mine if p in witnesses]  # the protocol's backend
                    compiled = [p for p in mine if p not in witnesses]
                    for part, on in ((own, {}), (compiled, {"backend": "numba",
                                                            "tol": COMPILED_TOL})):
                        done += verify_many(part, rescore=True, executor="local",
                                            workers=workers, sample=1, episodes_per_batch=1,
                                            hold_steps=[hold], on_report=shown.append, **on)
                        order += part
            assert shown == done  # each shown once, in order
            reports.update(zip(order, done))
        return reports[path]

    return report_of


def test_every_board_and_hold_length_has_a_bit_identical_witness():
    witnesses = _bit_identical_witnesses()
    for path in _committed_results():
        for hold in _committed_meta(path)[0]:
            assert any(w.parent == path.parent and hold in _by_rescored_hold([w]) for w in
                       witnesses), (path, hold)


@pytest.mark.slow
@pytest.mark.parametrize("path", [
    pytest.param(p, marks=pytest.mark.xdist_group(f"committed-rescore-{_rescore_share(p)}"))
    for p in _committed_results()], ids=lambda p: p.name)
def test_committed_results_verify_with_rescore(path, committed_reports):
    report = committed_reports(path)
    assert report.path == str(path)
    assert report.ok, str(report)
    assert "the first 1 episode(s) of each" in str(report) and "only" in str(report)
    # a witness, or a result whose protocol is the compiled one: on the protocol's backend,
    # to the bit
    if path in _bit_identical_witnesses() or _committed_meta(path)[1] == "numba":
        assert "bit-identical" in str(report) and "on backend=" not in str(report), str(report)
    else:
        assert "on backend=numba, not the protocol's numpy" in str(report), str(report)


def test_verify_sample_spot_checks_a_spread_of_batches(mlp_sub, reference):
    report = verify(reference, submission=mlp_sub, protocol=tiny_protocol(), executor="serial",
                    sample=1)
    assert report.ok and "(1 of 2 batches)" in str(report), str(report)


def test_verify_on_the_compiled_execution_agrees_with_a_numpy_result(mlp_sub, reference,
                                                                     tmp_path):
    from carp_bench.leaderboard.scorer import recompute_aggregates

    assert tiny_protocol().backend == "numpy"
    report = verify(reference, submission=mlp_sub, protocol=tiny_protocol(), executor="serial",
                    backend="numba", tol=1e-12)
    assert report.ok and "on backend=numba, not the protocol's numpy" in str(report), str(report)
    # a forged record (aggregates made to match) is caught there too, by a 1e-9 change
    from carp_bench.scoring import congestion_factor

    data = read(reference)
    forged = data["episodes"][1]
    forged["mu"] *= 1 + 1e-9
    forged["cf"] = congestion_factor(forged["mu"], forged["sigma"])[0]  # holding together
    for h, agg in recompute_aggregates(data, tiny_protocol()).items():
        data["results"][h]["aggregates"] = agg
    bad = tmp_path / "forged.json"
    bad.write_text(dumps_result(data))
    report = verify(bad, submission=mlp_sub, protocol=tiny_protocol(), executor="serial",
                    backend="numba", tol=1e-12)
    assert [n for n, ok, _ in report.checks if not ok] == [
        "re-scored records match on backend=numba, not the protocol's numpy"], str(report)
    with pytest.raises(ValueError, match=r"backend='sumo'.*allowed.*'numpy', 'numba'"):
        verify(reference, submission=mlp_sub, protocol=tiny_protocol(), backend="sumo")


def test_verify_hold_steps_rescores_only_those_and_refuses_others(mlp_sub, reference):
    report = verify(reference, submission=mlp_sub, protocol=tiny_protocol(), executor="serial",
                    hold_steps=[50])
    assert report.ok and "(2 of 2 batches; δ = 50 only)" in str(report), str(report)
    report = verify(reference, submission=mlp_sub, protocol=tiny_protocol(), executor="serial",
                    hold_steps=[70])
    assert not report.ok
    assert "hold lengths to re-score are the result's" in str(report)
    assert "hold_steps=[70]; allowed: one or more of [50]" in str(report)


# ---------------------------------------------------------------------- CLI, board, diagrams
@pytest.mark.slow  # the whole submit path through the CLI (whole suite, CI)
@pytest.mark.needs("viz")
def test_cli_submit_verify_leaderboard_and_plots(tmp_path, monkeypatch, capsys):
    from carp_bench.cli import main

    monkeypatch.chdir(REPO)
    board = tmp_path / "board"
    out = board / "carp" / "Ring-v0" / "osl.json"
    assert main(["submit", "leaderboards/submissions/osl", "--episodes", "2", "--hold-steps",
                 "50", "--executor", "serial", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "reduced protocol" in text and "2 episodes in" in text
    assert main(["verify", str(out), "--executor", "serial"]) == 0
    assert "bit-identical" in capsys.readouterr().out
    assert main(["verify", str(out), "--executor", "serial", "--episodes-per-batch", "1"]) == 0
    assert ("re-scored records match (1 of 1 batches; the first 1 episode(s) of each, 1 in "
            "all): bit-identical") in capsys.readouterr().out
    for diagram in ("speed-time", "position-time"):
        png = tmp_path / f"{diagram}.png"
        assert main(["plot", diagram, str(out), "--episode", "1", "--out", str(png)]) == 0
        assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert "differs" not in capsys.readouterr().err
    # A reduced-protocol result is not ranked; a published one is.
    shutil.copy(BOARD / "carp" / "Ring-v0" / "idm.json", board / "carp" / "Ring-v0" / "idm.json")
    assert main(["leaderboard", "--leaderboard-dir", str(board)]) == 0
    readme = (board / "README.md").read_text()
    assert "| 1 | [idm](carp/Ring-v0/idm.json)" in readme and "[osl]" not in readme
    assert (board / "carp" / "Ring-v0" / "cf_ci.png").exists()


def test_rendering_is_deterministic_and_ranked_by_cf():
    from carp_bench.leaderboard.render import load_results, ranked, render_markdown

    results = load_results(BOARD)
    text = render_markdown(results)
    assert text == render_markdown(results)
    for hold in (50, 70, 100):
        cfs = [a["cf"]["mean"] for _, a in ranked(results, "carp/Ring-v0", hold)]
        assert cfs == sorted(cfs, reverse=True) and len(cfs) >= 2
    # the paper's ring and its variants come first, then the other roads by id
    heads = [line for line in text.splitlines() if line.startswith("## ")]
    firsts = [next(i for i, h in enumerate(heads) if b in h)
              for b in ("carp/Ring-v0", "carp/Highway-v0", "carp/Merge-v0")]
    assert firsts == sorted(firsts), heads


def test_board_flags_results_of_another_scenario_version():
    from carp_bench.leaderboard.protocol import get_protocol
    from carp_bench.leaderboard.render import load_results, render_markdown

    results = load_results(BOARD)
    protocols = {"carp/Ring-v0": get_protocol("carp/Ring-v0")}
    assert "stale" not in render_markdown(results, protocols=protocols)
    ring = next(r for r in results if r["scenario"] == "carp/Ring-v0")
    ring["protocol"] = {**ring["protocol"], "hash": "0" * 64}
    assert "⚠ stale" in render_markdown(results, protocols=protocols)


@pytest.mark.slow
def test_killed_submit_resumes_from_its_partial_file(tmp_path):
    """`carp-bench submit` killed (SIGKILL) after its first batch; the rerun scores only
    the rest, and the result equals an uninterrupted run's. 51 episodes: batches of 25, 25
    and a last one of 1 (a full batch to kill the run in, and less to score again)."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "osl.json"
    partial = tmp_path / "osl.json.partial.jsonl"
    entry = "import sys; from carp_bench.cli import main; sys.exit(main())"
    cmd = [sys.executable, "-c", entry, "submit", str(REPO / "leaderboards/submissions/osl"),
           "--episodes", "51", "--hold-steps", "50", "--executor", "serial", "--no-progress",
           "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if partial.exists() and len(partial.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = len(partial.read_text().splitlines()) - 1
    assert 1 <= kept < 3 and not out.exists()
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert f"resuming: {kept} of 3 batches already scored" in done.stdout
    again = tmp_path / "again.json"
    subprocess.run(cmd[:-1] + [str(again)], cwd=tmp_path, check=True, capture_output=True)
    assert read(out)["episodes"] == read(again)["episodes"]
    assert dumps_aggregates(read(out)) == dumps_aggregates(read(again))


def test_a_worker_rewrites_a_cached_copy_of_a_submission_that_holds_other_files(
        mlp_sub, tmp_path, monkeypatch):
    """A Ray-style task (the submission's files travel with it) whose cached copy in the
    worker's temp folder, named by the hash, holds another submission's files (a copy
    from an earlier, buggy run) writes the copy again and scores the right policy."""
    import dataclasses
    import tempfile

    from carp_bench.leaderboard.executors import _bundle, run_task
    from carp_bench.leaderboard.scorer import plan
    from carp_bench.leaderboard.submission import load_submission

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    task = plan(load_submission(mlp_sub), tiny_protocol())[0]
    task = dataclasses.replace(task, files=_bundle(task))
    other = safetensors_submission(tmp_path / "other", name="other", seed=1)
    stale = tmp_path / "tmp" / "carp-bench-submissions" / task.submission_hash
    shutil.copytree(other, stale)
    assert load_submission(stale).hash != task.submission_hash
    expected = run_task(dataclasses.replace(task, files=None))["records"]
    assert run_task(task)["records"] == expected
    assert load_submission(stale).hash == task.submission_hash


def test_a_worker_that_loses_the_race_to_write_a_submissions_copy_leaves_no_files(
        mlp_sub, tmp_path, monkeypatch):
    """Two workers writing the same submission's copy at once: the one whose rename
    fails (the other's copy is there) uses that copy and removes its own."""
    import dataclasses
    import tempfile
    from pathlib import Path

    from carp_bench.leaderboard.executors import _bundle, _materialise
    from carp_bench.leaderboard.scorer import plan
    from carp_bench.leaderboard.submission import load_submission

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    task = plan(load_submission(mlp_sub), tiny_protocol())[0]
    task = dataclasses.replace(task, files=_bundle(task))
    rename = Path.rename

    def the_other_worker_first(self, target):
        shutil.copytree(self, target)  # the other worker's copy lands first
        return rename(self, target)  # and this one's rename fails: the folder is not empty

    monkeypatch.setattr(Path, "rename", the_other_worker_first)
    root = Path(_materialise(task))
    assert load_submission(root).hash == task.submission_hash
    assert sorted(p.name for p in root.parent.iterdir()) == [task.submission_hash]
