"""Shipped baselines, residual arithmetic, numpy inference and the model-based advisors."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from carp_bench.baselines import (
    LEARNED_BASELINES, RESIDUAL_VARIANTS, FollowerStopper, HoldHistory, LSTMEncoder,
    PISaturation, ResidualObserver, baseline_dir, load_baseline, load_safetensors,
    offset_indices, residual_advice, residual_indices, residual_offsets, save_safetensors,
)
from carp_bench.mlp import load_mlp, mlp_from_layers
from carp_bench.policies import make_policy
from carp_bench.scenarios import get_scenario

RING = get_scenario("carp/Ring-v0")
HOLDS = (50, 70, 100)


def _obs(n=64, seed=0):
    return np.random.default_rng(seed).uniform(0, 1, (n, 3)).astype(np.float32) * [0.4, 0.4, 0.05]


def test_residual_offsets_are_the_specs():
    assert residual_offsets().tolist() == list(range(-10, 11))
    assert residual_offsets(2, 0.5).tolist() == [-1.0, -0.5, 0.0, 0.5, 1.0]


@pytest.mark.parametrize("base, action, expected", [
    (8.0, 10, 8.0),     # offset 0
    (8.0, 0, 0.0),      # 8 - 10 clipped at 0
    (8.0, 20, 18.0),    # 8 + 10
    (30.0, 20, 35.0),   # 30 + 10 clipped at A_max
    (0.0, 3, 0.0),      # 0 - 7 clipped
    (5.0, 13, 8.0),     # 5 + 3
])
def test_residual_advice_arithmetic_and_clipping(base, action, expected):
    assert residual_advice([base], [action], RING).tolist() == [expected]


def test_residual_advice_rejects_bad_actions():
    with pytest.raises(ValueError, match="residual action"):
        residual_advice([8.0], [21], RING)
    with pytest.raises(ValueError, match="residual action"):
        residual_advice([8.0], [-1], RING)


# The safetensors format by hand (https://github.com/huggingface/safetensors#format): an
# 8-byte little-endian header length, a JSON header {name: {dtype, shape, data_offsets}} with
# an optional "__metadata__" of strings, then the raw little-endian C-order bytes.
_ST_DTYPES = {"F32": "<f4", "F64": "<f8", "I64": "<i8", "I32": "<i4", "F16": "<f2"}


def _read_safetensors_by_hand(path):
    raw = open(path, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    meta = header.pop("__metadata__", {})
    body = raw[8 + n:]
    tensors, end = {}, 0
    for name, info in sorted(header.items(), key=lambda kv: kv[1]["data_offsets"]):
        lo, hi = info["data_offsets"]
        assert lo == end, f"{name}: tensors are not packed back to back"
        end = hi
        tensors[name] = np.frombuffer(body[lo:hi], dtype=_ST_DTYPES[info["dtype"]]).reshape(
            info["shape"])
    assert end == len(body), "trailing bytes after the last tensor"
    return tensors, meta


def _write_safetensors_by_hand(path, tensors, metadata):
    codes = {v: k for k, v in _ST_DTYPES.items()}
    header, chunks, offset = {"__metadata__": metadata}, [], 0
    for name, arr in tensors.items():
        data = np.ascontiguousarray(arr).astype(np.dtype(arr.dtype).newbyteorder("<")).tobytes()
        header[name] = {"dtype": codes[np.dtype(arr.dtype).newbyteorder("<").str],
                        "shape": list(arr.shape), "data_offsets": [offset, offset + len(data)]}
        chunks.append(data)
        offset += len(data)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    path.write_bytes(struct.pack("<Q", len(text)) + text + b"".join(chunks))
    return path


def test_safetensors_files_follow_the_format(tmp_path):
    """save/load_safetensors against a reader and a writer of the format written here from
    its description, not against the safetensors package they call."""
    tensors = {"a": np.arange(6, dtype=np.float32).reshape(2, 3) - 2.5,
               "b": np.array([1.5, -2.0]), "c": np.arange(-3, 9, dtype=np.int64).reshape(3, 2, 2)}
    path = save_safetensors(tmp_path / "x.safetensors", tensors, {"k": "v"})
    by_hand, meta = _read_safetensors_by_hand(path)
    assert meta == {"k": "v"} and set(by_hand) == set(tensors)
    for k, v in tensors.items():
        assert by_hand[k].dtype == v.dtype and by_hand[k].shape == v.shape, k
        np.testing.assert_array_equal(by_hand[k], v)
    back, meta = load_safetensors(path)
    assert meta == {"k": "v"}
    for k, v in tensors.items():
        assert back[k].dtype == v.dtype, k
        np.testing.assert_array_equal(back[k], v)
    # a file written by hand is read as written
    rng = np.random.default_rng(0)
    hand = {"w": rng.normal(size=(4, 3)).astype(np.float32), "i": np.array([7, -1], np.int64),
            "d": rng.normal(size=(2, 2, 2))}
    back, meta = load_safetensors(_write_safetensors_by_hand(tmp_path / "h.safetensors", hand,
                                                             {"format": "hand"}))
    assert meta == {"format": "hand"}
    for k, v in hand.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape, k
        np.testing.assert_array_equal(back[k], v)
    bad = tmp_path / "t.safetensors"
    bad.write_bytes(b"\x00" * 3)
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load_safetensors(bad)


def test_a_pickle_or_zip_renamed_safetensors_is_named_for_what_it_looks_like(tmp_path):
    """Refused unread (safetensors cannot parse it; nothing is unpickled), saying what its
    first bytes are: the usual mistake is a torch or SB3 file renamed."""
    import pickle
    import zipfile

    from carp_bench.mlp import load_mlp

    pickled = tmp_path / "policy.safetensors"
    pickled.write_bytes(pickle.dumps({"layers.0.weight": [1.0]}, protocol=4))
    with pytest.raises(ValueError, match=r"policy.safetensors' is not a readable safetensors "
                                         r"file: its first bytes are those of a pickle"):
        load_mlp(pickled)
    zipped = tmp_path / "model.safetensors"
    with zipfile.ZipFile(zipped, "w") as z:
        z.writestr("policy.pth", b"\x80\x04")
    with pytest.raises(ValueError, match="those of a zip archive"):
        load_mlp(zipped)
    with pytest.raises(ValueError, match="No such file") as missing:
        load_mlp(tmp_path / "nothing.safetensors")
    assert "first bytes" not in str(missing.value)


def _torch_logits(tensors, obs):
    """SB3's MlpPolicy action head written out in torch: Linear, Tanh, ..., Linear."""
    torch = pytest.importorskip("torch")
    x = torch.as_tensor(np.asarray(obs, dtype=np.float64))
    n = sum(1 for k in tensors if k.endswith(".weight"))
    for i in range(n):
        w = torch.as_tensor(np.array(tensors[f"layers.{i}.weight"], dtype=np.float64))
        b = torch.as_tensor(np.array(tensors[f"layers.{i}.bias"], dtype=np.float64))
        x = torch.nn.functional.linear(x, w, b)
        if i < n - 1:
            x = torch.tanh(x)
    return x.numpy()


@pytest.mark.parametrize("name", LEARNED_BASELINES)
def test_shipped_weights_give_a_hand_written_forward_pass(name):
    """The shipped weights, read by hand from the file and run through a torch forward pass
    written here, give the logits and greedy actions of the loaded baseline's net, and the
    actions SB3 chose on the recorded observations at export."""
    folder = baseline_dir(name, 50)
    tensors, _ = _read_safetensors_by_hand(folder / "policy.safetensors")
    check = json.loads((folder / "config.json").read_text())["check"]
    obs = np.asarray(check["observations"], dtype=np.float32)
    logits = _torch_logits(tensors, obs)
    # the greedy action: the argmax of the logits, or a residual's one output rounded into
    # the offsets (the offset head)
    greedy = offset_indices(logits[:, 0]) if logits.shape[1] == 1 else logits.argmax(1)
    np.testing.assert_array_equal(greedy, check["actions"])
    net = make_policy(name, RING, 50).net
    np.testing.assert_allclose(net.logits(obs), logits, rtol=1e-9, atol=1e-9)
    wide = np.random.default_rng(1).uniform(0, 1, (256, obs.shape[1])).astype(np.float32)
    np.testing.assert_allclose(net.logits(wide), _torch_logits(tensors, wide), rtol=1e-9,
                               atol=1e-9)


def test_exported_mlp_matches_sb3_greedy_actions():
    torch = pytest.importorskip("torch")
    pytest.importorskip("sb3_contrib")
    from carp_bench.training.configs import PCPConfig
    from carp_bench.training.rl import _model, export_policy
    from carp_bench.training.vec_env import RingVecEnv

    cfg = PCPConfig(num_envs=2)
    env = RingVecEnv(2, hold_steps=50)
    model = _model(cfg, env, None)
    with torch.no_grad():  # make the logits far from uniform so argmax is decisive
        for p in model.policy.parameters():
            p.mul_(5.0)
    obs = _obs()
    sb3, _ = model.predict(obs, deterministic=True)
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        export_policy(model, Path(d), cfg)
        net = load_mlp(Path(d) / "policy.safetensors")
    np.testing.assert_array_equal(net.act(obs), sb3)
    env.close()


def test_lstm_encoder_matches_torch():
    torch = pytest.importorskip("torch")
    from carp_bench.training.configs import DTIConfig
    from carp_bench.training.dti import _model

    cfg = DTIConfig()
    model = _model(cfg)
    tensors = {k: v.detach().numpy() for k, v in model.state_dict().items()}
    tensors["feature_mean"] = np.zeros(4, dtype=np.float32)
    tensors["feature_std"] = np.ones(4, dtype=np.float32)
    x = np.random.default_rng(0).normal(size=(5, 8, 4)).astype(np.float32)
    with torch.no_grad():
        mu, _ = model.enc(torch.tensor(x))
    np.testing.assert_allclose(LSTMEncoder(tensors).encode(x), mu.numpy(), atol=1e-5)


def test_hold_history_window_and_advice_feature():
    h = HoldHistory(2, 3, RING)
    pc = np.array([[0.1, 0.2, 0.01], [0.3, 0.3, 0.02]])
    w = h.push(pc)
    assert (w[:, :, :3] == pc[:, None, :]).all() and (w[:, :, 3] == 0).all()  # first fills
    h.record(np.array([7.0, np.nan]))
    w = h.push(pc * 2, rings=np.array([True, False]))
    assert w[0, -1, 3] == pytest.approx(0.2) and w[0, -1, 0] == pytest.approx(0.2)
    assert (w[1, :, :3] == pc[1]).all() and (w[1, :, 3] == 0).all()  # ring 1 did not advance
    h.reset(np.array([True, False]))
    w = h.push(pc)
    assert (w[0] == np.concatenate([pc[0], [0.0]])).all()


def test_followerstopper_regions():
    fs = FollowerStopper(RING, desired_speed_mps=7.5)
    v, h = RING.v_max_mps, RING.h_max_m
    # equal speeds (no closing): thresholds 4.5, 5.25, 6.0 m
    obs = np.array([[5 / v, 5 / v, 3 / h], [5 / v, 5 / v, 5 / h], [5 / v, 5 / v, 5.625 / h],
                    [5 / v, 5 / v, 50 / h]])
    np.testing.assert_allclose(fs.advise(obs), [0.0, 5 * (0.5 / 0.75), 6.25, 7.5], atol=1e-6)
    # closing fast on a slow leader at a moderate gap: stop
    assert fs.advise(np.array([[15 / v, 0.0, 20 / h]]))[0] == 0.0


def test_pi_saturation_keeps_state_and_saturates():
    pi = PISaturation(RING, hold_steps=50)
    v, h = RING.v_max_mps, RING.h_max_m
    big_gap = np.array([[6 / v, 6 / v, 60 / h]])
    a1 = pi.advise(big_gap)
    assert a1[0] == pytest.approx(0.5 * 7.0 + 0.5 * 6.0)  # beta=0.5 filter from v_ego
    pi.reset(1)
    tiny_gap = np.array([[6 / v, 3 / v, 3 / h]])  # alpha = 0: follow the leader
    assert pi.advise(tiny_gap)[0] == pytest.approx(3.0)


def test_model_based_advisors_are_registered():
    for name in ("followerstopper", "pi-saturation"):
        policy = make_policy(name, RING, 50)
        assert policy.advise(_obs(4)).shape == (4,)


@pytest.mark.parametrize("hold", HOLDS)
@pytest.mark.parametrize("name", LEARNED_BASELINES)
def test_shipped_baselines_load_and_reproduce_recorded_actions(name, hold):
    folder = baseline_dir(name, hold)
    assert (folder / "policy.safetensors").is_file(), f"{name} d{hold} is not shipped"
    config = json.loads((folder / "config.json").read_text())
    policy = make_policy(name, RING, hold)
    check = config["check"]
    obs = np.asarray(check["observations"], dtype=np.float32)
    # the net's inputs (for residuals: what the observer builds), with the actions the
    # trained SB3 policy chose on them, recorded at export
    actions = (residual_indices(policy.net, obs) if name in RESIDUAL_VARIANTS
               else policy.net.act(obs))
    np.testing.assert_array_equal(actions, check["actions"])
    assert config["hold_steps"] == hold
    harness_obs = _obs(8)
    if policy.observe_traits:  # the harness appends the normalised traits
        harness_obs = np.concatenate([harness_obs, np.full((8, 2), 0.5, np.float32)], axis=1)
    policy.reset(8)
    advice = policy.advise(harness_obs)
    assert advice.shape == (8,)
    assert ((advice >= 0) & (advice <= RING.max_advice_mps)).all()


def test_a_hold_length_without_shipped_weights_names_those_that_ship():
    """A hold length the road allows but no shipped weights were trained at: the error
    says which hold lengths ship and how to train one (not a missing-file error)."""
    with pytest.raises(ValueError, match=r"hold_steps=60 has no shipped rp weights .*allowed: "
                                         rf"a hold length in \[{', '.join(map(str, HOLDS))}\]"):
        load_baseline("rp", 60, RING)


@pytest.mark.parametrize("hold", HOLDS)
@pytest.mark.parametrize("trait", ["reaction", "offset"])
def test_shipped_dti_models(trait, hold):
    folder = baseline_dir(f"dti-{trait}", hold)
    config = json.loads((folder / "config.json").read_text())
    enc = LSTMEncoder(load_safetensors(folder / "policy.safetensors")[0])
    assert enc.latent_dim == 2
    assert enc.encode(np.zeros((3, config["window"], 4))).shape == (3, 2)
    assert (folder / "latents.safetensors").is_file()


def test_residual_observer_shapes():
    rng = np.random.default_rng(0)
    base = mlp_from_layers([(rng.normal(size=(36, 3)), np.zeros(36))], output="argmax",
                           advice_levels_mps=np.linspace(0.0, 35.0, 36))
    obs = _obs(5)
    rp = ResidualObserver(base, RING, "rp")
    o, a_pc = rp.observe(obs)
    assert o.shape == (5, 4) and np.allclose(o[:, 3], a_pc / 35.0)
    ta = ResidualObserver(base, RING, "ta-rp")
    o, _ = ta.observe(obs, traits=np.full((5, 2), 0.5))
    assert o.shape == (5, 6) and (o[:, 4:] == 0.5).all()
    with pytest.raises(ValueError):
        ResidualObserver(base, RING, "perp")


@pytest.mark.slow
def test_evaluate_cli_scores_a_shipped_baseline(tmp_path, capsys):
    """``carp-bench evaluate pcp-osl`` scores the shipped δ=50 weights: its episodes are
    those of a PCP written here from the weights read by hand, on the same seeds, and the
    advice it gave varied (not a constant or no advice; the paper-recipe ``pcp`` of δ=50
    advises one constant speed, so ``pcp-osl`` is the one that shows it)."""
    from carp_bench.cli import main
    from carp_bench.evaluation import episode_seeds, evaluate
    from carp_bench.policies import Advisor

    out = tmp_path / "pcp.json"
    assert main(["evaluate", "pcp-osl", "--scenario", "carp/Ring-v0", "--hold-steps", "50", "--episodes", "3", "--seed", "5",
                 "--json", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    data = json.loads(out.read_text())
    config = json.loads((baseline_dir("pcp-osl", 50) / "config.json").read_text())
    assert data["runs"][0]["policy"] == {"name": "pcp-osl", "hold_steps": 50, "seed": config["seed"],
                                          "trained_on": "carp/Ring-v0"}
    tensors, _ = _read_safetensors_by_hand(baseline_dir("pcp-osl", 50) / "policy.safetensors")

    class HandPCP(Advisor):
        name = "hand-pcp"

        def advise(self, observations):
            logits = _torch_logits(tensors, np.asarray(observations)[:, :3])
            return np.linspace(0.0, RING.max_advice_mps, logits.shape[1])[logits.argmax(1)]

    hand = evaluate(HandPCP(), RING, 50, seeds=episode_seeds(5, 3), progress=False)
    cli = data["episodes"]
    assert [e["seed"] for e in cli] == [e["seed"] for e in hand.episodes]
    for key in ("cf", "mu", "sigma", "advice_mean_abs_change_mps"):
        assert [e[key] for e in cli] == pytest.approx([e[key] for e in hand.episodes]), key
    assert all(e["advice_mean_abs_change_mps"] > 0 for e in cli)
    assert f"{np.mean([e['cf'] for e in cli]):.2f}" in printed


def test_plot_dti_latents_from_shipped_models(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from carp_bench.cli import main

    png = tmp_path / "dti.png"
    assert main(["plot", "dti-latents", "--hold-steps", "70", "--out", str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    # the leaderboard's figures keep their required arguments
    assert main(["plot", "speed-time"]) == 2
    assert "needs: RESULT, --episode" in capsys.readouterr().err


@pytest.mark.slow
def test_reproduce_table1_prints_ours_beside_the_papers(tmp_path, capsys):
    from carp_bench.cli import main

    out = tmp_path / "t1.json"
    assert main(["reproduce", "table1", "--episodes", "2", "--hold-steps", "50",
                 "--policies", "osl", "pcp", "rp", "--json", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "7.42 ± 0.34 / 7.86 ± 0.31 / 3.26 ± 0.85" in text  # the paper's RP at δ=50
    assert "RP vs PCP CF" in text
    data = json.loads(out.read_text())
    assert set(data["ours"]) == {"osl", "pcp", "rp"} and len(data["claims"]) == 1


def test_offset_head_rounds_to_the_residual_action_set():
    """The one-number residual head gives the same action set as Discrete(2 n + 1): the
    nearest integer offset, clipped to [-n, n], as an index."""
    from carp_bench.baselines import offset_indices, residual_indices
    from carp_bench.mlp import mlp_from_layers

    assert offset_indices([-12.0, -10.4, -0.6, -0.4, 0.0, 2.5, 3.5, 9.6, 30.0], 10).tolist() == [
        0, 0, 9, 10, 10, 12, 14, 20, 20]
    net = mlp_from_layers([(np.array([[10.0, 0.0]], dtype=np.float32),
                            np.array([-3.0], dtype=np.float32))], output="offset")
    obs = np.array([[0.0, 0.0], [0.26, 0.0], [2.0, 0.0]], dtype=np.float32)
    assert residual_indices(net, obs, 10).tolist() == [7, 10, 20]
    wrong = mlp_from_layers([(np.zeros((5, 2), dtype=np.float32), np.zeros(5, dtype=np.float32))],
                            output="logits")
    with pytest.raises(ValueError, match="allowed: 'offset' with 1 unit"):
        residual_indices(wrong, obs, 10)


@pytest.mark.parametrize("name", ["rp", "ta-rp", "perp"])
def test_shipped_residuals_sit_on_pcp_osl(name):
    """A shipped residual's base is the shipped pcp-osl of its δ, not the paper-recipe pcp:
    the base advice it observes is pcp-osl's."""
    from carp_bench.baselines import RESIDUAL_BASE

    assert RESIDUAL_BASE == "pcp-osl"
    residual = make_policy(name, RING, 50)
    base = make_policy("pcp-osl", RING, 50)
    obs = np.random.default_rng(3).uniform(0, 0.4, (64, 3)).astype(np.float32)
    np.testing.assert_array_equal(residual.observer.base_advice(obs), base.advise(obs))
    assert base.name == "pcp-osl" and make_policy("pcp", RING, 50).name == "pcp"


def _dti_latents(observer, n=5):
    windows = np.random.default_rng(4).uniform(0, 1, (n, observer.dti_window, 4))
    return [enc.encode(windows) for enc in observer.dti]


@pytest.mark.parametrize("scenario", ["carp/Ring-v0", "carp/Ring-v1"])
@pytest.mark.parametrize("name", ["rp", "perp"])
def test_a_residual_loaded_by_its_folder_sits_on_the_base_of_the_road_it_trained_on(name,
                                                                                    scenario):
    """A shipped residual's config leaves its base PCP and DTI models unset (the shipped
    ones of its road); loaded by name or from its folder, they are the same: its road's
    ``pcp-osl`` and DTI models, never the other ring's."""
    from carp_bench.baselines import load_dti, load_trained, weights_scenario

    obs = _obs(64, seed=5)
    by_name = make_policy(name, scenario, 50)
    by_folder = load_trained(baseline_dir(name, 50, scenario), 50, scenario)
    own_base = make_policy("pcp-osl", scenario, 50).advise(obs)
    other = "carp/Ring-v1" if scenario == "carp/Ring-v0" else "carp/Ring-v0"
    assert not np.array_equal(make_policy("pcp-osl", other, 50).advise(obs), own_base)
    for policy in (by_name, by_folder):
        np.testing.assert_array_equal(policy.observer.base_advice(obs), own_base)
    if name == "perp":
        own = [load_dti(t, 50, scenario=scenario) for t in ("reaction", "offset")]
        for got, want in zip(_dti_latents(by_folder.observer),
                             _dti_latents(ResidualObserver(by_folder.observer.base, scenario,
                                                           "perp", own))):
            np.testing.assert_array_equal(got, want)
    assert weights_scenario(scenario) == scenario
    assert weights_scenario("carp/Highway-v0") == "carp/Ring-v0"  # no weights of its own


@pytest.mark.parametrize("scenario", ["carp/Ring-v0", "carp/Ring-v1"])
def test_each_shipped_readme_trains_with_the_command_its_weights_record(scenario):
    """The README's Training rows are :func:`~carp_bench.experiments.table1.training_rows`
    of the weights' own configs: the road, the seed kept, ``--ship`` only where it ships
    (the rows said ``--ship`` on carp/Ring-v1, which refuses it, and seed 0 for weights of
    seed 2)."""
    from carp_bench.experiments.from_scratch import ScratchBudget
    from carp_bench.experiments.table1 import _DESCRIPTIONS, training_rows

    seeds = None if scenario == "carp/Ring-v0" else ScratchBudget().pcp_osl_seeds
    for name, (_, _, command) in _DESCRIPTIONS.items():
        readme = (baseline_dir(name, HOLDS[0], scenario).parent / "README.md").read_text()
        rows = training_rows(name, command, HOLDS, scenario, seeds)
        assert all(row in readme.split("\n") for row in rows), name
        assert all(f"--scenario {scenario} " in row for row in rows)
        assert all(("--ship" in row) == (scenario == "carp/Ring-v0") for row in rows)
