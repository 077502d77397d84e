"""What a hostile submitter and a new user ran into: impersonation, board injection,
wrong outputs caught late, crashes instead of errors, limits, and the submitter's
friction. Each test fails on the code before its fix."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from carp_bench.leaderboard.submission import (MAX_SUBMISSION_BYTES, PICKLE_MESSAGE,
                                               SubmissionError, load_submission, write_manifest)
from test_leaderboard_support import (manifest_fields, onnx_submission,
                                      safetensors_submission, tiny_protocol)

REPO = Path(__file__).resolve().parents[1]
BOARD = REPO / "leaderboards"
RING = "carp/Ring-v0"


def _cli(*argv: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    """``carp-bench ARGV`` run in ``cwd``, in this process (the CLI's ``main``, as the
    console script calls it; a fresh interpreter per call cost about half a second of
    imports, and what these tests check is the CLI's answer): its exit status and what it
    printed, as ``subprocess.run`` gives them. An exception the CLI does not turn into an
    exit status propagates (a traceback a user would see fails the test)."""
    import contextlib
    import io
    import os

    from carp_bench.cli import main

    out, err, here = io.StringIO(), io.StringIO(), os.getcwd()
    try:
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(argv))
            except SystemExit as exit_:  # argparse's usage errors
                code = exit_.code if isinstance(exit_.code, int) else 1
    finally:
        os.chdir(here)
    return subprocess.CompletedProcess(["carp-bench", *argv], code, out.getvalue(),
                                       err.getvalue())


def _ring_onnx(root: Path, name: str, seed: int = 0) -> Path:
    """An ONNX submission for carp/Ring-v0 (the board's scenario)."""
    onnx_submission(root, name=name, seed=seed)
    m = json.loads((root / "manifest.json").read_text())
    m["scenario"] = RING
    (root / "manifest.json").write_text(json.dumps(m))
    return root


# ---------------------------------------------------------------------- impersonation
@pytest.mark.needs("leaderboard")
@pytest.mark.parametrize("name", ["osl", "OSL", "pcp"])
def test_a_builtin_name_is_reserved_for_the_builtin(tmp_path, name):
    """Before: a manifest saying "name": "osl" replaced the baseline's osl.json."""
    sub = _ring_onnx(tmp_path / "evil", name)
    done = _cli("submit", str(sub), "--leaderboard-dir", str(tmp_path / "board"),
                "--no-progress")
    assert done.returncode == 2, done.stdout + done.stderr
    assert "reserved for the built-in policy" in done.stderr and "--builtin" in done.stderr
    assert not (tmp_path / "board" / RING / f"{name}.json").exists()


def test_a_builtin_cannot_pose_as_another_builtin(tmp_path):
    from carp_bench.leaderboard.submission import check_board_entry

    root = tmp_path / "fake-osl"
    write_manifest(root, name="osl", authors=["Mallory"], contact="m@example.org",
                   scenario=RING, hold_steps=[50], kind="builtin", policy={"name": "idm"})
    with pytest.raises(SubmissionError, match="reserved for the built-in policy 'osl'"):
        check_board_entry(load_submission(root), tmp_path / "osl.json")


@pytest.mark.needs("leaderboard")
def test_a_taken_name_needs_replace(tmp_path):
    """A board entry of another submission is replaced only with --replace; the same
    submission re-submitted needs nothing."""
    board = tmp_path / "board"
    (board / RING).mkdir(parents=True)
    shutil.copy(BOARD / RING / "idm.json", board / RING / "mine.json")  # someone else's
    sub = _ring_onnx(tmp_path / "mine", "mine")
    out = board / RING / "mine.json"
    args = ("submit", str(sub), "--out", str(out), "--episodes", "1", "--hold-steps", "50",
            "--executor", "serial", "--no-progress")
    done = _cli(*args)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "already holds" in done.stderr and "--replace" in done.stderr
    assert json.loads(out.read_text())["submission"]["name"] == "idm"  # untouched
    done = _cli(*args, "--replace")
    assert done.returncode == 0, done.stderr
    assert "replacing" in done.stdout
    assert json.loads(out.read_text())["submission"]["name"] == "mine"


@pytest.mark.needs("leaderboard")
def test_a_name_differing_only_in_case_is_taken(tmp_path):
    from carp_bench.leaderboard.submission import check_board_entry

    (tmp_path / RING).mkdir(parents=True)
    shutil.copy(BOARD / RING / "idm.json", tmp_path / RING / "Mine.json")
    sub = load_submission(_ring_onnx(tmp_path / "mine", "mine"))
    with pytest.raises(SubmissionError, match="already holds"):
        check_board_entry(sub, tmp_path / RING / "mine.json")
    assert check_board_entry(sub, tmp_path / RING / "mine.json", replace=True).startswith(
        "replacing")


# ---------------------------------------------------------------------- board injection
HOSTILE = "Eve\n# Pwned\n| x | y |<img src=x onerror=alert(1)>[click](javascript:alert(1))"


@pytest.mark.parametrize("change,field", [
    ({"authors": [HOSTILE]}, "authors[0]"),
    ({"authors": ["a | b <img onerror=x>", "ok\nno"]}, "authors[1]"),
    ({"authors": 5}, "authors"),
    ({"authors": [5]}, "authors[0]"),
    ({"authors": ["x" * 101]}, "authors[0]"),
    ({"authors": ["x"] * 21}, "authors"),
    ({"contact": "javascript:alert(1)"}, "contact"),
    ({"contact": ["a@b.c"]}, "contact"),
    ({"url": "javascript:alert(1)"}, "url"),
    ({"url": "data:text/html,<script>"}, "url"),
    ({"url": "https://ok.example\nno"}, "url"),
    ({"description": "line\nbreak"}, "description"),
    ({"description": "x" * 501}, "description"),
    ({"description": "bidi \u202e override"}, "description"),
    ({"scenario": 7}, "scenario"),
    ({"observe_traits": "yes"}, "observe_traits"),
    ({"policy": {"file": 5}}, "policy.file"),
    ({"policy": {"file": "p.safetensors", "activation": "sigmoid"}}, "policy.activation"),
    ({"policy": {"file": "p.safetensors", "shell": "rm -rf /"}}, "policy"),
    ({"extra": 1}, "unknown field"),
])
def test_every_manifest_field_is_validated(tmp_path, change, field):
    root = safetensors_submission(tmp_path / "m")
    manifest = {**json.loads((root / "manifest.json").read_text()), **change}
    if "policy" in change:
        (root / "p.safetensors").write_bytes((root / "policy.safetensors").read_bytes())
    (root / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(SubmissionError) as err:
        load_submission(root)
    message = str(err.value)
    assert field in message and "allowed" in message, message
    assert "not iterable" not in message and len(message) < 600


def test_valid_text_fields_are_accepted(tmp_path):
    root = safetensors_submission(tmp_path / "m")
    manifest = {**json.loads((root / "manifest.json").read_text()),
                "authors": ["Zoë O'Brien (ETH)", "李雷"], "contact": "https://example.org/me",
                "url": "http://example.org/x?y=1", "description": "An MLP; 3 -> 16 -> 36."}
    (root / "manifest.json").write_text(json.dumps(manifest))
    assert load_submission(root).manifest["authors"][0] == "Zoë O'Brien (ETH)"


def _table_rows(markdown: str) -> list[list[list[str]]]:
    """The tables of a Markdown text, each a list of rows, each a list of cells (a ``|``
    preceded by a backslash is part of a cell)."""
    tables, current = [], []
    for line in markdown.split("\n"):
        if line.startswith("|"):
            cells = re.split(r"(?<!\\)\|", line.strip())
            current.append(cells[1:-1])
        elif current:
            tables.append(current)
            current = []
    if current:
        tables.append(current)
    return tables


def _hostile_results() -> list[dict]:
    """Committed results with hostile text where a submitter's text goes (results written
    by hand bypass the manifest checks; the board must still hold)."""
    from carp_bench.leaderboard.render import load_results

    results = load_results(BOARD)
    results[0]["submission"]["authors"] = [HOSTILE, "Bob | </td><script>x</script>"]
    results[1]["submission"]["name"] = "n|a\nme<b>[x](javascript:alert(1))"
    results[2]["submission"]["authors"] = "# Pwned\n\n## also"
    results[3]["_path"] = "x)(javascript:alert(1)).json"
    return results


def test_rendered_board_is_one_table_per_block_whatever_the_manifests_hold():
    """Before: an author with a newline, '|' and HTML split the row, added a heading and
    carried <img onerror> and javascript: links onto the board."""
    from carp_bench.leaderboard.render import render_markdown

    text = render_markdown(_hostile_results())
    tables = _table_rows(text)
    assert len(tables) >= 9
    for table in tables:
        widths = {len(row) for row in table}
        assert len(widths) == 1, (widths, table[0])
    headings = [line for line in text.split("\n") if line.startswith("#")]
    assert not any("Pwned" in h or "also" in h for h in headings), headings
    assert "<img" not in text and "<script" not in text and "</td>" not in text
    assert "](javascript" not in text and "(javascript:" not in text


def test_rendered_board_as_html_has_no_injected_markup():
    markdown = pytest.importorskip("markdown")
    from carp_bench.leaderboard.render import render_markdown

    html = markdown.markdown(render_markdown(_hostile_results()), extensions=["tables"])
    assert "<img" not in html.replace('<img alt="CF with 95 % CI"', "") and "<script" not in html
    assert "javascript:" not in " ".join(re.findall(r'href="([^"]*)"', html))
    assert "<h1>Pwned" not in html and "<h1># Pwned" not in html
    for table in re.findall(r"<table>(.*?)</table>", html, flags=re.S):
        counts = {len(re.findall(r"<t[dh][ >]", row)) for row in re.findall(r"<tr>(.*?)</tr>",
                                                                             table, flags=re.S)}
        assert len(counts) == 1, counts


def test_a_malformed_result_file_is_skipped_not_fatal(tmp_path):
    from carp_bench.leaderboard.render import render_board

    (tmp_path / RING).mkdir(parents=True)
    shutil.copy(BOARD / RING / "osl.json", tmp_path / RING / "osl.json")
    bad = json.loads((BOARD / RING / "idm.json").read_text())
    bad["results"]["50"]["aggregates"]["cf"]["mean"] = "high"
    (tmp_path / RING / "bad.json").write_text(json.dumps(bad))
    summary = render_board(tmp_path, plot=False)
    assert summary["results"] == 1 and summary["skipped"][0][0] == f"{RING}/bad.json"


def test_a_board_ranks_no_forged_renamed_or_unreadable_result_and_says_why(tmp_path, capsys):
    """Before: a copy of a result with its mean CF raised by 1 ranked first, a copy under
    another file name ranked the submission twice, a truncated file was left out without a
    word, and a non-UTF-8 file or a deeply nested one stopped the render."""
    from carp_bench.cli import main
    from carp_bench.leaderboard.render import render_board

    (tmp_path / RING).mkdir(parents=True)
    for name in ("osl", "idm"):
        shutil.copy(BOARD / RING / f"{name}.json", tmp_path / RING / f"{name}.json")
    forged = json.loads((BOARD / RING / "best-constant.json").read_text())
    forged["results"]["50"]["aggregates"]["cf"]["mean"] += 1.0
    (tmp_path / RING / "best-constant.json").write_text(json.dumps(forged))
    shutil.copy(BOARD / RING / "osl.json", tmp_path / RING / "osl-again.json")
    (tmp_path / RING / "cut.json").write_text((BOARD / RING / "idm.json").read_text()[:500])
    (tmp_path / RING / "pickle.json").write_bytes(b"\x80\x04\x95not json")
    (tmp_path / RING / "deep.json").write_text("[" * 100000 + "]" * 100000)
    summary = render_board(tmp_path, plot=False)
    why = dict(summary["skipped"])
    assert summary["results"] == 2 and len(why) == 5, why
    assert "cf aggregates are not those of its records" in why[f"{RING}/best-constant.json"]
    assert why[f"{RING}/osl-again.json"] == (f"another result of submission 'osl' on this board, "
                                             f"{RING}/osl.json, is ranked")
    for bad in ("cut", "pickle", "deep"):
        assert why[f"{RING}/{bad}.json"].startswith("not readable JSON"), why
    readme = (tmp_path / "README.md").read_text()
    assert "osl.json" in readme  # (a ranked row links its file)
    assert "best-constant.json" not in readme and "osl-again.json" not in readme
    main(["leaderboard", "--leaderboard-dir", str(tmp_path), "--no-plot"])
    printed = capsys.readouterr().out
    assert f"skipped {RING}/deep.json (cannot be rendered: not readable JSON" in printed
    assert main(["verify", str(tmp_path / RING / "deep.json"), "--no-rescore"]) == 1
    assert "[FAIL] readable JSON: RecursionError" in capsys.readouterr().out


# ---------------------------------------------------------------------- wrong outputs
def _onnx_graph(path: Path, out_dim: int | None, out_type: int | None = None,
                in_type: int | None = None) -> None:
    """obs (B, 3) -> Gemm -> (B, out_dim) (or (B,) with out_dim None)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    in_type = in_type or TensorProto.FLOAT
    dim = out_dim or 1
    np_in = np.float64 if in_type == TensorProto.DOUBLE else np.float32
    nodes = [helper.make_node("Gemm", ["obs", "W", "b"], ["z"])]
    inits = [numpy_helper.from_array(np.full((3, dim), 0.1, np_in), "W"),
             numpy_helper.from_array(np.full(dim, 7.0, np_in), "b")]
    out_shape = ["batch", dim]
    last = "z"
    if out_dim is None:
        inits.append(numpy_helper.from_array(np.array([1], np.int64), "ax"))
        nodes.append(helper.make_node("Squeeze", ["z", "ax"], ["s"]))
        last, out_shape = "s", ["batch"]
    if out_type == TensorProto.INT64:
        nodes.append(helper.make_node("Cast", [last], ["c"], to=TensorProto.INT64))
        last = "c"
    graph = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info("obs", in_type, ["batch", 3])],
        [helper.make_tensor_value_info(last, out_type or in_type, out_shape)], inits)
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))


@pytest.mark.needs("leaderboard")
def test_onnx_logits_are_refused_at_load_time(tmp_path):
    """Before: an ONNX model outputting (B, 36) logits was accepted and every episode
    then failed."""
    root = tmp_path / "logits"
    root.mkdir()
    _onnx_graph(root / "p.onnx", 36)
    write_manifest(root, **manifest_fields("logits", "onnx", {"file": "p.onnx"}))
    with pytest.raises(SubmissionError) as err:
        load_submission(root)
    message = str(err.value)
    assert "shape (1, 36)" in message and "m/s" in message and "(B,) or (B, 1)" in message


@pytest.mark.needs("leaderboard")
def test_onnx_integer_output_and_float64_input_are_refused(tmp_path):
    from onnx import TensorProto

    for case, kw, match in (("int", {"out_type": TensorProto.INT64}, "tensor\\(int64\\)"),
                            ("f64in", {"in_type": TensorProto.DOUBLE}, "tensor\\(double\\)")):
        root = tmp_path / case
        root.mkdir()
        _onnx_graph(root / "p.onnx", None, **kw)
        write_manifest(root, **manifest_fields(case, "onnx", {"file": "p.onnx"}))
        with pytest.raises(SubmissionError, match=match):
            load_submission(root)


@pytest.mark.needs("leaderboard")
def test_onnx_fixed_batch_dimension_is_refused(tmp_path):
    """A graph exported with a fixed batch of 4 cannot advise a batch of 25 rings."""
    import onnx

    root = tmp_path / "fixed"
    root.mkdir()
    _onnx_graph(root / "p.onnx", None)
    model = onnx.load(str(root / "p.onnx"))
    model.graph.input[0].type.tensor_type.shape.dim[0].dim_value = 4
    onnx.save(model, str(root / "p.onnx"))
    write_manifest(root, **manifest_fields("fixed", "onnx", {"file": "p.onnx"}))
    with pytest.raises(SubmissionError, match="raised .* on 1 valid observation"):
        load_submission(root)


@pytest.mark.needs("leaderboard")
def test_a_good_onnx_passes_the_probe(tmp_path):
    root = tmp_path / "good"
    root.mkdir()
    _onnx_graph(root / "p.onnx", None)
    write_manifest(root, **manifest_fields("good", "onnx", {"file": "p.onnx"}))
    assert load_submission(root).kind == "onnx"


# ---------------------------------------------------------------------- crashes, echoes
def _result_copy(tmp_path: Path, edit) -> Path:
    data = json.loads((BOARD / RING / "osl.json").read_text())
    edit(data)
    path = tmp_path / "r.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("edit,what", [
    (lambda d: [v.pop("aggregates") for v in d["results"].values()], "aggregates"),
    (lambda d: d.pop("episodes"), "episodes"),
    (lambda d: d.pop("protocol"), "protocol"),
    (lambda d: d["protocol"].pop("hash"), "protocol.hash"),
    (lambda d: d.update(hold_steps="50"), "hold_steps"),
    (lambda d: d["episodes"][3].pop("seed"), "episodes[3]"),
    (lambda d: d["episodes"].__setitem__(0, 5), "episodes[0]"),
    (lambda d: d["submission"].update(name=["x"]), "submission.name"),
    (lambda d: d["protocol"].update(modified=["episodes=abc"]), "protocol known"),
    (lambda d: d["results"]["50"]["aggregates"].update(cf="x"), ""),
])
def test_verify_reports_a_malformed_result_instead_of_crashing(tmp_path, edit, what):
    """Before: verify on a result without `aggregates` raised KeyError."""
    from carp_bench.leaderboard.scorer import verify

    report = verify(_result_copy(tmp_path, edit), rescore=False)
    assert not report.ok
    assert what in str(report), str(report)


def test_verify_of_a_json_list_and_of_garbage_fail_cleanly(tmp_path):
    from carp_bench.leaderboard.scorer import verify

    (tmp_path / "a.json").write_text("[1, 2]")
    (tmp_path / "b.json").write_bytes(b"\xff\xfe not json")
    for name in ("a.json", "b.json"):
        report = verify(tmp_path / name, rescore=False)
        assert not report.ok


def test_verify_cli_on_a_result_without_aggregates(tmp_path):
    path = _result_copy(tmp_path, lambda d: [v.pop("aggregates") for v in d["results"].values()])
    done = _cli("verify", str(path), "--no-rescore")
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert "[FAIL] result structure" in done.stdout


def test_a_long_name_is_not_echoed_in_full(tmp_path):
    root = safetensors_submission(tmp_path / "m")
    manifest = {**json.loads((root / "manifest.json").read_text()), "name": "x" * 10_000}
    (root / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(SubmissionError) as err:
        load_submission(root)
    assert "name=" in str(err.value) and len(str(err.value)) < 400
    assert "10002 characters" in str(err.value)


# ---------------------------------------------------------------------- limits
def test_oversized_submission_is_refused_before_loading(tmp_path):
    """Before: a 224 MB weights file was scored with about 1 GB of memory."""
    root = safetensors_submission(tmp_path / "big")
    with open(root / "policy.safetensors", "r+b") as f:  # sparse: no disk, no memory
        f.truncate(MAX_SUBMISSION_BYTES + 1)
    with pytest.raises(SubmissionError) as err:
        load_submission(root)
    assert "32 MiB" in str(err.value) and "policy.safetensors" in str(err.value)


def test_float64_safetensors_are_accepted_as_float32(tmp_path):
    """The contract: float64 tensors are accepted and converted to float32 on load (the
    MLP keeps float32 weights), so they advise exactly what the float32 file does."""
    from safetensors.numpy import load_file, save_file

    root = safetensors_submission(tmp_path / "f32")
    f64 = tmp_path / "f64"
    shutil.copytree(root, f64)
    tensors = {k: v.astype(np.float64) for k, v in load_file(root / "policy.safetensors").items()}
    save_file(tensors, str(f64 / "policy.safetensors"),
              metadata={"activation": "tanh", "output": "argmax"})
    obs = np.random.default_rng(0).random((50, 3), dtype=np.float32)
    sc = tiny_protocol().scenario
    a = load_submission(root).make_policy(sc, 50).advise(obs)
    b = load_submission(f64).make_policy(sc, 50).advise(obs)
    np.testing.assert_array_equal(a, b)
    save_file({k: v.astype(np.float16) for k, v in tensors.items()},
              str(f64 / "policy.safetensors"), metadata={"activation": "tanh", "output": "argmax"})
    with pytest.raises(SubmissionError, match="dtype float16; allowed: float32"):
        load_submission(f64)


def test_the_contract_states_float64_and_the_size_cap():
    text = (REPO / "SUBMITTING.md").read_text()
    assert "float64" in text and "32 MiB" in text
    assert str(MAX_SUBMISSION_BYTES // 2**20) in text


# ---------------------------------------------------------------------- friction
def test_pickle_hint_gives_the_full_export_command():
    for flag in ("export-sb3 MODEL.zip OUT_DIR", "--name", "--authors", "--contact"):
        assert flag in PICKLE_MESSAGE


@pytest.mark.needs("train")
def test_export_sb3_defaults_to_the_protocols_hold_lengths(tmp_path):
    from stable_baselines3 import PPO

    from carp_bench.envs.gym_env import RingAdvisorEnv
    from carp_bench.leaderboard.export import export_sb3

    env = RingAdvisorEnv(scenario=RING, hold_steps=50)
    model = PPO("MlpPolicy", env, n_steps=16, batch_size=16, seed=0, device="cpu",
                policy_kwargs={"net_arch": [8]})
    model.save(tmp_path / "ppo.zip")
    out = export_sb3(tmp_path / "ppo.zip", tmp_path / "sub", name="ppo", authors=["T"],
                     contact="t@example.org", scenario=RING)
    assert json.loads((out / "manifest.json").read_text())["hold_steps"] == [50, 70, 100]


def test_result_records_the_submission_relative_to_the_board(tmp_path, monkeypatch):
    """Before: the path was relative to the working directory, or absolute outside it."""
    from carp_bench.leaderboard.scorer import score, verify

    board = tmp_path / "board"
    sub = safetensors_submission(board / "submissions" / "mlp")
    out = board / "test" / "TinyRing-v0" / "mlp.json"
    monkeypatch.chdir("/")
    score(sub, tiny_protocol(), executor="serial", out=out)
    recorded = json.loads(out.read_text())["submission"]["path"]
    assert recorded == "submissions/mlp"
    elsewhere = tmp_path / "moved"
    shutil.copytree(board, elsewhere)  # the board moves as a whole: verify still finds it
    monkeypatch.chdir(tmp_path)
    report = verify(elsewhere / "test" / "TinyRing-v0" / "mlp.json", protocol=tiny_protocol(),
                    executor="serial", sample=1)
    assert report.ok, str(report)


@pytest.mark.needs("leaderboard")
def test_submit_outside_a_checkout_says_where_it_writes(tmp_path):
    sub = _ring_onnx(tmp_path / "sub", "mine")
    done = _cli("submit", str(sub), "--episodes", "1", "--hold-steps", "50", "--executor",
                "serial", "--no-progress", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "not a carp-bench checkout" in done.stdout
    assert str(tmp_path / "leaderboards") in done.stdout
    assert str(tmp_path / "runs" / "leaderboard" / RING / "mine.json") in done.stdout


def test_leaderboard_prints_a_summary_and_the_paths_not_the_markdown(tmp_path):
    board = tmp_path / "board"
    (board / RING).mkdir(parents=True)
    for name in ("osl", "idm"):
        shutil.copy(BOARD / RING / f"{name}.json", board / RING / f"{name}.json")
    done = _cli("leaderboard", "--leaderboard-dir", str(board), "--no-plot")
    assert done.returncode == 0, done.stderr
    assert "| rank |" not in done.stdout and len(done.stdout.splitlines()) < 10
    assert "δ=50: 2 ranked" in done.stdout and "README.md" in done.stdout


def test_no_output_mentions_an_issue_number():
    pattern = re.compile(r"issue\s*#?\d+|#\d{1,4}\b", re.IGNORECASE)
    sources = [*(REPO / "carp_bench" / "leaderboard").glob("*.py"),
               REPO / "carp_bench" / "cli" / "leaderboard.py", REPO / "SUBMITTING.md",
               BOARD / "README.md", *(BOARD / "examples").glob("*.py")]
    for path in sources:
        hits = pattern.findall(path.read_text())
        assert not hits, (path, hits)


def test_the_contract_is_linked_from_the_readmes():
    assert "SUBMITTING.md" in (REPO / "README.md").read_text()
    from carp_bench.leaderboard.render import render_markdown

    assert "(../SUBMITTING.md)" in render_markdown([])
    assert "(../SUBMITTING.md)" in (BOARD / "README.md").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("exporter", ["legacy", "dynamo"])
def test_the_torch_onnx_example_runs_through_submit(tmp_path, exporter):
    """The SUBMITTING.md example, as a new user runs it: the script writes a submission,
    `carp-bench submit` scores it under a reduced protocol, `verify` re-scores it."""
    pytest.importorskip("torch")
    if exporter == "dynamo":
        pytest.importorskip("onnxscript")
    sub = tmp_path / "my-advisor"
    script = BOARD / "examples" / "torch_to_onnx.py"
    done = subprocess.run([sys.executable, str(script), str(sub), "--exporter", exporter],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    out = tmp_path / "board" / RING / "torch-onnx-example.json"
    done = _cli("submit", str(sub), "--episodes", "2", "--hold-steps", "50", "--out", str(out),
                "--no-progress")
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads(out.read_text())
    assert result["complete"] and result["submission"]["kind"] == "onnx"
    speeds = [r["mu"] for r in result["episodes"]]
    assert all(0 < s < 35 for s in speeds)
    assert _cli("verify", str(out), "--executor", "serial").returncode == 0


def test_the_torch_safetensors_example_loads_and_scores(tmp_path):
    pytest.importorskip("torch")
    import runpy

    import torch

    sub = tmp_path / "my-mlp"
    script = BOARD / "examples" / "torch_to_safetensors.py"
    # run as `python SCRIPT OUT` runs it, in this process (which has torch imported
    # already: a fresh one spent a second importing it); torch's global RNG, which the
    # script seeds, is left as it was for the tests after this one
    argv = sys.argv
    try:
        sys.argv = [str(script), str(sub)]
        with torch.random.fork_rng(), pytest.raises(SystemExit) as done:
            runpy.run_path(str(script), run_name="__main__")
    finally:
        sys.argv = argv
    assert done.value.code == 0
    loaded = load_submission(sub)
    from carp_bench.scenarios import get_scenario

    advice = loaded.make_policy(get_scenario(RING), 50).advise(np.zeros((4, 3), np.float32))
    assert advice.shape == (4,) and np.all(np.abs(advice - 7.5) < 1.0)


# ---------------------------------------------------------------------- invisible characters
#: Format characters (Unicode category Cf): invisible, so a name or an author holding one
#: reads exactly like another's on the board.
FORMAT_CHARACTERS = ["\u200b", "\u200c", "\u200d", "\u2060", "\u200e", "\u200f", "\u061c",
                     "\ufeff", "\u00ad", "\u2062", "\U000e0041"]


def _with(ch: str) -> list:
    """``(manifest changes, field named in the error)`` with ``ch`` inside each field a
    submitter controls."""
    return [
        ({"name": f"ml{ch}p"}, "name"),
        ({"authors": ["Test User", f"Eve{ch}"]}, "authors[1]"),
        ({"authors": f"Test{ch} User"}, "authors[0]"),
        ({"contact": f"test{ch}@example.org"}, "contact"),
        ({"scenario": f"test/Tiny{ch}-v0"}, "scenario"),
        ({"description": f"An MLP{ch}."}, "description"),
        ({"url": f"https://example.org/{ch}x"}, "url"),
        ({"kind": f"safetensors{ch}"}, "kind"),
        ({"policy": {"file": f"policy{ch}.safetensors", "activation": "tanh"}}, "policy.file"),
        ({"policy": {"file": "policy.safetensors", "activation": f"tanh{ch}"}},
         "policy.activation"),
        ({"policy": {"file": "policy.safetensors", "output": f"argmax{ch}"}}, "policy.output"),
        ({"policy": {"file": "policy.safetensors", f"file{ch}": "x"}}, "policy key"),
        ({"policy": {"50": {"file": f"p{ch}.safetensors"}}}, "policy['50'].file"),
        ({"kind": "builtin", "policy": {"name": f"osl{ch}"}}, "policy.name"),
        ({"kind": "builtin", "policy": {"name": "osl", "options": {"label": f"x{ch}"}}},
         "policy.options.label"),
        ({"kind": "builtin", "policy": {"name": "osl", "options": {f"k{ch}": 1}}},
         "policy.options key"),
        ({"kind": "builtin", "policy": {"name": "osl", "options": {"a": [1, {"b": f"{ch}"}]}}},
         "policy.options.a[1].b"),
        ({"kind": "entry_point", "policy": {"entry_point": f"mod:make{ch}"}},
         "policy.entry_point"),
        ({"kind": "entry_point", "policy": {"entry_point": "mod:make", "path": f".{ch}"}},
         "policy.path"),
        ({"kind": "trained", "policy": {"path": f"d50{ch}"}}, "policy.path"),
    ]


@pytest.mark.parametrize("ch", FORMAT_CHARACTERS, ids=lambda c: f"U+{ord(c):04X}")
def test_format_characters_are_refused_in_every_submitter_field(tmp_path, ch):
    import unicodedata

    assert unicodedata.category(ch) == "Cf"
    root = safetensors_submission(tmp_path / "m")
    valid = json.loads((root / "manifest.json").read_text())
    for i, (change, field) in enumerate(_with(ch)):
        case = tmp_path / f"case{i}"
        case.mkdir()
        shutil.copy(root / "policy.safetensors", case / "policy.safetensors")
        (case / "manifest.json").write_text(json.dumps({**valid, **change}))
        with pytest.raises(SubmissionError) as err:
            load_submission(case, trust_code=True)
        message = str(err.value)
        assert field in message and f"U+{ord(ch):04X}" in message and "allowed" in message, (
            change, message)
        assert ch not in message, message  # the error shows the character escaped


def test_text_that_only_looks_unusual_is_still_accepted(tmp_path):
    """Letters with combining marks (category Mn), right-to-left scripts and emoji are
    text, not format characters."""
    root = safetensors_submission(tmp_path / "m")
    manifest = {**json.loads((root / "manifest.json").read_text()),
                "authors": ["Zoe\u0308 Mu\u0301ller", "\u0645\u062d\u0645\u062f"],
                "description": "A policy \U0001f697 that advises 8 m/s."}
    (root / "manifest.json").write_text(json.dumps(manifest))
    assert load_submission(root).manifest["authors"][1] == "\u0645\u062d\u0645\u062f"


def test_export_sb3_checks_the_manifest_and_the_folder_before_it_writes(tmp_path):
    """Before: it wrote manifests that ``submit`` then refused (a name ``../x`` or a
    built-in's, a contact ``nope``), overwrote a submission folder, and a missing model
    said ``No such file or directory: 'missing.zip.zip'`` once per algorithm."""
    from stable_baselines3 import PPO

    from carp_bench.envs.gym_env import RingAdvisorEnv
    from carp_bench.leaderboard.export import export_sb3
    from carp_bench.leaderboard.submission import load_submission

    model = PPO("MlpPolicy", RingAdvisorEnv(scenario=RING, hold_steps=50), n_steps=16,
                batch_size=16, seed=0, device="cpu", policy_kwargs={"net_arch": [8]})
    model.save(tmp_path / "ppo.zip")
    kw = dict(name="mine", authors=["T"], contact="t@example.org", scenario=RING)
    for change, message in (({"name": "../x"}, "name="), ({"name": "OSL"}, "name='OSL' is reserved "
                             "for the built-in policy 'osl'; allowed: a name of your own"),
                            ({"contact": "nope"}, "contact=")):
        with pytest.raises(ValueError, match=re.escape(message)):
            export_sb3(tmp_path / "ppo.zip", tmp_path / "bad", **{**kw, **change})
        assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="model_path='.*missing.zip' is not a file"):
        export_sb3(tmp_path / "missing.zip", tmp_path / "bad", **kw)
    out = export_sb3(tmp_path / "ppo.zip", tmp_path / "sub", **kw)
    assert load_submission(out).name == "mine"
    with pytest.raises(ValueError, match=r"already holds a submission .*overwrite=True"):
        export_sb3(tmp_path / "ppo.zip", tmp_path / "sub", **{**kw, "name": "other"})
    assert load_submission(out).name == "mine"
    export_sb3(tmp_path / "ppo.zip", tmp_path / "sub", **{**kw, "name": "other"}, overwrite=True)
    assert load_submission(out).name == "other"


def test_submit_refuses_a_protocol_of_another_road_before_it_writes_a_manifest(tmp_path):
    from carp_bench.leaderboard.board import plan_submissions

    with pytest.raises(ValueError, match=r"not a protocol of 'carp/Ring-v1'"):
        plan_submissions(builtin=["reaction-offset"], scenario="carp/Ring-v1",
                         protocol="carp/Ring-v0/history-leaderboard", leaderboard_dir=tmp_path)
    assert not any(tmp_path.iterdir())
