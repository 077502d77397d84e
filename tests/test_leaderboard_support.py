"""Helpers for the leaderboard tests (no tests here): a tiny scenario and protocol, and
submission builders that write every fixture into ``tmp_path`` at test time."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np

from carp_bench.mlp import mlp_from_layers, mlp_to_onnx, save_mlp
from carp_bench.leaderboard.protocol import Protocol, stratified_episodes
from carp_bench.leaderboard.submission import write_manifest
from carp_bench.scenarios import Scenario, get_scenario, register_scenario

TINY_ID = "test/TinyRing-v0"


def tiny_scenario() -> Scenario:
    """carp/Ring-v0 with 100 warm-up and 300 scored steps (6 holds of 50)."""
    try:
        return get_scenario(TINY_ID)
    except ValueError:
        return register_scenario(get_scenario("carp/Ring-v0").replace(
            id=TINY_ID, warmup_steps=100, horizon_steps=300, hold_steps_allowed=(50,),
            description="tests only"))


def tiny_protocol(episodes: int = 6, batch_size: int = 3, budget_s: float = 1.0) -> Protocol:
    return Protocol(id=f"{TINY_ID}/leaderboard", version=1, scenario=tiny_scenario(),
                    hold_steps=(50,), episodes=tuple(stratified_episodes(7, episodes)),
                    batch_size=batch_size, step_time_budget_s=budget_s, bootstrap_reps=200)


def manifest_fields(name: str, kind: str, policy: dict, **extra) -> dict:
    tiny_scenario()  # registered, so the manifest's scenario is known
    return dict(name=name, authors=["Test User"], contact="test@example.org", scenario=TINY_ID,
                hold_steps=[50], kind=kind, policy=policy, **extra)


def random_mlp(seed: int = 0, output: str = "argmax"):
    rng = np.random.default_rng(seed)
    n_out = 36 if output == "argmax" else 1
    layers = [(rng.normal(0, 1, (16, 3)), rng.normal(0, 0.1, 16)),
              (rng.normal(0, 0.5, (n_out, 16)), rng.normal(0, 0.1, n_out))]
    kw = {"advice_levels_mps": np.linspace(0, 35, 36)} if output == "argmax" else {}
    if output == "speed_mps":  # centre the output near a sensible speed
        layers[1] = (layers[1][0], np.array([8.0]))
    return mlp_from_layers(layers, activation="tanh", output=output, **kw)


def safetensors_submission(root: Path, name: str = "mlp", seed: int = 0) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    save_mlp(random_mlp(seed), root / "policy.safetensors")
    write_manifest(root, **manifest_fields(name, "safetensors", {
        "file": "policy.safetensors", "activation": "tanh", "output": "argmax"}))
    return root


def onnx_submission(root: Path, name: str = "onnx-mlp", seed: int = 0) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    mlp_to_onnx(random_mlp(seed, output="speed_mps"), root / "policy.onnx")
    write_manifest(root, **manifest_fields(name, "onnx", {"file": "policy.onnx"}))
    return root


def entry_point_submission(root: Path, name: str, module: str, body: str,
                           options: dict | None = None) -> Path:
    """A Python entry point ``module:make`` whose Advisor's ``advise`` is ``body``."""
    root.mkdir(parents=True, exist_ok=True)
    (root / f"{module}.py").write_text(textwrap.dedent('''
        import time
        import numpy as np
        from carp_bench.policies import Advisor

        class Policy(Advisor):
            name = "test-policy"

            def __init__(self, poison=None, **_):
                self.poison = None if poison is None else np.asarray(poison, dtype=np.float32)

            def poisoned(self, obs):
                if self.poison is None:
                    return np.zeros(len(obs), dtype=bool)
                return np.all(np.abs(obs - self.poison) < 1e-7, axis=1)

            def advise(self, obs):
        ''') + textwrap.indent(textwrap.dedent(body), " " * 8) + textwrap.dedent('''

        def make(scenario, hold_steps, **options):
            return Policy(**options)
        '''))
    write_manifest(root, **manifest_fields(name, "entry_point", {
        "entry_point": f"{module}:make", "path": ".", "options": options or {}}))
    return root


def first_observation(protocol: Protocol, episode: int) -> list[float]:
    """The advisor's first observation of a protocol episode (to make a policy fail on it)."""
    from carp_bench.envs.gym_env import RingAdvisorVectorEnv

    ep = protocol.episodes[episode]
    env = RingAdvisorVectorEnv(num_envs=1, scenario=protocol.scenario, hold_steps=50,
                               advice_levels=None)
    obs, _ = env.reset(seed=[ep.seed], options={"ring_traits": [ep.traits]})
    env.close()
    return [float(x) for x in obs[0]]


def read(path: Path) -> dict:
    return json.loads(Path(path).read_text())
