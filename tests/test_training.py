"""The SB3 VecEnv over the batched world, tiny-budget training runs, DTI, the CLI."""

from __future__ import annotations

import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("sb3_contrib")

from carp_bench.baselines import LSTMEncoder, ResidualObserver, load_safetensors  # noqa: E402
from carp_bench.mlp import load_mlp, mlp_from_layers, save_mlp  # noqa: E402
from carp_bench.scenarios import Scenario  # noqa: E402
from carp_bench.training.configs import (  # noqa: E402
    RESIDUAL_RECIPES, DTIConfig, PCPConfig, ResidualConfig,
)
from carp_bench.training.vec_env import IDEAL_DRIVER, RingVecEnv  # noqa: E402

#: A small, fast ring: 22 vehicles, 30 s warm-up, 60 s horizon (12 holds of 5 s).
TINY = Scenario(id="test/Tiny-v0", ring_length_m=230.0, num_vehicles=22, h_max_m=230.0,
                warmup_steps=300, horizon_steps=600)


def _constant_base(tmp_path, speed_index: int = 8):
    """A 'PCP' whose greedy action is always ``speed_index`` m/s."""
    bias = np.full(36, -5.0)
    bias[speed_index] = 5.0
    mlp = mlp_from_layers([(np.zeros((36, 3)), bias)], output="argmax",
                          advice_levels_mps=np.linspace(0.0, 35.0, 36))
    folder = tmp_path / "base"
    save_mlp(mlp, folder / "policy.safetensors")
    return folder


class _OneRing(gym.Env):
    """A one-ring :class:`RingVecEnv` seen as a ``gymnasium.Env``, so that Gymnasium's and
    SB3's env checkers can inspect what the VecEnv gives SB3: spaces, dtypes, observations
    inside the declared space, seeding, and the end of an episode."""

    metadata = {"render_modes": []}

    def __init__(self, vec_env: RingVecEnv) -> None:
        assert vec_env.num_envs == 1
        self.vec = vec_env
        self.observation_space = vec_env.observation_space
        self.action_space = vec_env.action_space

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.vec.seed(seed)
        return self.vec.reset()[0], {}

    def step(self, action):
        self.vec.step_async(np.array([action]))
        obs, reward, done, infos = self.vec.step_wait()
        info = infos[0]
        truncated = bool(done[0] and info.get("TimeLimit.truncated", False))
        terminated = bool(done[0]) and not truncated
        if done[0]:  # the VecEnv auto-resets: the episode's last observation is in info
            obs = info["terminal_observation"][None]
        return obs[0], float(reward[0]), terminated, truncated, info


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value is -?infinity")  # residual head
@pytest.mark.parametrize("head", ["pcp", "rp"])
def test_vec_env_passes_the_env_checkers(tmp_path, head):
    """Gymnasium's and SB3's checkers on what :class:`RingVecEnv` hands SB3 (one ring)."""
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    def make():
        if head == "pcp":
            return RingVecEnv(1, TINY, hold_steps=100, seed=0)
        base = load_mlp(_constant_base(tmp_path) / "policy.safetensors")
        return RingVecEnv(1, TINY, hold_steps=100, reward="rp", seed=0,
                          observer=ResidualObserver(base, TINY, "rp"))

    gym_check_env(_OneRing(make()), skip_render_check=True)  # incl. reset(seed=) determinism
    sb3_check_env(_OneRing(make()), warn=False)
    env = _OneRing(make())
    obs, _ = env.reset(seed=5)
    for _ in range(TINY.horizon_steps // 100):  # every observation of an episode in the space
        assert env.observation_space.contains(obs), obs
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert np.isfinite(reward)
    assert env.observation_space.contains(obs) and truncated and not terminated


def test_vec_env_sb3_semantics():
    env = RingVecEnv(3, TINY, hold_steps=100, trait_distribution=IDEAL_DRIVER, seed=0)
    obs = env.reset()
    assert obs.shape == (3, 3) and obs.dtype == np.float32
    holds = 0
    while True:
        env.step_async(np.array([8, 8, 8]))
        obs, reward, done, infos = env.step_wait()
        holds += 1
        assert reward.shape == (3,) and obs.shape == (3, 3)
        if done.any():
            break
    assert holds == 6 and done.all()
    for info in infos:
        assert info["terminal_observation"].shape == (3,)
        assert info["TimeLimit.truncated"] is True
        assert info["episode"]["l"] == 6
        assert {"cf", "mu", "sigma"} <= set(info["metrics"])
    # the returned observation is the new episode's first (auto-reset)
    assert env.core.t.tolist() == [0, 0, 0]
    env.close()


def test_vec_env_pcp_speeds_and_residual_head(tmp_path):
    env = RingVecEnv(2, TINY, hold_steps=100, trait_distribution=IDEAL_DRIVER)
    env.reset()
    assert env.advice_for([0, 35]).tolist() == [0.0, 35.0]
    base = load_mlp(_constant_base(tmp_path) / "policy.safetensors")
    res = RingVecEnv(2, TINY, hold_steps=100, reward="rp",
                     observer=ResidualObserver(base, TINY, "rp"))
    obs = res.reset()
    assert obs.shape == (2, 4) and np.allclose(obs[:, 3], 8 / 35)
    assert res.advice_for([0, 20]).tolist() == [0.0, 18.0]
    res.step_async(np.array([10, 10]))
    _, reward, _, _ = res.step_wait()
    assert np.isfinite(reward).all()


def test_vec_env_is_deterministic_per_seed():
    def run(seed):
        env = RingVecEnv(2, TINY, hold_steps=100, trait_distribution=IDEAL_DRIVER, seed=seed)
        env.reset()
        env.step_async(np.array([5, 9]))
        return env.step_wait()[1]

    np.testing.assert_array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))


def _random_return(cfg, episodes_seed: int = 99) -> float:
    from carp_bench.training.rl import make_env

    env = make_env(cfg, seed_offset=episodes_seed)
    env.reset()
    rng = np.random.default_rng(0)
    total = np.zeros(env.num_envs)
    while True:
        env.step_async(rng.integers(0, env.action_space.n, env.num_envs))
        _, r, done, _ = env.step_wait()
        total += r
        if done.all():
            return float(total.mean())


def _policy_return(model, cfg, episodes_seed: int = 99, deterministic: bool = True) -> float:
    from carp_bench.training.rl import make_env

    env = make_env(cfg, seed_offset=episodes_seed)
    obs = env.reset()
    total = np.zeros(env.num_envs)
    while True:
        actions, _ = model.predict(obs, deterministic=deterministic)
        env.step_async(actions)
        obs, r, done, _ = env.step_wait()
        total += r
        if done.all():
            return float(total.mean())


@pytest.mark.slow
@pytest.mark.parametrize("head", ["logits", "offset"])
def test_tiny_residual_training_shows_a_learning_signal(tmp_path, head):
    """A residual over a constant base, trained 12 updates on a small ring from a start
    that is not the answer (SB3's near-uniform init with the paper's TRPO and ``logits``
    head; a residual near 0 over a base advising 0 m/s, with PPO + gSDE and the ``offset``
    head): its return improves
    over training, the trained stochastic policy beats a uniformly random residual, and the
    exported net reproduces SB3's greedy action indices."""
    import dataclasses

    from sb3_contrib import TRPO
    from stable_baselines3 import PPO

    from carp_bench.baselines import residual_indices
    from carp_bench.training.rl import train_rl

    algo = {"logits": dict(algo="trpo", learning_rate=1e-3, gae_lambda=1.0, target_kl=0.05),
            "offset": dict(algo="ppo", learning_rate=3e-3, log_std_init=1.0)}[head]
    base = _constant_base(tmp_path, speed_index=8 if head == "logits" else 0)
    cfg = ResidualConfig(hold_steps=50, scenario=TINY, base_path=str(base),
                         num_envs=16, total_timesteps=16 * 12 * 12, eval_episodes=0,
                         action_head=head, batch_size=192, **algo)
    res = train_rl(cfg, tmp_path / "runs", progress=False)
    returns = [h["episode_return"] for h in res["history"]]
    assert len(returns) == 12
    assert np.mean(returns[-3:]) > returns[0] + 5.0, returns
    model = {"logits": TRPO, "offset": PPO}[head].load(
        tmp_path / "runs" / "rp" / "d50" / "seed0" / "checkpoint.zip")
    uniform = dataclasses.replace(cfg, action_head="logits")
    assert _policy_return(model, cfg, deterministic=False) > _random_return(uniform) + 5.0
    # what was exported reproduces the SB3 policy's greedy action indices
    folder = tmp_path / "runs" / "rp" / "d50" / "seed0"
    net = load_mlp(folder / "policy.safetensors")
    check = json.loads((folder / "config.json").read_text())["check"]
    obs = np.asarray(check["observations"], dtype=np.float32)
    np.testing.assert_array_equal(residual_indices(net, obs), check["actions"])
    greedy = model.predict(obs, deterministic=True)[0]
    if head == "offset":
        greedy = np.clip(np.rint(greedy[:, 0]), -10, 10) + 10
    np.testing.assert_array_equal(residual_indices(net, obs), greedy)


@pytest.mark.slow
def test_pcp_training_runs_checkpoints_and_resumes(tmp_path):
    from carp_bench.training.rl import train_rl

    cfg = PCPConfig(hold_steps=100, scenario=TINY, num_envs=8, total_timesteps=8 * 6 * 2,
                    eval_episodes=0, checkpoint_every=1)
    train_rl(cfg, tmp_path, progress=False)
    run = tmp_path / "pcp" / "d100" / "seed0"
    assert (run / "checkpoint.zip").is_file() and (run / "policy.safetensors").is_file()
    cfg.total_timesteps = 8 * 6 * 4
    res = train_rl(cfg, tmp_path, resume=True, progress=False)
    assert res["timesteps"] == 8 * 6 * 4
    assert len(json.loads((run / "progress.json").read_text())) == 4


@pytest.mark.slow
def test_dti_tiny_training(tmp_path):
    from carp_bench.baselines import PCPAdvisor
    from carp_bench.training.dti import generate_dataset, train_dti

    base = PCPAdvisor(load_mlp(_constant_base(tmp_path) / "policy.safetensors"), TINY)
    cfg = DTIConfig(trait="offset", hold_steps=50, scenario=TINY, episodes_per_value=2,
                    epochs=3, window=4)
    data = generate_dataset(cfg, base)
    assert data["windows"].shape == (7 * 2 * 12, 4, 4)
    counts = np.unique(data["labels"], return_counts=True)[1]
    assert (counts == counts[0]).all()  # equal counts per trait value
    out = train_dti(cfg, tmp_path / "dti", progress=False, base=base)
    assert out["history"][-1]["train_recon"] < out["history"][0]["train_recon"]
    # The reported accuracy, recomputed by hand from what was written: the held-out latents
    # are the shipped encoder's of the held-out episodes' windows, and the accuracy is the
    # nearest-centroid classifier's (standardised by the training latents) on them.
    acc = out["accuracy"]
    assert acc["chance"] == pytest.approx(1 / 7)
    assert acc["test_windows"] + acc["train_windows"] == len(data["windows"])
    held, _ = load_safetensors(tmp_path / "dti" / "latents.safetensors")
    test = np.isin(data["episodes"], held["episode"])
    assert acc["test_windows"] == int(test.sum()) == len(held["latent"]) > 0
    assert acc["test_episodes"] == len(np.unique(held["episode"]))
    enc = LSTMEncoder(load_safetensors(tmp_path / "dti" / "policy.safetensors")[0])
    z = enc.encode(data["windows"])
    np.testing.assert_allclose(held["latent"], z[test], atol=1e-5)
    np.testing.assert_array_equal(held["label"], data["labels"][test])
    mean, std = z[~test].mean(0), z[~test].std(0)
    a, b = (z[~test] - mean) / std, (z[test] - mean) / std
    y_train, y_test = data["labels"][~test], data["labels"][test]
    classes = np.unique(y_train)
    centroids = np.array([a[y_train == c].mean(0) for c in classes])
    nearest = classes[np.linalg.norm(b[:, None] - centroids[None], axis=-1).argmin(1)]
    assert acc["nearest_centroid"] == pytest.approx(np.mean(nearest == y_test))


def test_latent_classifiers_on_known_clusters():
    """Both DTI classifiers on latents whose answer is known: well-separated clusters are
    classified perfectly, and shifted labels are all wrong."""
    from carp_bench.training.dti import logistic_regression_accuracy, nearest_centroid_accuracy

    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    y_train, y_test = np.repeat(np.arange(4), 30), np.repeat(np.arange(4), 10)
    z_train = centres[y_train] + rng.normal(0, 0.5, (120, 2))
    z_test = centres[y_test] + rng.normal(0, 0.5, (40, 2))
    for classify in (nearest_centroid_accuracy, logistic_regression_accuracy):
        assert classify(z_train, y_train, z_test, y_test) == 1.0, classify.__name__
        assert classify(z_train, y_train, z_test, (y_test + 1) % 4) == 0.0, classify.__name__
        # one test point in four mislabelled: exactly 3/4 right
        wrong = y_test.copy()
        wrong[::4] = (wrong[::4] + 1) % 4
        assert classify(z_train, y_train, z_test, wrong) == 0.75, classify.__name__


def test_configs_document_every_field():
    import ast
    import inspect

    from carp_bench.training import configs

    tree = ast.parse(inspect.getsource(configs))
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name.endswith("Config"):
            body = node.body
            for i, stmt in enumerate(body):
                if isinstance(stmt, ast.AnnAssign):
                    nxt = body[i + 1] if i + 1 < len(body) else None
                    assert (isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                            and isinstance(nxt.value.value, str)), \
                        f"{node.name}.{stmt.target.id} has no docstring"


def test_training_rings_can_run_on_the_numba_backend():
    """``backend`` in a training config reaches the VecEnv's world, and the compiled world
    hands the trainer the same observations and rewards as the numpy reference."""
    from carp_bench.training.configs import PCPConfig
    from carp_bench.training.rl import make_env

    envs = {b: make_env(PCPConfig(hold_steps=500, num_envs=2, backend=b)) for b in ("numpy", "numba")}
    assert {b: e.core.world.name for b, e in envs.items()} == {"numpy": "numpy", "numba": "numba"}
    first = {b: e.reset() for b, e in envs.items()}
    np.testing.assert_array_equal(first["numpy"], first["numba"])
    for b, e in envs.items():
        e.step_async(np.array([10, 20]))
    out = {b: e.step_wait() for b, e in envs.items()}
    np.testing.assert_array_equal(out["numpy"][0], out["numba"][0])
    np.testing.assert_allclose(out["numpy"][1], out["numba"][1], rtol=1e-12)
    for e in envs.values():
        e.close()


def test_initial_policies_centre_where_their_configs_say():
    """``pcp-osl`` starts at the scenario's OSL speed, a logits-head residual with a spread
    at offset 0; ``pcp`` (the paper's recipe) and the offset head use SB3's own init."""
    from carp_bench.training.configs import PCP_OSL_SPREAD_MPS
    from carp_bench.training.rl import _offset_head, baseline_name, initial_logits

    osl = PCPConfig(init_spread_mps=PCP_OSL_SPREAD_MPS)
    assert baseline_name(osl) == "pcp-osl" and baseline_name(PCPConfig()) == "pcp"
    assert abs(np.linspace(0, 35, 36)[initial_logits(osl).argmax()] - 7.5) <= 0.5
    residual = ResidualConfig(variant="rp", action_head="logits", init_spread_mps=1.0)
    assert initial_logits(residual).argmax() == residual.n_actions
    assert not _offset_head(residual) and _offset_head(ResidualConfig(variant="ta-rp"))
    with pytest.raises(ValueError, match="variant='x' is invalid"):
        ResidualConfig(variant="x")
    with pytest.raises(ValueError, match="action_head='y' is invalid"):
        ResidualConfig(variant="rp", action_head="y")


def test_a_recipe_value_by_hold_length_is_that_of_the_nearest_listed_hold():
    """PeRP's exploration std is chosen per hold length; another delta takes the nearest
    listed one, and a value set by the caller wins over the recipe."""
    by_hold = RESIDUAL_RECIPES["perp"]["log_std_init"]
    assert isinstance(by_hold, dict) and len(set(by_hold.values())) > 1
    for d, value in by_hold.items():
        assert ResidualConfig(variant="perp", hold_steps=d).log_std_init == value
    nearest = min(by_hold, key=lambda d: abs(d - 90))
    assert ResidualConfig(variant="perp", hold_steps=90).log_std_init == by_hold[nearest]
    assert ResidualConfig(variant="perp", hold_steps=1000).log_std_init == by_hold[max(by_hold)]
    assert ResidualConfig(variant="perp", hold_steps=70, log_std_init=0.5).log_std_init == 0.5
    assert ResidualConfig(variant="rp", hold_steps=100).log_std_init == \
        RESIDUAL_RECIPES["rp"]["log_std_init"]


def test_dti_trait_term_is_the_weighted_error_of_the_first_latent_coordinate():
    """``beta_trait`` adds ``beta_trait * mean((mu_1 - trait)^2)`` to the VAE loss and
    nothing else: the same model and noise with and without the trait labels differ by
    exactly that term."""
    torch = pytest.importorskip("torch")
    from carp_bench.training.dti import _model

    torch.manual_seed(0)
    model = _model(DTIConfig(beta_trait=2.5))
    x, trait = torch.randn(6, 5, 4), torch.randn(6)
    torch.manual_seed(1)
    supervised = model(x, trait)[0]
    torch.manual_seed(1)
    plain = model(x)[0]
    mu = model.enc(x)[0][:, 0]
    assert float(supervised - plain) == pytest.approx(float(2.5 * ((mu - trait) ** 2).mean()), rel=1e-5)
    assert float(supervised - plain) > 0


def test_dti_dataset_advice_is_the_base_plus_one_residual_per_episode(tmp_path):
    """The dataset's advice (the window's last feature, times v_max) is the base PCP's 8 m/s
    plus a constant residual per episode drawn from the integers in [-R, R]: several
    values across episodes, one within each; with R = 0, the base alone (the paper's)."""
    from carp_bench.baselines import PCPAdvisor
    from carp_bench.training.dti import generate_dataset

    base = PCPAdvisor(load_mlp(_constant_base(tmp_path) / "policy.safetensors"), TINY)

    def advice_by_episode(spread):
        cfg = DTIConfig(trait="offset", hold_steps=100, scenario=TINY, episodes_per_value=2,
                        window=2, advice_residual_mps=spread)
        data = generate_dataset(cfg, base)
        advice = data["windows"][:, -1, 3] * TINY.v_max_mps
        later = np.ones(len(advice), dtype=bool)  # the first hold has no previous advice
        for e in np.unique(data["episodes"]):
            later[np.flatnonzero(data["episodes"] == e)[0]] = False
        return {int(e): np.unique(np.round(advice[later & (data["episodes"] == e)], 4))
                for e in np.unique(data["episodes"])}

    spread = advice_by_episode(3.0)
    assert all(len(v) == 1 for v in spread.values())  # one residual per episode
    residuals = np.array([v[0] for v in spread.values()]) - 8.0
    np.testing.assert_allclose(residuals, np.round(residuals), atol=1e-4)
    assert residuals.min() >= -3 and residuals.max() <= 3 and len(np.unique(residuals)) >= 3
    assert {float(v[0]) for v in advice_by_episode(0.0).values()} == {8.0}
    for bad in (-1.0, float("nan"), "8"):
        with pytest.raises(ValueError, match="advice_residual_mps="):
            DTIConfig(advice_residual_mps=bad)


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value is -?infinity")
def test_a_residual_run_can_start_from_another_runs_checkpoint(tmp_path):
    """``start_from`` copies the checkpoint's whole policy (actor, critic, exploration std)
    into the new run's model before it trains, also across hold lengths; a checkpoint
    whose observation differs (TA-RP's into RP) is refused, naming the parameter."""
    import torch
    from stable_baselines3 import PPO

    from carp_bench.training.rl import _model, _start_from, make_env, train_rl

    base = str(_constant_base(tmp_path))
    cfg = ResidualConfig(variant="ta-rp", hold_steps=100, scenario=TINY, base_path=base,
                         num_envs=2, total_timesteps=2 * 6, eval_episodes=0, batch_size=12)
    train_rl(cfg, tmp_path / "runs", progress=False)
    ckpt = tmp_path / "runs" / "ta-rp" / "d100" / "seed0" / "checkpoint.zip"
    source = PPO.load(ckpt).policy.state_dict()
    other = ResidualConfig(variant="ta-rp", hold_steps=50, seed=3, scenario=TINY,
                           base_path=base, num_envs=2, log_std_init=2.0)
    model = _model(other, make_env(other), None)
    assert not torch.equal(model.policy.log_std, source["log_std"])
    _start_from(model, ckpt)
    for name, tensor in model.policy.state_dict().items():
        assert torch.equal(tensor, source[name]), name
    rp = ResidualConfig(variant="rp", hold_steps=100, scenario=TINY, base_path=base, num_envs=2)
    with pytest.raises(ValueError, match="start_from="):
        _start_from(_model(rp, make_env(rp), None), ckpt)
    with pytest.raises(ValueError, match="start_from="):
        _start_from(model, tmp_path / "missing.zip")


def test_training_and_resuming_leave_nothing_in_the_temp_directory(tmp_path, monkeypatch):
    """SB3's default logger makes an empty ``SB3-<date>`` folder in the temp directory at
    every ``learn``; a run and its resume make none there, and with ``tensorboard`` the
    logs go into the run."""
    import tempfile

    from carp_bench.training.rl import train_rl

    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)  # (the suite's conftest sets one)
    cfg = PCPConfig(hold_steps=100, scenario=TINY, num_envs=2, total_timesteps=2 * 6,
                    eval_episodes=0, batch_size=12, checkpoint_every=1)
    train_rl(cfg, tmp_path / "runs", progress=False)
    train_rl(dataclasses.replace(cfg, total_timesteps=4 * 6), tmp_path / "runs",
             resume=True, progress=False)
    assert list(temp.glob("SB3-*")) == []
    train_rl(cfg, tmp_path / "tb", tensorboard=True, progress=False)
    assert list(temp.glob("SB3-*")) == []
    assert list((tmp_path / "tb").rglob("events.out.tfevents.*"))


@pytest.mark.slow  # trains (twice)
@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value is -?infinity")
@pytest.mark.parametrize("what", ["ta-rp", "pcp"])
def test_a_resumed_run_is_the_run_that_was_never_stopped(tmp_path, what):
    """A run stopped after 2 of 4 updates and resumed from its checkpoint ends with the
    same weights and the same per-update returns as one that ran all 4: the checkpoint
    keeps the random generators and the rings' episodes. Both learners: a residual's PPO +
    gSDE (which draws its noise before a rollout starts) and the PCP's TRPO (whose update
    draws from torch's generator)."""
    import torch

    from carp_bench.training.rl import algo_class, train_rl

    base = str(_constant_base(tmp_path))
    holds = 6  # TINY at delta = 100: 600 steps, 6 holds an episode

    def config(steps):
        common = dict(hold_steps=100, scenario=TINY, num_envs=2, eval_episodes=0,
                      total_timesteps=2 * holds * steps, batch_size=12, checkpoint_every=1)
        if what == "pcp":
            return PCPConfig(**common)
        return ResidualConfig(variant=what, base_path=base, **common)

    def run(root, steps, resume=False):
        return train_rl(config(steps), root, resume=resume, progress=False)

    whole = run(tmp_path / "whole", 4)
    run(tmp_path / "stopped", 2)
    resumed = run(tmp_path / "stopped", 4, resume=True)
    assert resumed["timesteps"] == whole["timesteps"] == 2 * holds * 4
    assert [h["episode_return"] for h in resumed["history"]] == [
        h["episode_return"] for h in whole["history"]]
    algo = algo_class(config(1))
    a, b = (algo.load(tmp_path / r / what / "d100" / "seed0" / "checkpoint.zip")
            for r in ("whole", "stopped"))
    for name, tensor in a.policy.state_dict().items():
        assert torch.equal(tensor, b.policy.state_dict()[name]), name


@pytest.mark.parametrize("scenario,shipped", [("carp/Ring-v0", "carp/Ring-v0"),
                                              ("carp/Ring-v1", "carp/Ring-v1"),
                                              ("carp/Ring22-v0", "carp/Ring-v0")])
def test_a_residual_trains_over_the_shipped_base_of_its_road_when_none_is_given(scenario,
                                                                                shipped):
    """Training with no base (``base_path`` unset) observes the shipped ``pcp-osl`` and DTI
    models of the road trained on where they ship, else the paper's ring's: the base that
    loading the run's folder resolves (``weights_scenario``)."""
    from carp_bench.baselines import load_dti
    from carp_bench.policies import make_policy
    from carp_bench.training.rl import _observer

    observer = _observer(ResidualConfig(variant="perp", scenario=scenario, hold_steps=50))
    obs = np.random.default_rng(6).uniform(0, 0.4, (32, 3)).astype(np.float32)
    want = make_policy("pcp-osl", shipped, 50).advise(obs)
    np.testing.assert_array_equal(observer.base_advice(obs), want)
    windows = np.random.default_rng(7).uniform(0, 1, (3, observer.dti_window, 4))
    for enc, trait in zip(observer.dti, ("reaction", "offset")):
        np.testing.assert_array_equal(enc.encode(windows),
                                      load_dti(trait, 50, scenario=shipped).encode(windows))
