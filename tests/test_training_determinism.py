"""Training is deterministic on one machine: the same job run in two separate processes
gives the same weights to the bit (every tensor of the exported policy and of the SB3
checkpoint, the optimiser's state included), and the compiled world's thread count
(``$CARP_BENCH_THREADS``) changes none of them. What changes them (torch's thread count
and the CPU's kernels): docs/reproduction.md."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("sb3_contrib")

from carp_bench.mlp import mlp_from_layers, save_mlp  # noqa: E402
from carp_bench.scenarios import get_scenario  # noqa: E402
from carp_bench.training.configs import PCPConfig, ResidualConfig, config_to_json  # noqa: E402
from carp_bench.training.jobs import TrainJob, run_jobs  # noqa: E402
from carp_bench.training.rl import weight_differences  # noqa: E402

SCENARIO = "carp/Ring-v1"
HOLD = 100

#: Runs one job in a fresh interpreter: the config as JSON, the run folder.
_JOB = """
import json, sys
from carp_bench.training.configs import PCPConfig, ResidualConfig, config_from_dict
from carp_bench.training.jobs import TrainJob, run_jobs
data = json.loads(sys.argv[1])
cls = {"PCPConfig": PCPConfig, "ResidualConfig": ResidualConfig}[data.pop("kind")]
(result,) = run_jobs([TrainJob(config_from_dict(cls, data), sys.argv[2], resume=False)],
                     progress=False)
print(result["path"])
"""


def _config(kind: str, base: Path | None = None) -> PCPConfig | ResidualConfig:
    """Two updates (the second rollout runs the first update's policy) of two rings."""
    holds = get_scenario(SCENARIO).holds(HOLD)
    common = dict(hold_steps=HOLD, scenario=SCENARIO, num_envs=2, eval_episodes=0,
                  total_timesteps=2 * holds * 2, batch_size=2 * holds, backend="numba")
    if kind == "pcp":
        return PCPConfig(**common)  # TRPO
    return ResidualConfig(variant="rp", base_path=str(base), **common)  # PPO + gSDE


def _train_elsewhere(cfg, root: Path, **env) -> Path:
    environ = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]), **env}
    done = subprocess.run([sys.executable, "-c", _JOB, config_to_json(cfg), str(root)],
                          env=environ, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return Path(done.stdout.strip().splitlines()[-1])


def _constant_base(tmp_path: Path) -> Path:
    """A base 'PCP' whose greedy action is always 8 m/s."""
    bias = np.full(36, -5.0)
    bias[8] = 5.0
    folder = tmp_path / "base"
    save_mlp(mlp_from_layers([(np.zeros((36, 3)), bias)], output="argmax",
                             advice_levels_mps=np.linspace(0.0, 35.0, 36)),
             folder / "policy.safetensors")
    return folder


@pytest.mark.slow  # two trainings in fresh interpreters
def test_a_pcp_run_is_the_same_in_another_process_and_on_any_world_thread_count(tmp_path):
    """TRPO (whose update draws from torch's generator) on the compiled world: run in one
    process with two world threads, then in another with one (both must hold: the
    processes and the thread counts differ at once)."""
    cfg = _config("pcp")
    runs = [_train_elsewhere(cfg, tmp_path / f"run{i}", CARP_BENCH_THREADS=str(threads))
            for i, threads in enumerate((2, 1))]
    import torch

    summary = json.loads((runs[0] / "summary.json").read_text())
    assert summary["timesteps"] == cfg.total_timesteps
    assert summary["platform"]["torch"] == torch.__version__  # what the weights depend on
    assert summary["platform"]["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert weight_differences(runs[0], runs[1]) == {}


@pytest.mark.slow  # two trainings in fresh interpreters
@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value is -?infinity")
def test_a_ppo_residual_run_is_the_same_in_another_process(tmp_path):
    """PPO with gSDE (the residuals' learner: noise drawn before each rollout, the offset
    head), and a check that the comparison sees a change: another training seed."""
    cfg = _config("rp", _constant_base(tmp_path))
    a, b = (_train_elsewhere(cfg, tmp_path / f"run{i}") for i in range(2))
    assert weight_differences(a, b) == {}
    other = dataclasses.replace(cfg, seed=1)
    (seed1,) = run_jobs([TrainJob(other, str(tmp_path / "seed1"), resume=False)], progress=False)
    seed1 = Path(seed1["path"])
    diffs = weight_differences(a, seed1)
    assert "policy.safetensors/layers.0.weight" in diffs
    assert "checkpoint.zip/policy.optimizer/state/0/exp_avg" in diffs
