"""Ctrl-C and SIGTERM to a real ``carp-bench submit`` process tree, at random moments."""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TRIES = 10
BATCHES = 4  # 100 episodes in batches of 25


def _proc_table() -> dict[int, tuple[int, str, str]]:
    """``pid -> (ppid, state, start time)`` of every process, from /proc."""
    table = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
        table[int(entry)] = (int(fields[1]), fields[0], fields[19])
    return table


def _descendants(root: int) -> dict[int, str]:
    """``pid -> start time`` of every live descendant of ``root``."""
    table = _proc_table()
    found, frontier = {}, [root]
    while frontier:
        parent = frontier.pop()
        for pid, (ppid, state, start) in table.items():
            if ppid == parent and pid not in found and state != "Z":
                found[pid] = start
                frontier.append(pid)
    return found


def _alive(procs: dict[int, str]) -> list[int]:
    table = _proc_table()
    return [pid for pid, start in procs.items()
            if pid in table and table[pid][2] == start and table[pid][1] != "Z"]


def _default_sigint() -> None:
    """In the child before it runs Python: Ctrl-C's default action. A shell that starts a
    job in the background without job control (``cmd &`` in a script, as a CI runner or
    ``nohup`` may) makes it ignore SIGINT, the child inherits that, and Python then leaves
    SIGINT ignored, so the test's Ctrl-C would not reach the run it interrupts."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _batches(partial: Path) -> int:
    if not partial.exists():
        return 0
    lines = partial.read_text().splitlines()
    good = 0
    for line in lines[1:]:
        try:
            json.loads(line)
        except ValueError:
            break
        good += 1
    return good


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads the process tree from /proc")
def test_sigint_and_sigterm_stop_every_worker_keep_the_partial_file_and_resume(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
    out, reference = tmp_path / "osl.json", tmp_path / "reference.json"
    partial = tmp_path / "osl.json.partial.jsonl"

    def command(result: Path) -> list[str]:
        return [sys.executable, "-m", "carp_bench", "submit", "--builtin", "osl",
                "--episodes", "100", "--hold-steps", "50", "--executor", "local",
                "--workers", "2", "--leaderboard-dir", str(tmp_path / "lb"), "--no-progress",
                "--out", str(result)]

    start = time.perf_counter()
    subprocess.run(command(reference), cwd=tmp_path, env=env, check=True, capture_output=True,
                   timeout=120)
    full = time.perf_counter() - start
    rng = random.Random(14)
    completed = resumed = mid_run = 0
    for attempt in range(TRIES):
        sig = (signal.SIGINT, signal.SIGTERM)[attempt % 2]
        before = _batches(partial)
        log = tmp_path / f"stderr-{attempt}.txt"
        with open(log, "w") as stderr:
            proc = subprocess.Popen(command(out), cwd=tmp_path, env=env, preexec_fn=_default_sigint,
                                    stdout=subprocess.DEVNULL, stderr=stderr)
        tree: dict[int, str] = {}
        start_try = time.perf_counter()
        if attempt < 2:  # during start-up: imports, the pool starting
            fire = start_try + rng.uniform(0.1, 1.0)
        else:  # once the workers are up, a moment in what is left of the run
            while len(tree) < 2 and proc.poll() is None and time.perf_counter() < start_try + 30:
                tree.update(_descendants(proc.pid))
                time.sleep(0.01)
            left_s = max(0.3, (full - 1.0) * (BATCHES - before) / BATCHES)
            fire = time.perf_counter() + rng.uniform(0.0, left_s)
        while time.perf_counter() < fire and proc.poll() is None:
            tree.update(_descendants(proc.pid))
            time.sleep(0.02)
        proc.send_signal(sig)
        signalled = time.perf_counter()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            for pid in [proc.pid, *tree]:
                with contextlib.suppress(OSError):
                    os.kill(pid, signal.SIGKILL)
            pytest.fail(f"try {attempt}: {sig.name} did not stop carp-bench submit in 10 s")
        while _alive(tree) and time.perf_counter() < signalled + 10:
            time.sleep(0.05)
        left = _alive(tree)
        for pid in left:  # clean up before failing
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        err = log.read_text()
        assert not left, f"try {attempt}: {sig.name} left processes {left} behind"
        what = f"try {attempt} ({sig.name} after {fire - start_try:.2f} s): rc {proc.returncode}"
        assert proc.returncode in (0, 130, 143, -signal.SIGINT, -signal.SIGTERM), what + err
        assert "Traceback" not in err or proc.returncode < 0, what + err
        if out.exists():  # finished before the signal: the whole result
            # (a signal in the moment after the result was written, while the command
            # printed or exited, still ends it as interrupted: the result stands, and the
            # partial file may be left beside it only then)
            assert proc.returncode != 0 or not partial.exists(), what
            partial.unlink(missing_ok=True)
            completed += 1
            resumed += before > 0
            _assert_same_result(out, reference)
            out.unlink()
        else:  # the finished batches are all kept
            assert _batches(partial) >= before, what
            mid_run += len(tree) >= 2  # the workers were running
    assert mid_run >= TRIES // 2, f"only {mid_run} signals reached running workers"
    if _batches(partial) == 0:
        # The random moments above may all have come before any batch was done (a fast,
        # idle machine): one more Ctrl-C, once a batch is in the partial file, so that the
        # resume below is always exercised.
        proc = subprocess.Popen(command(out), cwd=tmp_path, env=env, preexec_fn=_default_sigint,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.perf_counter() + 60
        while _batches(partial) == 0 and proc.poll() is None and time.perf_counter() < deadline:
            time.sleep(0.005)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=10)
        assert not out.exists(), "the run finished within milliseconds of its first batch"
        assert proc.returncode in (130, -signal.SIGINT) and _batches(partial) >= 1
    kept = _batches(partial)
    done = subprocess.run(command(out), cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert ("resuming:" in done.stdout) == (kept > 0)
    resumed += kept > 0
    _assert_same_result(out, reference)
    assert resumed >= 1


def _assert_same_result(out: Path, reference: Path) -> None:
    mine, theirs = json.loads(out.read_text()), json.loads(reference.read_text())
    assert mine["episodes"] == theirs["episodes"] and mine["results"] == theirs["results"]


SLOW_POLICY = """
import time
import numpy as np
from carp_bench.policies import Advisor


class Slow(Advisor):
    name = "slow"

    def advise(self, obs):
        time.sleep(0.2)  # 60 holds: 12 s a batch
        return np.full(len(obs), 8.0)


def make(scenario, hold_steps, **options):
    return Slow()
"""


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads the process tree from /proc")
def test_workers_of_a_parent_killed_with_sigkill_exit_by_themselves(tmp_path):
    """SIGKILL cannot be handled: the workers, mid-batch of a slow policy, notice that
    their parent is gone and exit, instead of running their batch out."""
    from carp_bench.leaderboard.submission import write_manifest

    sub = tmp_path / "slow"
    sub.mkdir()
    (sub / "slow_policy.py").write_text(SLOW_POLICY)
    write_manifest(sub, name="slow", authors=["Test User"], contact="test@example.org",
                   scenario="carp/Ring-v0", hold_steps=[50], kind="entry_point",
                   policy={"entry_point": "slow_policy:make", "path": ".", "options": {}})
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
    cmd = [sys.executable, "-m", "carp_bench", "submit", str(sub), "--trust-code",
           "--episodes", "50", "--hold-steps", "50", "--executor", "local", "--workers", "2",
           "--no-progress", "--out", str(tmp_path / "slow.json")]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, preexec_fn=_default_sigint,
                            stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    tree: dict[int, str] = {}
    partial = tmp_path / "slow.json.partial.jsonl"
    deadline = time.perf_counter() + 30
    while proc.poll() is None and time.perf_counter() < deadline:
        tree.update(_descendants(proc.pid))
        if len(tree) >= 3 and partial.exists():  # scoring, two workers (and a tracker) up
            break
        time.sleep(0.02)
    time.sleep(4.0)  # well into their first batch (of 12 s)
    tree.update(_descendants(proc.pid))
    assert proc.poll() is None, "submit ended before it could be killed"
    proc.kill()
    proc.wait()
    killed = time.perf_counter()
    assert len(tree) >= 2, "the workers never started"
    while _alive(tree) and time.perf_counter() < killed + 8:
        time.sleep(0.05)
    left = _alive(tree)
    for pid in left:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    assert not left, f"workers {left} outlived their parent"
    assert time.perf_counter() - killed < 5
