"""The one MLP format (carp_bench.mlp): the shipped baselines' weights and a leaderboard
safetensors submission are one layout, read by one loader and run by one forward pass."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from carp_bench.baselines import LEARNED_BASELINES, baseline_dir, load_builtin_policies
from carp_bench.leaderboard.submission import SubmissionError, load_submission, write_manifest
from carp_bench.mlp import FORMAT, MLP, load_mlp, mlp_from_layers, mlp_to_onnx, save_mlp
from carp_bench.policies import make_policy
from carp_bench.scenarios import get_scenario
from test_leaderboard_support import manifest_fields, random_mlp, tiny_scenario

RING = get_scenario("carp/Ring-v0")
SHIPPED = sorted(p for p in (Path(__file__).resolve().parents[1] / "carp_bench" / "_baselines")
                 .glob("*/d*/policy.safetensors") if not p.parts[-3].startswith("dti-"))


def _obs(n=64, dim=3, seed=0):
    return np.random.default_rng(seed).uniform(0, 1, (n, dim)).astype(np.float32) * 0.4


def _submission(root: Path, weights: Path, output: str) -> Path:
    root.mkdir(parents=True)
    shutil.copyfile(weights, root / "policy.safetensors")
    write_manifest(root, **manifest_fields(root.name, "safetensors", {
        "file": "policy.safetensors", "activation": "tanh", "output": output}))
    return root


def test_one_format_loads_the_shipped_weights_and_a_leaderboard_file(tmp_path):
    """The shipped PCP and a leaderboard submission's file go through the same loader and
    forward pass: the shipped file, submitted as it is, advises what the built-in ``pcp``
    does, and a submission's file loaded as the baselines load theirs advises what the
    leaderboard's policy does."""
    load_builtin_policies()
    shipped = baseline_dir("pcp", 50) / "policy.safetensors"
    builtin = make_policy("pcp", RING, 50)
    assert type(builtin.net) is MLP and builtin.net.output == "argmax"
    as_submission = load_submission(_submission(tmp_path / "shipped-pcp", shipped, "argmax"))
    policy = as_submission.make_policy(tiny_scenario(), 50)
    assert type(policy.mlp) is MLP
    obs = _obs(256)
    np.testing.assert_array_equal(policy.advise(obs), builtin.advise(obs))
    np.testing.assert_array_equal(policy.advise(obs), load_mlp(shipped)(obs))

    ours = tmp_path / "ours.safetensors"
    save_mlp(random_mlp(4), ours)
    sub = load_submission(_submission(tmp_path / "theirs", ours, "argmax"))
    np.testing.assert_array_equal(sub.make_policy(tiny_scenario(), 50).advise(obs),
                                  load_mlp(ours)(obs))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: f"{p.parts[-3]}-{p.parts[-2]}")
def test_shipped_weights_are_in_the_one_layout(path):
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        meta, names = f.metadata(), set(f.keys())
        dtypes = {f.get_tensor(k).dtype for k in names}
    config = json.loads((path.parent / "config.json").read_text())
    kind = config["kind"]
    residual_output = "offset" if config.get("action_head") == "offset" else "logits"
    assert meta == {"format": FORMAT, "activation": "tanh",
                    "output": "argmax" if kind == "pcp" else residual_output}
    n = len([k for k in names if k.endswith(".weight")])
    expected = {f"layers.{i}.{p}" for i in range(n) for p in ("weight", "bias")}
    assert names == expected | ({"advice_levels_mps"} if kind == "pcp" else set())
    assert dtypes == {np.dtype(np.float32)}
    if kind == "pcp":
        np.testing.assert_array_equal(load_mlp(path).advice_levels_mps, np.arange(36.0))


def _header(path: Path) -> str:
    blob = path.read_bytes()
    return blob[8:8 + int.from_bytes(blob[:8], "little")].decode()


def test_the_same_weights_are_written_as_the_same_bytes(tmp_path):
    """safetensors orders its header by a random hash per process; the files here are
    canonical (sorted header, same length), so the same weights are the same file, and
    they still load as what was saved."""
    from safetensors.numpy import load_file

    from carp_bench.mlp import save_safetensors

    tensors = {f"t{i}": np.full(i + 1, i, np.float32) for i in range(6)}
    meta = {f"key{i}": str(i) for i in range(8)}
    a = save_safetensors(tmp_path / "a.safetensors", tensors, meta)
    b = save_safetensors(tmp_path / "b.safetensors", dict(reversed(tensors.items())),
                         dict(reversed(meta.items())))
    assert a.read_bytes() == b.read_bytes()
    header = json.loads(_header(a))
    assert list(header) == sorted(header) and list(header["__metadata__"]) == sorted(meta)
    loaded = load_file(str(a))
    assert loaded.keys() == tensors.keys()
    for k, v in tensors.items():
        np.testing.assert_array_equal(loaded[k], v)
    mlp = random_mlp(0)
    assert save_mlp(mlp, tmp_path / "m1.safetensors").read_bytes() == \
        save_mlp(mlp, tmp_path / "m2.safetensors").read_bytes()


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: f"{p.parts[-3]}-{p.parts[-2]}")
def test_shipped_weights_have_a_canonical_header(path):
    header = json.loads(_header(path))
    assert list(header) == sorted(header)
    assert list(header["__metadata__"]) == sorted(header["__metadata__"])


def _legacy_file(path: Path, layers) -> Path:
    from safetensors.numpy import save_file

    tensors = {}
    for i, (w, b) in enumerate(layers):
        tensors[f"pi.{i}.weight"], tensors[f"pi.{i}.bias"] = w, b
    save_file(tensors, str(path), metadata={"format": "carp-bench mlp-policy"})
    return path


def test_the_legacy_pi_layout_is_read_as_tanh_logits(tmp_path):
    """Old training runs wrote ``pi.{i}.*`` (tanh, action logits): read as the same numbers,
    refused as a leaderboard file with the layout it needs."""
    rng = np.random.default_rng(0)
    layers = [(rng.normal(size=(8, 3)).astype(np.float32), rng.normal(size=8).astype(np.float32)),
              (rng.normal(size=(21, 8)).astype(np.float32), rng.normal(size=21).astype(np.float32))]
    mlp = load_mlp(_legacy_file(tmp_path / "old.safetensors", layers))
    assert (mlp.activation, mlp.output, mlp.n_out) == ("tanh", "logits", 21)
    obs = _obs()
    by_hand = np.tanh(obs.astype(np.float64) @ layers[0][0].T.astype(np.float64) + layers[0][1]) \
        @ layers[1][0].T.astype(np.float64) + layers[1][1]
    np.testing.assert_allclose(mlp.logits(obs), by_hand, rtol=1e-12)
    np.testing.assert_array_equal(mlp.act(obs), by_hand.argmax(1))
    with pytest.raises(ValueError, match="not speeds"):
        mlp(obs)
    sub = tmp_path / "old-sub"
    sub.mkdir()
    shutil.copyfile(tmp_path / "old.safetensors", sub / "policy.safetensors")
    write_manifest(sub, **manifest_fields("old", "safetensors", {"file": "policy.safetensors"}))
    with pytest.raises(SubmissionError, match=r"layers\.\{i\}\.weight"):
        load_submission(sub).make_policy(tiny_scenario(), 50)


@pytest.mark.needs("leaderboard")
def test_logits_advise_no_speed_and_levels_belong_to_argmax(tmp_path):
    logits = mlp_from_layers([(np.ones((21, 3)), np.zeros(21))], output="logits")
    with pytest.raises(ValueError, match="advises no speed"):
        mlp_to_onnx(logits, tmp_path / "x.onnx")
    with pytest.raises(ValueError, match="for output='argmax' only"):
        mlp_from_layers([(np.ones((1, 3)), np.zeros(1))], output="speed_mps",
                        advice_levels_mps=[1.0])
    back = load_mlp(save_mlp(logits, tmp_path / "l.safetensors"))
    assert back.output == "logits" and back.advice_levels_mps is None


def test_the_forward_pass_is_float64_on_float32_weights():
    """Weights are rounded to float32 (the stored precision); the maths is float64, so the
    result is the float64 product of the float32 numbers."""
    rng = np.random.default_rng(3)
    w, b = rng.normal(size=(5, 3)), rng.normal(size=5)
    mlp = mlp_from_layers([(w, b)], output="logits")
    obs = rng.uniform(size=(7, 3))
    expected = obs.astype(np.float32).astype(np.float64) @ w.astype(np.float32).T.astype(
        np.float64) + b.astype(np.float32)
    assert mlp.logits(obs).dtype == np.float64
    np.testing.assert_array_equal(mlp.logits(obs), expected)


def test_training_and_export_sb3_share_one_exporter(tmp_path):
    """A PCP as ``carp-bench train`` exports it is the file ``carp-bench export-sb3`` makes
    of the same model: the same tensors, metadata and advice."""
    pytest.importorskip("sb3_contrib")
    from carp_bench.leaderboard.export import sb3_policy_to_mlp
    from carp_bench.training.configs import PCPConfig
    from carp_bench.training.rl import _model, export_policy
    from carp_bench.training.vec_env import RingVecEnv

    cfg = PCPConfig(num_envs=2)
    env = RingVecEnv(2, hold_steps=50)
    model = _model(cfg, env, None)
    export_policy(model, tmp_path / "run", cfg)
    trained = load_mlp(tmp_path / "run" / "policy.safetensors")
    exported = load_mlp(save_mlp(sb3_policy_to_mlp(model, RING.max_advice_mps),
                                 tmp_path / "sub.safetensors"))
    assert (trained.output, trained.activation) == (exported.output, exported.activation)
    for a, b in zip(trained.weights + trained.biases, exported.weights + exported.biases):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(trained.advice_levels_mps, exported.advice_levels_mps)
    np.testing.assert_array_equal(trained(_obs()), exported(_obs()))
    env.close()


@pytest.mark.parametrize("name", LEARNED_BASELINES)
def test_the_built_in_learned_baselines_run_the_one_mlp(name):
    load_builtin_policies()
    assert type(make_policy(name, RING, 50).net) is MLP
