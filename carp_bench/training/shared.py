"""One advisor shared by every advised vehicle, trained at a penetration rate.

``carp-bench train-shared --penetration 0.1 --hold-steps 50`` trains a single policy with
TRPO (sb3-contrib; PPO with ``algo="ppo"``) on the SuperSuit pipeline (:mod:`carp_bench.envs.supersuit_compat`): the
advisors-only env at the given penetration (4 of 40 vehicles at 10 %), every advised
vehicle of ``n_copies`` rings one entry of the vector env, the same parameters for all.
The policy observes the PC state and its own advice in force (``a / 35``, 0 before the
first hold; without it ``R_RP``'s advice-change penalty is not predictable from the
observation), acts in ``Discrete(36)`` speeds, and is trained on ``R_PC`` (its own
vehicle's speed, as the paper's PCP; ``reward="rp"`` is available), with simulated
drivers of sampled traits.

The trained policy is shipped as ``carp_bench/_baselines/shared-p10/d50/`` (safetensors
+ config, the same format as the other learned baselines) and scored as the policy
``shared`` (:class:`carp_bench.baselines.SharedAdvisor`): in the penetration sweep it
advises every advised vehicle, whatever the rate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from carp_bench.scenarios import DEFAULT_SCENARIO

__all__ = ["SharedAdvisorConfig", "train_shared_advisor"]


@dataclass
class SharedAdvisorConfig:
    """Training configuration of the shared advisor (SB3 defaults unless noted)."""

    #: Fraction of vehicles advised during training (10 %: 4 of 40).
    penetration: float = 0.1
    #: Hold length delta [simulation steps].
    hold_steps: int = 50
    #: Reward: "pc" (own ego speed, as the PCP) or "rp". With "rp" and these budgets the
    #: return fell during training (the advice-change penalty dominates a young policy),
    #: with "pc" it rises within seven updates (tested).
    reward: str = "pc"
    #: Rings simulated side by side (vector-env entries = n_copies x advised vehicles).
    n_copies: int = 8
    #: Total samples (one sample = one advisor's hold).
    total_timesteps: int = 96_000
    #: Seed of the policy initialisation and of the episodes (the development protocol's
    #: stream ``"training"``).
    seed: int = 0
    #: Algorithm: "trpo" (sb3-contrib, as the paper's PCP) or "ppo".
    algo: str = "trpo"
    #: Learning rate (TRPO: of the value function; PPO: of both).
    learning_rate: float = 1e-3
    #: TRPO's trust region (KL divergence per update).
    target_kl: float = 0.05
    #: Holds collected per vector-env entry per update (the episode has 60 at delta=50).
    n_steps: int = 120
    #: Minibatch size of the value (and PPO policy) updates.
    batch_size: int = 480
    #: PPO epochs per update (PPO only).
    n_epochs: int = 10
    #: Discount factor per hold.
    gamma: float = 0.99
    #: GAE lambda. 1 = Monte-Carlo advantages: with SB3's 0.95 the bootstrapped advantages
    #: of a young value function made training *lower* the return here (as for the PCP).
    gae_lambda: float = 1.0
    #: Hidden layers of the policy and value MLPs (the paper's 2 x 64).
    net_arch: tuple[int, ...] = (64, 64)
    #: Rewards are multiplied by this before learning (keeps value targets near 1).
    reward_scale: float = 0.1
    scenario: str = DEFAULT_SCENARIO
    #: Whether the advisor also observes its driver's true traits (normalised, as TA-RP
    #: does): a privileged advisor, marked so on a board.
    observe_traits: bool = False
    extra: dict = field(default_factory=dict)


def _make_env(cfg: SharedAdvisorConfig, seed: int):
    """The training env: copy ``i`` draws its episodes from the development protocol's
    stream ``"training"`` of ``cfg.scenario``, run seed ``seed``
    (:func:`~carp_bench.development.training_seeder` ``(scenario, seed, i)``)."""
    from carp_bench.development import training_seeder
    from carp_bench.envs.supersuit_compat import shared_advisor_vec_env

    def seeders(run_seed: int) -> list:
        return [training_seeder(cfg.scenario, run_seed, i) for i in range(cfg.n_copies)]

    return shared_advisor_vec_env(num_copies=cfg.n_copies, seed=seed, seeders=seeders,
                                  scenario=cfg.scenario,
                                  penetration=cfg.penetration, hold_steps=cfg.hold_steps,
                                  reward=cfg.reward, observe_previous_advice=True,
                                  observe_traits=cfg.observe_traits)


def train_shared_advisor(cfg: SharedAdvisorConfig, out_dir: str | Path | None = None,
                         progress: bool = True):
    """Train; returns ``(model, history)`` where ``history`` is the mean (unscaled) reward
    of each rollout. With ``out_dir``, exports the greedy policy there."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from carp_bench.training.rl import _ScaledReward, deterministic_torch, quiet_logger

    deterministic_torch()
    scale = cfg.reward_scale
    env = _ScaledReward(_make_env(cfg, cfg.seed), scale)
    history: list[float] = []

    class Rollouts(BaseCallback):
        def __init__(self):
            super().__init__()
            from tqdm.auto import tqdm

            self.bar = tqdm(total=cfg.total_timesteps, desc="shared advisor", unit="sample",
                            disable=not progress)

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            return True

        def _on_rollout_end(self) -> None:
            history.append(float(np.mean(self.model.rollout_buffer.rewards)) / scale)
            self.bar.set_postfix(reward=f"{history[-1]:.2f}")

        def _on_training_end(self) -> None:
            self.bar.close()

    common = dict(learning_rate=cfg.learning_rate, n_steps=cfg.n_steps,
                  batch_size=cfg.batch_size, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
                  seed=cfg.seed, verbose=0,
                  policy_kwargs={"net_arch": list(cfg.net_arch)}, device="cpu")
    if cfg.algo == "trpo":
        from sb3_contrib import TRPO

        model = TRPO("MlpPolicy", env, target_kl=cfg.target_kl, **common)
    elif cfg.algo == "ppo":
        model = PPO("MlpPolicy", env, n_epochs=cfg.n_epochs, **common)
    else:
        raise ValueError(f"algo={cfg.algo!r} is invalid; allowed: ['trpo', 'ppo']")
    quiet_logger(model)
    start = time.perf_counter()
    model.learn(total_timesteps=cfg.total_timesteps, callback=Rollouts())
    elapsed = time.perf_counter() - start
    if out_dir is not None:
        from carp_bench.training.rl import export_policy

        export_policy(model, Path(out_dir), cfg,
                      {"kind": "pcp", "advisor": "shared", "algo": cfg.algo, "train_seconds": round(elapsed, 1),
                       "rollout_rewards": [round(r, 4) for r in history],
                       "command": f"carp-bench train-shared --penetration {cfg.penetration} "
                                  f"--hold-steps {cfg.hold_steps} --seed {cfg.seed} "
                                  f"--timesteps {cfg.total_timesteps} --scenario {cfg.scenario} "
                                  f"--reward {cfg.reward}"
                                  + (" --observe-traits" if cfg.observe_traits else "")})
    env.close()
    return model, history
