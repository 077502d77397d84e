"""Typed training configs, one dataclass per trainer, a docstring per field.

Defaults follow SPEC section 6 and the paper's appendix A (TRPO, MLP 2x64, lr 1e-4,
gamma 0.99; DTI: LSTM 1 layer hidden 32, latent 2, beta_recon 1, beta_KL 1e-6, lr 1e-3,
batch 16). Every departure is marked ``CHANGED`` in its field's docstring with the reason;
the main one is the budget: the paper trained on a cluster, we train each policy in a few
minutes on 2 shared CPU cores, with 64 rings stepped as one batch.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from carp_bench.scenarios import DEFAULT_SCENARIO
from carp_bench.validation import nonnegative_int, positive_int
from carp_bench.world import DEFAULT_BACKEND

__all__ = ["PCP_OSL_SPREAD_MPS", "RESIDUAL_RECIPES", "RLConfig", "PCPConfig", "ResidualConfig", "DTIConfig", "config_from_dict",
           "DEFAULT_RUN_DIR"]

#: ``pcp-osl``'s initial spread [m/s] around the OSL speed (``RLConfig.init_spread_mps``).
PCP_OSL_SPREAD_MPS = 2.0

#: Where runs (checkpoints, logs) go by default: gitignored.
DEFAULT_RUN_DIR = Path("runs")


@dataclass
class RLConfig:
    """Shared fields of the SB3 trainers."""

    hold_steps: int = 50
    """Hold length delta [simulation steps of 0.1 s]; the paper's: 50, 70, 100."""
    seed: int = 0
    """Run seed: network init, SB3 sampling, and the episode seeds of the training rings
    (the development protocol's stream ``"training"``, never a board's)."""
    scenario: str = DEFAULT_SCENARIO
    """Registered scenario id."""
    algo: str = "trpo"
    """``trpo`` (sb3-contrib; the paper's) or ``ppo`` (stable-baselines3)."""
    backend: str = DEFAULT_BACKEND
    """World backend of the training rings: ``numba`` (the default: each hold in one
    compiled call) or ``numpy`` (the reference; the same trajectories, rewards equal to
    ~1e-15: the float32 rewards SB3 sees usually absorb that, and the tiny runs checked
    gave the same weights, but nothing guarantees it). Validation always runs on numpy."""
    num_envs: int = 64
    """Rings stepped as one batch by :class:`~carp_bench.training.vec_env.RingVecEnv`
    (one numpy call steps them all). CHANGED from the paper's (unstated, one SUMO process
    per env) for speed: 64 rings cost about as much as 2 single rings."""
    total_timesteps: int = 200_000
    """Advisor decisions (holds) to train on, summed over rings. CHANGED: the paper's
    "1000 steps" of an unstated unit; sized here to a few minutes on 2 cores."""
    learning_rate: float = 1e-3
    """Adam learning rate. With TRPO it drives only the value function (the policy step is
    set by ``target_kl``). CHANGED from the paper's 1e-4: at our budget (tens of updates)
    a 1e-4 critic cannot fit returns of O(100) and the advantages stay noise."""
    gamma: float = 0.99
    """Discount per hold (the paper's)."""
    gae_lambda: float = 1.0
    """GAE lambda. CHANGED from SB3's 0.95 (the paper does not say) to 1 (Monte-Carlo
    advantages): the critic sees only the ego's PC state, not the wave, so bootstrapped
    advantages favour myopic high advice; with 0.95, TRPO *lowered* the PCP's return from
    its OSL start (401 -> 378 in 40 updates at delta=50), with 1 it rose (401 -> 405)."""
    n_steps: int | None = None
    """Holds per ring per update; ``None`` = one whole episode (``Scenario.holds``), so
    every update sees complete episodes of all rings."""
    batch_size: int = 256
    """Minibatch of the value-function (TRPO) or PPO updates."""
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden layers of policy and value MLPs (tanh), the paper's 2x64."""
    target_kl: float = 0.01
    """TRPO's trust-region size (SB3-contrib default)."""
    n_critic_updates: int = 10
    """TRPO value-function epochs per update (SB3-contrib default)."""
    ent_coef: float = 0.0
    """PPO entropy bonus (SB3 default; unused by TRPO)."""
    reward_scale: float = 0.1
    """Rewards are multiplied by this for learning only (logged returns are unscaled).
    Added: keeps value targets O(10) so the critic's lr need not be tuned per reward."""
    checkpoint_every: int = 10
    """Save a resumable SB3 checkpoint every this many updates (and at the end)."""
    init_spread_mps: float | None = None
    """``None`` = SB3's default init (near-uniform over the actions): the paper's recipe.
    A number: the initial policy is a discretised Gaussian of this std [m/s] over the
    advice, centred on ``PCPConfig.init_advice_mps`` (``pcp-osl``) or on offset 0
    (residuals with the ``logits`` head). Why ``pcp-osl`` needs it: from the near-uniform
    start TRPO's PCP stays at a constant high advice (17-33 m/s, the ego follows its
    leader as IDM does; README), because R_PC = v_ego rewards speed within a hold while
    the benefit of damping waves is delayed and collective."""
    eval_episodes: int = 20
    """Validation episodes scored after training (the development protocol's stream
    ``"validation"``, traits stratified), used to pick the best seed."""

    def __post_init__(self) -> None:
        for name in ("hold_steps", "num_envs", "total_timesteps", "batch_size",
                     "checkpoint_every"):
            setattr(self, name, positive_int(getattr(self, name), name))
        self.eval_episodes = nonnegative_int(self.eval_episodes, "eval_episodes",
                                             note=" (0: no validation)")


@dataclass
class PCPConfig(RLConfig):
    """The piecewise-constant policy: ``Discrete(36)`` speeds, ``R_PC = v_ego``."""

    advice_levels: int = 36
    """Speeds {0, 1, ..., 35} m/s (SPEC section 3)."""
    init_advice_mps: float | None = None
    """Centre of the initial policy [m/s] when ``init_spread_mps`` is set; ``None`` = the
    scenario's OSL speed (``pcp-osl``: the PCP starts as OSL and learns state-dependent
    deviations from it)."""
    driver: str = "ideal"
    """``ideal``: the ego follows the advice at once, with no offset and no noise (a PCP
    as in Sridhar et al. 2021, for an automated follower); ``simulated``: the simulated
    driver with sampled traits. The paper trains its residuals, not its PCPs, "with
    robust driver modelling", so the PCP default is the ideal driver."""


#: The learner of each residual variant (fields of :class:`ResidualConfig` left ``None``;
#: a ``{delta: value}`` entry is by hold length, the nearest listed one for another delta).
#: All three climb R_RP with the offset head and PPO + gSDE. RP cannot tell a driver of
#: offset -7.5 from one of +7.5, so its best is one hedge for all: with wider exploration
#: (``log_std_init`` -0.5) it finds a high residual that serves every offset (delta=50: CF
#: 5.71, above idm at every offset), where TRPO's logits head stopped at a +5 m/s hedge that
#: stalls drivers of offset -7.5 (CF 4.31 there against idm's 5.39) and the offset head with
#: -1 at a low residual (4.95).
RESIDUAL_RECIPES = {
    "rp": dict(action_head="offset", algo="ppo", learning_rate=3e-4, gae_lambda=0.95,
               log_std_init=-0.5),
    "ta-rp": dict(action_head="offset", algo="ppo", learning_rate=3e-4, gae_lambda=0.95,
                  log_std_init=-1.0),
    # PeRP explores less, by hold length (runs over the same base and DTI models, mean CF
    # on 70 fresh episodes against adaptive-offset's; validation CF in brackets):
    # log std -1.5 / -1 at delta=70: 6.44 / 6.33 (adaptive 6.33); at delta=100: validation
    # 6.41 / 6.52, fresh - / 6.50 (adaptive 6.40); delta=50 at -1.5: 6.81 (6.34).
    "perp": dict(action_head="offset", algo="ppo", learning_rate=3e-4, gae_lambda=0.95,
                 log_std_init={50: -1.5, 70: -1.5, 100: -1.0}),
}


def _at_hold(value, hold_steps: int):
    """A recipe value; one given by hold length (``{delta: value}``) is that of the listed
    hold length nearest ``hold_steps`` (the shorter on a tie)."""
    if not isinstance(value, dict):
        return value
    return value[min(value, key=lambda d: (abs(d - hold_steps), d))]


@dataclass
class ResidualConfig(RLConfig):
    """RP / TA-RP / PeRP over a frozen base PCP, ``R_RP``, the simulated driver."""

    variant: str = "rp"
    """``rp``, ``ta-rp`` (observes the normalised true traits) or ``perp`` (observes the
    two DTI latents)."""
    reward: str = "rp"
    """``rp`` (``R_RP``, the paper's) or ``system`` (the hold's system score, shared by the
    advised vehicles of a ring: the board score of the penetration tasks)."""
    n_actions: int = 10
    """Offsets {-n, ..., n} x eps (SPEC section 3: n = 10)."""
    eps_mps: float = 1.0
    """Offset step epsilon [m/s] (the paper's 1)."""
    base_path: str | None = None
    """Folder with the base PCP (``policy.safetensors``); ``None`` = the shipped
    ``pcp-osl`` of this hold length (``baselines.RESIDUAL_BASE``) trained on ``scenario``,
    or on ``carp/Ring-v0`` where none ships (``baselines.weights_scenario``); the DTI
    models of ``dti_paths`` left out come from the same place."""
    train_num_advised: int | None = None
    """Advised vehicles per training ring; ``None`` = the scenario's ``num_advised`` (its
    board's). For the penetration tasks: every advisor of a ring shares the ring's system
    reward, so with fewer of them each one's own effect on it is larger and less hidden by
    the others' exploration (on ``carp/RingTwoLane-v1``, on the development protocol's
    validation episodes, TA-RP trained at 6 of its 18 learnt the drivers' offsets where at
    18 it stayed below ``best-constant``). Validation always runs the scenario's own
    penetration."""
    dti_paths: dict[str, str] = field(default_factory=dict)
    """PeRP: folders of the DTI encoders by trait (``reaction``, ``offset``); missing ones
    = the shipped DTI models of this hold length."""
    dti_window: int = 8
    """Hold-boundary observations each DTI encoder reads (see DTIConfig.window)."""
    algo: str | None = None
    """``None`` = the variant's recipe (:data:`RESIDUAL_RECIPES`)."""
    learning_rate: float | None = None
    """``None`` = the variant's recipe."""
    gae_lambda: float | None = None
    """``None`` = the variant's recipe."""
    action_head: str | None = None
    """``offset``: the policy outputs one number, the residual in units of ``eps_mps``,
    rounded to the nearest integer in ``[-n, n]``: the same action set as SPEC section 3's
    ``Discrete(2 n + 1)``, with a Gaussian over it for learning. ``logits``: the
    ``Discrete(2 n + 1)`` head (the paper's). ``None`` = the variant's recipe.

    ADDED because of what R_RP looks like: for a driver of offset m the return is a narrow
    peak at constant advice ``v* - m`` (-251 at delta=50), flat above it (about -278, the
    ego rides the wave) and falling below it (-338 two m/s lower). A policy that explores
    afresh at every hold changes its advice, pays the advice-change penalty and breaks the
    smooth flow the peak needs, so it never sees the peak: TRPO with the logits head left
    TA-RP at +5..+8 m/s residuals for every offset (CF 5.70-5.82, 0.8 below
    ``oracle-offset``). The offset head with ``use_sde`` explores with noise drawn once
    per rollout (one episode per ring), so each ring tries one consistent policy."""
    use_sde: bool = True
    """Generalised state-dependent exploration (Raffin et al. 2022; SB3's ``use_sde``), its
    noise sampled once per rollout (``sde_sample_freq=-1``). ``offset`` head only."""
    log_std_init: float | None = None
    """Initial log std of the gSDE exploration (``offset`` head); ``None`` = the variant's
    recipe."""
    start_from: str | None = None
    """An SB3 checkpoint (``checkpoint.zip`` of a run of the same variant, at another hold
    length) whose policy this run starts from: actor, critic and exploration std; the
    optimiser starts afresh. ``None`` = a fresh policy. ADDED, for a curriculum over hold
    lengths: the observation and the action do not depend on delta, and TA-RP's delta = 50
    policy (60 decisions an episode) is a better start at delta = 100 than a fresh policy
    (see ``ScratchBudget.curriculum``)."""
    init_spread_mps: float | None = None
    """Unused by the ``offset`` head (it starts at a residual near 0, the base's advice).
    With the ``logits`` head: ``None`` = SB3's near-uniform init; a number = the
    discretised-Gaussian start of ``RLConfig.init_spread_mps`` centred on 0."""

    def __post_init__(self) -> None:
        super().__post_init__()
        recipe = RESIDUAL_RECIPES.get(self.variant)
        if recipe is None:
            raise ValueError(f"variant={self.variant!r} is invalid; allowed: "
                             f"{list(RESIDUAL_RECIPES)}")
        for name, value in recipe.items():
            if getattr(self, name) is None:
                setattr(self, name, _at_hold(value, self.hold_steps))
        if self.action_head not in ("logits", "offset"):
            raise ValueError(f"action_head={self.action_head!r} is invalid; allowed: "
                             "['logits', 'offset']")
        if self.train_num_advised is not None:  # (positive_int: no bool, numpy ints as int)
            try:
                self.train_num_advised = positive_int(self.train_num_advised,
                                                      "train_num_advised")
            except ValueError:
                raise ValueError(f"train_num_advised={self.train_num_advised!r} is invalid; "
                                 "allowed: None or an int >= 1") from None
        if self.reward not in ("rp", "system"):
            raise ValueError(f"reward={self.reward!r} is invalid; allowed: ['rp', 'system']")
        v = self.log_std_init
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                              or not math.isfinite(v)):
            raise ValueError(f"log_std_init={v!r} is invalid; allowed: None (the variant's "
                             "recipe) or a finite number (the log of a std in m/s)")


@dataclass
class DTIConfig:
    """Driver Trait Inference: an LSTM VAE over windows of hold-boundary features."""

    trait: str = "reaction"
    """Which trait varies across the dataset: ``reaction`` (5 values; offset fixed at 0
    m/s) or ``offset`` (7 values; reaction time fixed at 4 s, the middle). One model per
    trait, as in the paper; fixing the other trait makes the two models differ."""
    hold_steps: int = 50
    """Hold length of the PCP advice in the dataset."""
    seed: int = 0
    """Dataset episodes (the development protocol's stream ``"dti"``, this run's),
    split and network init."""
    scenario: str = DEFAULT_SCENARIO
    """Registered scenario id."""
    base_path: str | None = None
    """Folder of the PCP giving the advice; ``None`` = the shipped ``pcp-osl`` of this
    delta trained on ``scenario`` (or on ``carp/Ring-v0`` where none ships): the residuals'
    base, so PeRP's encoders see the advice they will see."""
    advice_residual_mps: float = 8.0
    """Each dataset episode's advice is the base PCP's plus a constant residual drawn
    uniformly from the integers in ``[-R, R]`` m/s (seeded per episode). ADDED; 0 is the
    paper's dataset (the base PCP's advice alone). Under one advice for every episode the
    ego's speed alone tells the offset, so the encoder learns ``v_ego - 7.5`` rather than
    ``v_ego - advice``; under PeRP's own, varying advice that latent is then wrong (a
    linear read-out of it, advised as ``v* - m_hat``, scored CF 2.2 at delta = 100).
    R = 8 covers the residuals ``v* - m - a_PC`` that the oracle would give."""
    episodes_per_value: int = 40
    """Episodes per trait value (equal counts). CHANGED from the paper's 100 000
    trajectories in all: each episode yields one window per hold, about 50 at delta=50,
    so ~10 000 windows, which trains here in about a minute."""
    window: int = 8
    """Hold-boundary features per sequence (T). The paper's T is unstated; 8 holds are
    40-80 s of driving, several advice changes for the reaction time to show."""
    hidden: int = 32
    """LSTM hidden and cell size, encoder and decoder (the paper's 32)."""
    latent: int = 2
    """Latent size (the paper's 2)."""
    beta_recon: float = 1.0
    """Weight of the reconstruction (MSE) term (the paper's 1)."""
    beta_kl: float = 1e-6
    """Weight of the KL term (the paper's 1e-6)."""
    beta_trait: float = 1.0
    """Weight of a supervised term, the mean squared error between the latent mean's first
    coordinate and the standardised true trait of the window's episode (a semi-supervised
    VAE; the second coordinate stays free). ADDED; 0 is the paper's unsupervised DTI. With
    0 the offset latent classified the offset at 0.35-0.63 (chance 0.14) while the
    ``adaptive-offset`` rule's running estimate is near exact after a few holds, and PeRP
    lost to that rule at every delta."""
    learning_rate: float = 1e-3
    """Adam learning rate (the paper's 1e-3)."""
    batch_size: int = 16
    """Minibatch (the paper's 16)."""
    epochs: int = 15
    """Passes over the training split. CHANGED from the paper's 100 for the budget; the
    loss has flattened by then on our data."""
    test_fraction: float = 0.2
    """Held-out share of *episodes* (the paper's 80-20 split; by episode so no window of
    a test episode is seen in training)."""

    def __post_init__(self) -> None:
        for name in ("hold_steps", "epochs", "episodes_per_value"):
            setattr(self, name, positive_int(getattr(self, name), name))
        r = self.advice_residual_mps
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.0 <= r <= 35.0:
            raise ValueError(f"advice_residual_mps={r!r} is invalid; allowed: a number of m/s "
                             "in [0, 35] (0 is the paper's data)")


def config_from_dict(cls, data: dict):
    """``cls(**data)`` keeping only known fields (tuples restored from JSON lists)."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in data.items():
        if k in names:
            kwargs[k] = tuple(v) if k == "net_arch" else v
    return cls(**kwargs)


def config_to_json(cfg) -> str:
    return json.dumps({"kind": type(cfg).__name__, **dataclasses.asdict(cfg)}, indent=1)
