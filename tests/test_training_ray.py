"""Training on a Ray cluster: ``reproduce table1 --from-scratch`` and ``train`` with
``--executor ray`` give the serial run's weights, and a rerun trains only what is missing.

The cluster is real and local: a head and a second node, each a ``ray start --block``
process with one CPU started here (so the jobs run on two nodes), with a throwaway
authentication token, stopped by their process ids at the end. The driver is the
``carp-bench`` command in a subprocess, as a user runs it.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: Seconds a node gets to start, and to stop after SIGTERM.
START_S, STOP_S = 120, 30


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_node(args: list[str], log: Path, env: dict) -> subprocess.Popen:
    ray = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
    with open(log, "w") as f:
        proc = subprocess.Popen([ray, "start", *args, "--num-cpus=1", "--disable-usage-stats",
                                 "--node-ip-address=127.0.0.1", "--block"],
                                stdout=f, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
    deadline = time.time() + START_S
    while "block forever" not in log.read_text():
        if proc.poll() is not None or time.time() > deadline:
            _stop(proc)
            pytest.fail(f"ray start {' '.join(args)} did not come up:\n{log.read_text()[-3000:]}")
        time.sleep(0.5)
    return proc


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the ``ray start --block`` process (it stops the node's processes), then
    SIGKILL to its session (what it started) if it is still there."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(STOP_S)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # its own session: only what this node started
    except ProcessLookupError:
        pass
    proc.wait()


@pytest.fixture(scope="module")
def ray_cluster():
    """``{"address", "env"}`` of a local two-node Ray cluster (one CPU each), shared by
    this module's tests (which hold it to one xdist worker); ``env`` is what a driver
    needs: this checkout on PYTHONPATH and the cluster's token."""
    pytest.importorskip("ray")
    # short: Ray's socket paths under its temp dir must fit in 107 characters
    root = Path(tempfile.mkdtemp(prefix="carp-ray-"))
    token = root / "auth_token"
    token.write_text(secrets.token_hex(32))
    env = {**os.environ, "RAY_AUTH_TOKEN_PATH": str(token),
           "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
    port = _free_port()
    nodes = []
    try:
        nodes.append(_start_node(["--head", f"--port={port}", "--include-dashboard=false",
                                  f"--temp-dir={root / 'tmp'}"], root / "head.log", env))
        nodes.append(_start_node([f"--address=127.0.0.1:{port}"], root / "node.log", env))
        yield {"address": f"127.0.0.1:{port}", "env": env}
    finally:
        for proc in reversed(nodes):
            _stop(proc)
        shutil.rmtree(root, ignore_errors=True)


def _cli(cwd: Path, env: dict, *args: str) -> str:
    done = subprocess.run([sys.executable, "-m", "carp_bench", *args, "--no-progress"], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done.stdout


def _weights(root: Path) -> dict[str, str]:
    """sha256 of every safetensors file under ``root`` (the policies, DTI models, latents)."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*.safetensors"))}


def _without_times(state: dict) -> dict:
    return {k: {f: v for f, v in step.items() if f != "seconds"} for k, step in state["done"].items()}


@pytest.mark.xdist_group("ray")  # one Ray cluster at a time on this machine
@pytest.mark.slow
def test_train_on_ray_gives_the_serial_weights_and_a_rerun_trains_only_what_is_missing(
        ray_cluster, tmp_path):
    from carp_bench.experiments.train import train

    budget = ("--hold-steps", "100", "--seeds", "0", "1", "--updates", "1", "--num-envs", "2")
    serial = train("pcp", [100], [0, 1], updates=1, num_envs=2, run_dir=tmp_path / "serial",
                   progress=False)
    on_ray = ("train", "pcp", *budget, "--resume", "--run-dir", "on-ray", "--executor", "ray",
              "--address", ray_cluster["address"])
    first = _cli(tmp_path, ray_cluster["env"], *on_ray)
    assert first.count("(finished before: not trained again)") == 0
    runs = tmp_path / "on-ray" / "pcp" / "d100"
    for seed in (0, 1):
        assert _weights(runs / f"seed{seed}") == _weights(tmp_path / "serial" / "pcp" / "d100" /
                                                          f"seed{seed}")
        summary = json.loads((runs / f"seed{seed}" / "job.json").read_text())["summary"]
        assert summary["validation"] == serial.runs[seed]["summary"]["validation"]
    before = _weights(runs)
    kept = (runs / "seed0" / "job.json").stat().st_mtime_ns
    shutil.rmtree(runs / "seed1")
    again = _cli(tmp_path, ray_cluster["env"], *on_ray)
    assert "seed=0: " in again and again.count("(finished before: not trained again)") == 1
    assert [line for line in again.splitlines() if "not trained again" in line][0].startswith(
        "pcp δ=100 seed=0:")
    assert (runs / "seed0" / "job.json").stat().st_mtime_ns == kept  # seed 0 did not run
    assert _weights(runs) == before  # seed 1 trained again, to the same weights


# After the test above: by then the session's tiny run (trained in the other xdist worker
# meanwhile) is there to compare with.
@pytest.mark.xdist_group("ray")
@pytest.mark.slow
def test_from_scratch_on_ray_gives_the_serial_weights(ray_cluster, tiny_scratch, tmp_path):
    """The serial run is the session's tiny run (tests/scratch_run.py): the same budget,
    hold length and scenario, run serially in one process (interrupted once and resumed:
    the same jobs, each run once)."""
    from carp_bench.experiments.from_scratch import TINY_BUDGET

    serial, serial_out = tiny_scratch["state"], Path(tiny_scratch["out"])
    printed = _cli(tmp_path, ray_cluster["env"], "reproduce", "table1", "--from-scratch",
                   "--budget", "tiny", "--hold-steps", "100", "--out", "on-ray",
                   "--executor", "ray", "--address", ray_cluster["address"])
    assert "Table 1 on carp/Ring-v1 from scratch in on-ray (tiny budget" in printed
    ray_state = json.loads((tmp_path / "on-ray" / "progress.json").read_text())
    weights = _weights(serial_out)
    # PCP, pcp-osl, RP, TA-RP, PeRP (with their base and DTI copies), two DTI models
    assert len(weights) >= 14 and _weights(tmp_path / "on-ray") == weights
    assert _without_times(ray_state) == _without_times(serial)  # validation, best seed, scores
    jobs = sorted(p.parent.relative_to(tmp_path / "on-ray" / "runs").as_posix()
                  for p in (tmp_path / "on-ray" / "runs").rglob("job.json"))
    residuals = [f"{v}/d100/seed{k}" for v in ("perp", "rp", "ta-rp")
                 for k in TINY_BUDGET.residual_seeds]
    assert jobs == sorted(["dti-offset/d100/seed0", "dti-reaction/d100/seed0",
                           "pcp-osl/d100/seed0", "pcp/d100/seed0", *residuals])
