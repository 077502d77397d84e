"""A policy that fails once, through ``carp-bench submit``: recorded, incomplete, non-zero."""

from __future__ import annotations

import json
import textwrap
import time

import pytest

from carp_bench.cli import main
from carp_bench.leaderboard.submission import write_manifest

FLAKY = textwrap.dedent('''
    import numpy as np
    from carp_bench.policies import Advisor

    class Flaky(Advisor):
        """Advises 8 m/s; its 3rd advise() call raises (a transient error)."""

        name = "flaky"

        def __init__(self):
            self.calls = 0

        def advise(self, obs):
            self.calls += 1
            if self.calls == 3:
                raise RuntimeError("transient: lost the GPU for a moment")
            return np.full(len(obs), 8.0)

    def make(scenario, hold_steps, **options):
        return Flaky()
    ''')


@pytest.mark.slow  # the whole submit path through the CLI (whole suite, CI)
def test_submit_records_a_transient_failure_and_exits_non_zero(tmp_path, monkeypatch, capsys):
    root = tmp_path / "flaky"
    root.mkdir()
    (root / "flaky_policy.py").write_text(FLAKY)
    write_manifest(root, name="flaky", authors=["Test User"], contact="test@example.org",
                   scenario="carp/Ring-v0", hold_steps=[50], kind="entry_point",
                   policy={"entry_point": "flaky_policy:make", "path": ".", "options": {}})
    out = tmp_path / "flaky.json"
    monkeypatch.chdir(tmp_path)
    start = time.perf_counter()
    # 26 episodes: the protocol's first batch of 25, where the failure is, and one more
    # batch (of 1) scored after it
    status = main(["submit", str(root), "--trust-code", "--episodes", "26", "--hold-steps", "50",
                   "--executor", "serial", "--no-progress", "--out", str(out)])
    seconds = time.perf_counter() - start
    printed = capsys.readouterr().out
    result = json.loads(out.read_text())
    assert status != 0 and "INCOMPLETE" in printed
    assert result["complete"] is False
    assert result["results"]["50"]["aggregates"]["complete"] is False
    failed = [r for r in result["episodes"] if r["status"] == "failed"]
    # the 3rd call advised the first batch (25 episodes): each of them records the error
    assert [r["episode"] for r in failed] == list(range(25))
    assert {r["reason"] for r in failed} == {
        "advise() raised RuntimeError: transient: lost the GPU for a moment"}
    assert {r["failed_at_hold"] for r in failed} == {2}
    assert result["failed_episodes"] == 25
    assert seconds < 60  # the failed batch is not re-run episode by episode
