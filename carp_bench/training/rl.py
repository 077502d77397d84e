"""Training the PCP and the residual policies with SB3 (TRPO by default).

A run lives in ``<run_dir>/<name>/d<delta>/seed<k>/``: ``checkpoint.zip`` (SB3's own
format, resumable; never shipped), ``progress.json`` (per update: timesteps, mean return,
mean CF of the episodes that ended), ``policy.safetensors`` + ``config.json`` (what is
shipped) and TensorBoard logs under ``tb/`` when asked for.
"""

from __future__ import annotations

import dataclasses
import json
import random
import shutil
import time
from pathlib import Path

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback

from carp_bench.baselines import (
    PCPAdvisor, ResidualAdvisor, ResidualObserver, baseline_dir, load_dti, DTI_TRAITS,
    RESIDUAL_BASE, SHIPPED_SCENARIO, load_residual_base, offset_indices, weights_scenario,
)
from carp_bench.mlp import load_mlp, mlp_from_sb3, save_mlp
from carp_bench.policies import osl_speed
from carp_bench.scenarios import get_scenario
from carp_bench.training.configs import PCPConfig, ResidualConfig, config_to_json
from carp_bench.training.vec_env import IDEAL_DRIVER, RingVecEnv

__all__ = ["baseline_name", "make_env", "train_rl", "export_policy", "run_path", "validate",
           "VALIDATION_STREAM", "select_best", "algo_class", "deterministic_torch",
           "weight_differences", "training_platform"]

#: The development stream of the validation episodes (:mod:`carp_bench.development`;
#: until version 1 they were run seed 10 000's, seeds below 2**32 like a board's).
VALIDATION_STREAM = "validation"


def run_path(run_dir: Path, name: str, hold_steps: int, seed: int) -> Path:
    return Path(run_dir) / name / f"d{hold_steps}" / f"seed{seed}"


def _observer(cfg: ResidualConfig) -> ResidualObserver:
    scenario = get_scenario(cfg.scenario)
    shipped = weights_scenario(cfg.scenario)  # where an unset base or DTI model comes from
    base = load_residual_base(cfg.hold_steps, shipped, cfg.base_path)
    dti = []
    if cfg.variant == "perp":
        dti = [load_dti(t, cfg.hold_steps, cfg.dti_paths.get(t), shipped) for t in DTI_TRAITS]
    return ResidualObserver(base, scenario, cfg.variant, dti, cfg.dti_window)


def baseline_name(cfg: PCPConfig | ResidualConfig) -> str:
    """``pcp`` (the paper's recipe: SB3's init), ``pcp-osl`` (started at the OSL speed) or
    the residual's variant."""
    if isinstance(cfg, PCPConfig):
        return "pcp" if cfg.init_spread_mps is None else "pcp-osl"
    return cfg.variant


def make_env(cfg: PCPConfig | ResidualConfig, seed_offset: int = 0) -> RingVecEnv:
    """The training VecEnv of a config: its rings draw their episodes from the development
    protocol's stream ``"training"`` of ``cfg.scenario``, run seed ``cfg.seed +
    seed_offset`` (:func:`~carp_bench.development.training_seeder`)."""
    if isinstance(cfg, PCPConfig):
        if cfg.driver not in ("ideal", "simulated"):
            raise ValueError(f"driver={cfg.driver!r} is invalid; allowed: ['ideal', 'simulated']")
        return RingVecEnv(cfg.num_envs, cfg.scenario, cfg.hold_steps, reward="pc",
                          advice_levels=cfg.advice_levels,
                          trait_distribution=IDEAL_DRIVER if cfg.driver == "ideal" else None,
                          seed=cfg.seed + seed_offset, backend=cfg.backend)
    return RingVecEnv(cfg.num_envs, cfg.scenario, cfg.hold_steps, reward=cfg.reward,
                      observer=_observer(cfg), n_actions=cfg.n_actions, eps_mps=cfg.eps_mps,
                      action_head=cfg.action_head, seed=cfg.seed + seed_offset,
                      backend=cfg.backend, num_advised=cfg.train_num_advised)


class _Progress(BaseCallback):
    """tqdm bar, per-update log (mean return and CF of finished episodes), checkpoints."""

    def __init__(self, total: int, run: Path | None, every: int, reward_scale: float,
                 show: bool, exact: bool = False) -> None:
        super().__init__()
        self.exact = exact
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, unit="hold", desc="train", disable=not show,
                        dynamic_ncols=True)
        self.run, self.every, self.scale = run, every, reward_scale
        self.returns: list[float] = []
        self.cfs: list[float] = []
        self.history: list[dict] = []
        self.updates = 0
        self._last = 0

    def _on_training_start(self) -> None:
        self._last = self.model.num_timesteps
        if self.run is not None and (self.run / "progress.json").is_file():
            self.history = json.loads((self.run / "progress.json").read_text())
        if self.exact:
            self._keep_rng_after_updates()

    def _keep_rng_after_updates(self) -> None:
        """Keep the torch generator's state right after each update: the next rollout
        starts from it. Its first draw is the gSDE noise, taken before _on_rollout_start,
        and TRPO's update draws from it too (sb3-contrib's conjugate-gradient solver starts
        from a random vector), so neither the rollout's end nor its start has the state
        that the next rollout starts from."""
        import torch

        update = self.model.train

        def update_then_keep_rng() -> None:
            update()
            self._torch_rng = torch.get_rng_state()

        self.model.train = update_then_keep_rng

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            if "episode" in info:
                self.returns.append(info["episode"]["r"])
                self.cfs.append(info["metrics"]["cf"])
        self.bar.update(self.model.num_timesteps - self._last)
        self._last = self.model.num_timesteps
        return True

    def _on_rollout_end(self) -> None:
        self.updates += 1
        if self.returns:
            row = {"timesteps": int(self.model.num_timesteps), "time_s": time.time(),
                   "episode_return": float(np.mean(self.returns)),
                   "episode_cf": float(np.mean(self.cfs)), "episodes": len(self.returns)}
            self.history.append(row)
            self.logger.record("rollout/episode_cf", row["episode_cf"])
            self.bar.set_postfix(ret=f"{row['episode_return']:.1f}", cf=f"{row['episode_cf']:.2f}")
            self.returns, self.cfs = [], []

    def _on_rollout_start(self) -> None:
        # After the previous rollout's update: the checkpoint has its weights.
        if self.run is not None and self.updates and self.updates % self.every == 0:
            self.save()

    def save(self) -> None:
        import torch

        self.model.save(self.run / "checkpoint.zip", exclude=["train"])  # not the wrapper
        (self.run / "progress.json").write_text(json.dumps(self.history, indent=0))
        env = _rings(self.model.get_env())
        if self.exact and self.updates:
            # every ring is at the start of an episode: save what continues the run exactly
            torch.save({"torch": self._torch_rng, "numpy": np.random.get_state(),
                        "python": random.getstate(), "env": env.episode_state()},
                       self.run / _RESUME_STATE)

    def _on_training_end(self) -> None:
        self.bar.close()


def deterministic_torch() -> None:
    """Put torch in the state every trainer runs in: one intra-op thread (tiny nets: ~4x
    faster than torch's default on a shared 2-core box, and a reduction split over
    threads adds in another order: 2 threads changed a tiny run's weights by ~1e-7 after
    2 updates) and deterministic algorithms where torch has a choice (on the CPU it has
    almost none; a CUDA op without one only warns). With it, and every generator seeded
    from the config, a run gives the same weights to the bit on the same machine
    (``tests/test_training_determinism.py``; docs: Reproduction)."""
    import torch

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True, warn_only=True)


def quiet_logger(model, tensorboard: str | None = None) -> None:
    """Without ``tensorboard``, give ``model`` a logger that writes nowhere. SB3's own
    (``verbose=0``, no ``tensorboard_log``) writes nowhere too, but its ``configure``
    first makes an empty folder ``SB3-<date>`` in the system's temp directory at every
    ``learn``: one per training run, resume and benchmark, never removed."""
    if tensorboard is None:
        from stable_baselines3.common.logger import Logger

        model.set_logger(Logger(folder=None, output_formats=[]))


def algo_class(cfg):
    """The SB3 class of ``cfg.algo`` (``trpo``: sb3-contrib's TRPO; ``ppo``: SB3's PPO)."""
    if cfg.algo == "trpo":
        from sb3_contrib import TRPO

        return TRPO
    if cfg.algo == "ppo":
        from stable_baselines3 import PPO

        return PPO
    raise ValueError(f"algo={cfg.algo!r} is invalid; allowed: ['trpo', 'ppo']")


def _model(cfg, env, tensorboard: str | None):
    import torch

    deterministic_torch()
    holds = cfg.n_steps or get_scenario(cfg.scenario).holds(cfg.hold_steps)
    common = dict(learning_rate=cfg.learning_rate, n_steps=holds,
                  batch_size=cfg.batch_size, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
                  seed=cfg.seed, verbose=0, tensorboard_log=tensorboard, device="cpu",
                  policy_kwargs=dict(net_arch=dict(pi=list(cfg.net_arch), vf=list(cfg.net_arch)),
                                     activation_fn=torch.nn.Tanh))
    if _offset_head(cfg):
        common.update(use_sde=cfg.use_sde, sde_sample_freq=-1)
        common["policy_kwargs"]["log_std_init"] = cfg.log_std_init
    # device: SB3's "auto" would train on a GPU where there is one, with other numbers
    algo = algo_class(cfg)
    own = (dict(target_kl=cfg.target_kl, n_critic_updates=cfg.n_critic_updates)
           if cfg.algo == "trpo" else dict(ent_coef=cfg.ent_coef))
    model = algo("MlpPolicy", env, **own, **common)
    if cfg.init_spread_mps is not None and not _offset_head(cfg):
        _init_policy(model, cfg)
    return model


def _offset_head(cfg) -> bool:
    """A residual config with the one-number ``offset`` head (a Box action for SB3)."""
    return not isinstance(cfg, PCPConfig) and cfg.action_head == "offset"


def initial_logits(cfg) -> np.ndarray:
    """Logits of the initial policy: a discretised Gaussian (see ``init_spread_mps``)."""
    if isinstance(cfg, PCPConfig):
        scenario = get_scenario(cfg.scenario)
        values = np.linspace(0.0, scenario.max_advice_mps, cfg.advice_levels)
        centre = osl_speed(scenario, cfg.init_advice_mps)
    else:
        values = cfg.eps_mps * (np.arange(2 * cfg.n_actions + 1) - cfg.n_actions)
        centre = 0.0
    return -0.5 * ((values - centre) / cfg.init_spread_mps) ** 2


def _init_policy(model, cfg) -> None:
    import torch

    net = model.policy.action_net
    with torch.no_grad():
        net.weight.mul_(0.01)  # near state-independent at first; still learns
        net.bias.copy_(torch.as_tensor(initial_logits(cfg), dtype=net.bias.dtype))


def _rings(env) -> RingVecEnv:
    """The :class:`RingVecEnv` under the training wrappers (reward scaling)."""
    while hasattr(env, "venv"):
        env = env.venv
    return env


#: Beside ``checkpoint.zip``: the random states and the rings' episodes at that update.
_RESUME_STATE = "resume_state.pt"


def _restore(model, env, path: Path) -> None:
    """Continue a loaded checkpoint exactly as the run that wrote it would have: the random
    generators as they were, every ring back at the start of the episode it was on. Without
    the file (a run whose updates are not whole episodes) SB3 resets the env afresh."""
    import torch

    if not path.is_file():
        return
    state = torch.load(path, weights_only=False)
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    env = _rings(env)
    model._last_obs = env.restore_episodes(state["env"])
    model._last_episode_starts = np.ones(env.num_envs, dtype=bool)


def _start_from(model, checkpoint: Path) -> None:
    """Copy the policy (actor, critic, exploration std) of ``checkpoint`` into ``model``."""
    if not checkpoint.is_file():
        raise ValueError(f"start_from={str(checkpoint)!r} is not a file; allowed: the "
                         "checkpoint.zip of a run of the same variant")
    source = model.__class__.load(checkpoint, device="cpu")
    if (source.observation_space.shape != model.observation_space.shape
            or source.action_space != model.action_space):
        raise ValueError(f"start_from={str(checkpoint)!r} observes {source.observation_space} "
                         f"and acts in {source.action_space}; allowed: a run with "
                         f"{model.observation_space} and {model.action_space}")
    model.policy.load_state_dict(source.policy.state_dict())


class _ScaledReward:
    """Multiplies the env's rewards by ``scale`` for learning (episode infos unscaled)."""

    def __new__(cls, env: RingVecEnv, scale: float):
        from stable_baselines3.common.vec_env import VecEnvWrapper

        class Scaled(VecEnvWrapper):
            def reset(self):
                return self.venv.reset()

            def step_wait(self):
                obs, reward, done, infos = self.venv.step_wait()
                return obs, reward * scale, done, infos

        return Scaled(env)


def export_policy(model, path: Path, cfg, extra: dict | None = None) -> Path:
    """The greedy policy as ``policy.safetensors`` (:mod:`carp_bench.mlp`: a PCP's with
    its speed levels, ``output="argmax"``; a residual's ``output="logits"``, or
    ``"offset"`` for the offset head) and ``config.json`` in ``path``."""
    config = json.loads(config_to_json(cfg))
    config["kind"] = "pcp" if isinstance(cfg, PCPConfig) else "residual"
    config.update(extra or {})
    levels = None
    if config["kind"] == "pcp":
        levels = np.linspace(0.0, get_scenario(cfg.scenario).max_advice_mps, model.action_space.n)
    save_mlp(mlp_from_sb3(model, advice_levels_mps=levels, box_output="offset"),
             path / "policy.safetensors")
    config["check"] = reference_actions(model)
    (path / "config.json").write_text(json.dumps(config, indent=1))
    return path


def reference_actions(model, n: int = 16) -> dict:
    """Fixed observations and the SB3 model's own greedy actions on them, stored with the
    shipped weights so a test can check the numpy loader reproduces the trained policy."""
    dim = model.observation_space.shape[0]
    rng = np.random.default_rng(1234)
    obs = rng.uniform(0.0, 1.0, (n, dim)) * 0.4
    obs[:, 2] = rng.uniform(0.0, 0.05, n)  # gaps are small fractions of h_max
    if dim > 6:  # PeRP: DTI latents are unbounded
        obs[:, 4:] = rng.normal(0.0, 1.0, (n, dim - 4))
    obs = obs.astype(np.float32).round(6)
    actions, _ = model.predict(obs, deterministic=True)
    if isinstance(model.action_space, spaces.Box):  # the offset head: as action indices
        actions = offset_indices(np.asarray(actions)[:, 0], model.action_space.high[0])
    return {"observations": obs.tolist(), "actions": np.asarray(actions).tolist()}


def advisor_from_run(path: Path, cfg) -> PCPAdvisor | ResidualAdvisor:
    net = load_mlp(path / "policy.safetensors")
    if isinstance(cfg, PCPConfig):
        return PCPAdvisor(net, get_scenario(cfg.scenario), dataclasses.asdict(cfg))
    return ResidualAdvisor(net, _observer(cfg), cfg.n_actions, cfg.eps_mps,
                           dataclasses.asdict(cfg))


def validate(advisor, cfg, episodes: int | None = None) -> dict:
    """Score ``advisor`` on ``episodes`` (default ``cfg.eval_episodes``) validation episodes:
    the development protocol's stream ``"validation"`` of ``cfg.scenario``, traits
    stratified as on a board (:func:`~carp_bench.development.development_episodes`), so
    no board episode steers the choice of a run."""
    from carp_bench.development import development_episodes
    from carp_bench.evaluation import evaluate

    seeds, traits = development_episodes(cfg.scenario, episodes or cfg.eval_episodes,
                                         VALIDATION_STREAM)
    res = evaluate(advisor, cfg.scenario, cfg.hold_steps, seeds=seeds,
                   traits=traits, progress=False)
    s = res.summary
    out = {k: s[k] for k in ("cf", "mu", "sigma")}
    if get_scenario(cfg.scenario).num_advised > 1:  # a penetration task: its board's score
        from carp_bench.scoring.metrics import metric

        x = np.array([metric("system_cf").value(e) for e in res.episodes if e["status"] == "ok"])
        out["system_cf"] = {"mean": float(x.mean()), "std": float(x.std())}
    return out


def validation_score(validation: dict) -> float:
    """The number seeds are chosen by: the mean validation system score on a penetration
    task, else the mean validation CF."""
    return validation.get("system_cf", validation["cf"])["mean"]


def train_rl(cfg: PCPConfig | ResidualConfig, run_dir: Path, *, resume: bool = False,
             tensorboard: bool = False, progress: bool = True) -> dict:
    """Train one policy; returns ``{"path", "seconds", "validation", "history"}``."""
    run = run_path(run_dir, baseline_name(cfg), cfg.hold_steps, cfg.seed)
    run.mkdir(parents=True, exist_ok=True)
    (run / "train_config.json").write_text(config_to_json(cfg))
    env = _ScaledReward(make_env(cfg), cfg.reward_scale)
    tb = str(run / "tb") if tensorboard else None
    ckpt = run / "checkpoint.zip"
    if resume and ckpt.is_file():
        deterministic_torch()
        model = algo_class(cfg).load(ckpt, env=env, tensorboard_log=tb, device="cpu")
        _restore(model, env, run / _RESUME_STATE)
    else:
        model = _model(cfg, env, tb)
        if getattr(cfg, "start_from", None):
            _start_from(model, Path(cfg.start_from))
    quiet_logger(model, tb)
    done_steps = model.num_timesteps
    callback = _Progress(cfg.total_timesteps, run, cfg.checkpoint_every, cfg.reward_scale,
                         progress, exact=cfg.n_steps is None)
    callback.bar.update(done_steps)
    start = time.time()
    model.learn(total_timesteps=max(cfg.total_timesteps - done_steps, 0), callback=callback,
                reset_num_timesteps=not (resume and ckpt.is_file()))
    seconds = time.time() - start
    if resume and (run / "summary.json").is_file():  # a resumed run's time is the sum
        seconds += json.loads((run / "summary.json").read_text()).get("seconds", 0.0)
    callback.save()
    env.close()
    extra = {"train_seconds": round(seconds, 1), "timesteps": int(model.num_timesteps)}
    if not isinstance(cfg, PCPConfig):
        # Shipped residuals resolve their base PCP and DTI models to the shipped ones of
        # the same delta at load time; record what training used.
        extra.update(base_path=None, dti_paths={}, trained_base_path=cfg.base_path,
                     trained_dti_paths=cfg.dti_paths)
    export_policy(model, run, cfg, extra)
    advisor = advisor_from_run(run, cfg)
    val = validate(advisor, cfg) if cfg.eval_episodes else {}
    summary = {"path": str(run), "seconds": seconds, "validation": val,
               "history": callback.history, "timesteps": int(model.num_timesteps),
               "platform": training_platform()}
    (run / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def training_platform() -> dict:
    """What a run's weights depend on besides its config, recorded with it: the versions
    of torch, SB3, sb3-contrib and numpy, and the kernels torch picked for this CPU
    (``torch_cpu_capability``: ``AVX512``, ``AVX2`` or ``DEFAULT``). Two runs of one config
    whose platforms differ need not have the same weights (docs: Reproduction)."""
    import platform

    import sb3_contrib
    import stable_baselines3
    import torch

    return {"torch": torch.__version__, "stable_baselines3": stable_baselines3.__version__,
            "sb3_contrib": sb3_contrib.__version__, "numpy": np.__version__,
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "machine": platform.machine()}


def weight_differences(run_a: Path, run_b: Path) -> dict[str, float]:
    """Every tensor of two runs' folders that is not the same to the bit, with its largest
    absolute difference (``inf`` where the shapes differ or one run lacks it); empty for
    identical runs. Compared: the exported ``policy.safetensors`` and, where there is one,
    ``checkpoint.zip``'s policy and optimiser states (SB3's ``policy`` and
    ``policy.optimizer``, Adam's moments included), so two runs that agree here continue
    alike too. A DTI model's folder has ``policy.safetensors`` only."""
    import torch
    from stable_baselines3.common.save_util import load_from_zip_file

    from carp_bench.baselines import load_safetensors

    def tensors(run: Path) -> dict[str, np.ndarray]:
        out = {f"policy.safetensors/{k}": v
               for k, v in load_safetensors(Path(run) / "policy.safetensors")[0].items()}
        if (Path(run) / "checkpoint.zip").is_file():
            _, params, _ = load_from_zip_file(Path(run) / "checkpoint.zip", device="cpu")

            def walk(prefix: str, obj) -> None:
                if isinstance(obj, dict):
                    for k, v in obj.items():
                        walk(f"{prefix}/{k}", v)
                elif isinstance(obj, (list, tuple)):
                    for i, v in enumerate(obj):
                        walk(f"{prefix}/{i}", v)
                elif isinstance(obj, (torch.Tensor, int, float)):
                    out[prefix] = np.asarray(obj.detach() if isinstance(obj, torch.Tensor) else obj)

            for name, state in params.items():
                walk(f"checkpoint.zip/{name}", state)
        return out

    a, b = tensors(run_a), tensors(run_b)
    diffs = {}
    for name in sorted(set(a) | set(b)):
        if name not in a or name not in b or a[name].shape != b[name].shape:
            diffs[name] = float("inf")
        elif not np.array_equal(a[name], b[name]):
            diffs[name] = float(np.max(np.abs(a[name].astype(np.float64)
                                              - b[name].astype(np.float64))))
    return diffs


def select_best(runs: list[dict]) -> dict:
    """The run with the highest validation mean CF (the paper keeps the best of 5 seeds):
    each run's ``validation``, scored by :func:`validate` on the development protocol's
    stream ``"validation"``, never on a board."""
    return max(runs, key=lambda r: validation_score(r["validation"]))


def export_self_contained(run: Path, dest: Path, base_dir: Path | None = None,
                          dti_dirs: dict[str, str] | None = None) -> Path:
    """Copy a run's policy to ``dest`` with the base PCP (a residual's; ``base_dir``, default
    the shipped one of its δ) and DTI models (``dti_dirs`` by trait) inside it, named
    relative to it in ``config.json``: a complete, hashable folder that ``carp-bench
    evaluate DEST`` scores and a leaderboard submission of kind ``trained`` takes."""
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    for f in ("policy.safetensors", "config.json", "summary.json"):
        if (Path(run) / f).is_file():
            shutil.copy2(Path(run) / f, dest / f)
    config = json.loads((dest / "config.json").read_text())
    if config.get("kind") != "pcp":
        base = (Path(base_dir) if base_dir else baseline_dir(
            RESIDUAL_BASE, int(config["hold_steps"]),
            weights_scenario(str(config.get("scenario", SHIPPED_SCENARIO)))))
        _copy_dir(base, dest / "base")
        config["base_path"] = "base"
        config["dti_paths"] = {}
        for t, folder in (dti_dirs or {}).items():
            _copy_dir(Path(folder), dest / f"dti-{t}")
            config["dti_paths"][t] = f"dti-{t}"
    (dest / "config.json").write_text(json.dumps(config, indent=1))
    return dest


def _copy_dir(src: Path, dest: Path) -> None:
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(src, dest, ignore=shutil.ignore_patterns("latents.safetensors"))


def ship(run: Path, name: str, hold_steps: int, dest_root: Path | None = None) -> Path:
    """Copy a run's ``policy.safetensors`` and ``config.json`` to the shipped baselines."""
    dest = Path(dest_root) / name / f"d{hold_steps}" if dest_root else baseline_dir(name, hold_steps)
    dest.mkdir(parents=True, exist_ok=True)
    for f in ("policy.safetensors", "config.json", "summary.json"):
        if (Path(run) / f).is_file():
            shutil.copy2(Path(run) / f, dest / f)
    return dest
