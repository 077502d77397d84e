"""The paper's learned baselines (PCP, RP, TA-RP, PeRP) and model-based advisors.

:func:`load_builtin_policies` registers these policies (and ``osl``, ``idm`` from
:mod:`carp_bench.policies`) with :func:`carp_bench.policies.make_policy`; the CLI and every
worker process call it, and so should a script that makes built-in policies by name:

* ``pcp``: the piecewise-constant policy (SPEC section 6), one speed in {0..35} m/s per hold;
* ``rp``: residual over the frozen PCP of the same hold length;
* ``ta-rp``: RP that also observes the driver's true (normalised) traits;
* ``perp``: RP that also observes the latents of two Driver Trait Inference encoders;
* ``followerstopper`` and ``pi-saturation``: the wave-dampening controllers of Stern et
  al. (2018), used as speed advice held for the hold;
* ``shared``: one advisor shared by every advised vehicle, trained at 10 % penetration
  (:mod:`carp_bench.training.shared`);
* ``oracle-offset`` and ``adaptive-offset``: the reference advisors of SPEC section 10
  (constant advice ``v* - m`` from the true offset; the same from an estimate of it).

The learned ones are shipped inside the package, per scenario they were trained on
(:data:`SHIPPED_SCENARIOS`): ``carp_bench/_baselines/<name>/d<hold_steps>/`` for
``carp/Ring-v0`` and ``carp_bench/_baselines/<Name-vN>/<name>/d<hold_steps>/`` for another
(``Ring-v1/``), each ``policy.safetensors`` + ``config.json``, so a pip-installed user can
score them by name. On a scenario with its own shipped weights a name means those; on
another, ``weights_of=`` names the scenario whose weights to score there (a transfer). Inference is plain numpy: no torch needed to evaluate. The policies'
weights are safetensors files (no pickles) in the one MLP format of :mod:`carp_bench.mlp`,
the leaderboard's safetensors kind: a PCP's has ``output="argmax"`` over its speed levels
(it is a valid leaderboard submission by itself), a residual's ``output="logits"`` over
its offsets. The DTI encoders are LSTMs (:class:`LSTMEncoder`).

The residual arithmetic (SPEC section 3): action ``j`` of ``Discrete(2 n + 1)`` is the
offset ``(j - n) * eps`` m/s (``n = 10``, ``eps = 1``), and the advice is
``clip(a_PC + offset, 0, A_max)``.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Sequence

import numpy as np

from carp_bench.mlp import MLP, load_mlp, load_safetensors, save_mlp, save_safetensors
from carp_bench.policies import Advisor, osl_speed, register_policy, register_reference_policies
from carp_bench.scenarios import Scenario, get_scenario

__all__ = [
    "LSTMEncoder", "HoldHistory", "ResidualObserver", "PCPAdvisor",
    "ResidualAdvisor", "FollowerStopper", "PISaturation", "residual_offsets",
    "residual_advice", "load_safetensors", "save_safetensors", "baseline_dir", "shipped_holds",
    "load_baseline", "RESIDUAL_VARIANTS", "LEARNED_BASELINES", "SHIPPED_SCENARIO",
    "SHIPPED_SCENARIOS", "shipped_root", "weights_scenario",
    "DTI_TRAITS", "SharedAdvisor", "SHARED_ADVISOR_NAME", "load_builtin_policies", "pcp_speeds",
    "OracleOffset", "AdaptiveOffset", "load_trained", "offset_indices", "residual_indices",
    "PCP_NAMES", "RESIDUAL_BASE", "constant_pcp", "write_constant_base", "load_residual_base",
]

#: The learned baselines shipped with the package, and the scenario they were trained on.
LEARNED_BASELINES = ("pcp", "pcp-osl", "rp", "ta-rp", "perp")
#: The piecewise-constant policies: ``pcp`` by the paper's recipe (TRPO from SB3's
#: near-uniform init), ``pcp-osl`` started at the OSL speed; both kind ``pcp``.
PCP_NAMES = ("pcp", "pcp-osl")
#: The PCP the residuals (and the DTI data) are built on. Not ``pcp``: the paper's recipe
#: gives a constant advice of 17-33 m/s, and a residual of at most 10 m/s below it cannot
#: reach the advice the drivers need (README, "Why the residuals sit on pcp-osl").
RESIDUAL_BASE = "pcp-osl"
#: The scenario the first shipped weights were trained on (the paper's ring).
SHIPPED_SCENARIO = "carp/Ring-v0"
#: Every scenario with shipped weights (each under its own folder, :func:`baseline_dir`).
SHIPPED_SCENARIOS = ("carp/Ring-v0", "carp/Ring-v1")
RESIDUAL_VARIANTS = ("rp", "ta-rp", "perp")
#: The two DTI models PeRP observes, in the order their latents are appended.
DTI_TRAITS = ("reaction", "offset")

# ---------------------------------------------------------------------------- safetensors
# ---------------------------------------------------------------------------- networks
def pcp_speeds(net: MLP, scenario: Scenario) -> np.ndarray:
    """The speed [m/s] of each action of a PCP net: its ``advice_levels_mps`` (``output=
    "argmax"``), or for a net of logits (a legacy file) ``linspace(0, A_max, n)``."""
    if net.output == "argmax":
        return np.asarray(net.advice_levels_mps, dtype=np.float64)
    return np.linspace(0.0, get_scenario(scenario).max_advice_mps, net.n_out)


def constant_pcp(speed_mps: float, scenario: Scenario) -> MLP:
    """A PCP net that advises ``speed_mps`` at every state: one ``argmax`` level, zero
    weights. A residual's base where the road's reference speed ``v*`` is a better start
    than a PCP trained on another road (the version-1 roads' residuals: their offsets
    then correct each driver's offset around the road's ``v*``)."""
    sc = get_scenario(scenario)
    speed = float(speed_mps)
    if not 0.0 <= speed <= sc.max_advice_mps:
        raise ValueError(f"speed_mps={speed_mps!r} is invalid; allowed: a speed in "
                         f"[0, {sc.max_advice_mps}] m/s ({sc.id}'s max_advice_mps)")
    return MLP(weights=(np.zeros((1, 3)),), biases=(np.zeros(1),), activation="tanh",
               output="argmax", advice_levels_mps=np.array([speed]))


def write_constant_base(speed_mps: float, scenario: Scenario, root: str | Path) -> Path:
    """Write :func:`constant_pcp` as a PCP folder ``root/constant-<speed>``
    (``policy.safetensors`` and ``config.json``, of kind ``pcp``: what a residual's
    ``base_path`` names, and a policy folder that ``carp-bench evaluate`` scores as
    constant advice); returns the folder."""
    net = constant_pcp(speed_mps, scenario)
    dest = Path(root) / f"constant-{float(speed_mps):g}"
    dest.mkdir(parents=True, exist_ok=True)
    save_mlp(net, dest / "policy.safetensors")
    config = {"kind": "pcp", "constant_advice_mps": float(speed_mps),
              "scenario": get_scenario(scenario).id, "advice_levels": 1}
    (dest / "config.json").write_text(json.dumps(config, indent=1))
    return dest


class LSTMEncoder:
    """The DTI encoder in numpy: one-layer LSTM, then a linear map of the last hidden state
    to the latent mean (torch's gate order i, f, g, o). Inputs are standardised with the
    dataset statistics stored with the weights."""

    def __init__(self, tensors: dict[str, np.ndarray]) -> None:
        t = {k: v.astype(np.float64) for k, v in tensors.items()}
        self.w_ih, self.w_hh = t["enc.lstm.weight_ih_l0"], t["enc.lstm.weight_hh_l0"]
        self.b = t["enc.lstm.bias_ih_l0"] + t["enc.lstm.bias_hh_l0"]
        self.w_mu, self.b_mu = t["enc.mu.weight"], t["enc.mu.bias"]
        self.mean, self.std = t["feature_mean"], t["feature_std"]
        self.hidden = self.w_hh.shape[1]

    @property
    def latent_dim(self) -> int:
        return self.w_mu.shape[0]

    def encode(self, sequences: np.ndarray) -> np.ndarray:
        """Latent means ``(B, latent)`` of sequences ``(B, T, features)``."""
        x = (np.asarray(sequences, dtype=np.float32).astype(np.float64) - self.mean) / self.std
        B, T, _ = x.shape
        H = self.hidden
        h = np.zeros((B, H))
        c = np.zeros((B, H))
        for s in range(T):
            g = x[:, s] @ self.w_ih.T + h @ self.w_hh.T + self.b
            i, f = _sigmoid(g[:, :H]), _sigmoid(g[:, H:2 * H])
            cell, o = np.tanh(g[:, 2 * H:3 * H]), _sigmoid(g[:, 3 * H:])
            c = f * c + i * cell
            h = o * np.tanh(c)
        return h @ self.w_mu.T + self.b_mu


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


# ---------------------------------------------------------------------------- residual
def residual_offsets(n_actions: int = 10, eps_mps: float = 1.0) -> np.ndarray:
    """Offsets [m/s] of the residual's ``Discrete(2 n + 1)`` actions: ``(j - n) * eps``."""
    return eps_mps * (np.arange(2 * n_actions + 1) - n_actions)


def offset_indices(offsets, n_actions: int = 10) -> np.ndarray:
    """Action indices ``j`` of Discrete(2 n + 1) for residuals given as numbers in units of
    ``eps`` (the ``offset`` head): the nearest integer in ``[-n, n]``, plus ``n``."""
    n = int(n_actions)
    return (np.clip(np.rint(np.asarray(offsets, dtype=float)), -n, n) + n).astype(np.int64)


def residual_indices(net: MLP, observations: np.ndarray, n_actions: int = 10) -> np.ndarray:
    """The greedy residual action indices of ``net``: the argmax of ``2 n + 1`` logits
    (``output="logits"``), or one number rounded into ``[-n, n]`` (``output="offset"``)."""
    if net.output == "offset" and net.n_out == 1:
        return offset_indices(net.logits(observations)[:, 0], n_actions)
    if net.output != "logits" or net.n_out != 2 * n_actions + 1:
        raise ValueError(f"residual net has output={net.output!r} with {net.n_out} units; "
                         f"allowed: 'offset' with 1 unit or 'logits' with {2 * n_actions + 1} "
                         f"(n_actions={n_actions})")
    return net.act(observations)


def residual_advice(base_mps, actions, scenario: Scenario, n_actions: int = 10,
                    eps_mps: float = 1.0) -> np.ndarray:
    """``clip(a_PC + offset(action), 0, A_max)`` [m/s] for a batch."""
    offsets = residual_offsets(n_actions, eps_mps)
    a = np.asarray(actions, dtype=np.int64).reshape(-1)
    if ((a < 0) | (a >= len(offsets))).any():
        raise ValueError(f"residual action out of range; allowed: ints in [0, {len(offsets) - 1}]")
    return np.clip(np.asarray(base_mps, dtype=float).reshape(-1) + offsets[a], 0.0,
                   scenario.max_advice_mps)


class HoldHistory:
    """Per-ring window of the last ``window`` hold-boundary features, for DTI.

    Feature at hold ``j``: ``(v_ego / v_max, v_leader / v_max, h_leader / h_max,
    a_{j-1} / v_max)``, the PC state the advisor sees plus the advice it gave at the
    previous hold (0 before any). The advice is included because the offset is not
    identifiable from speeds alone. Only hold-boundary samples are used because that is
    all an advisor observes in the harness (one observation per hold). A ring's first
    feature fills its whole window.
    """

    FEATURES = 4

    def __init__(self, num_envs: int, window: int, scenario: Scenario) -> None:
        self.window = int(window)
        self.v_max = scenario.v_max_mps
        self.buffer = np.zeros((num_envs, self.window, self.FEATURES))
        self.fresh = np.ones(num_envs, dtype=bool)
        self.last_advice = np.zeros(num_envs)

    def reset(self, rings=None) -> None:
        rings = slice(None) if rings is None else rings
        self.fresh[rings] = True
        self.last_advice[rings] = 0.0

    def push(self, pc_obs: np.ndarray, rings: np.ndarray | None = None) -> np.ndarray:
        """Append this hold's feature for ``rings`` (bool mask; default all); the windows
        ``(B, window, 4)`` of every ring."""
        f = np.concatenate([pc_obs[:, :3], np.clip(self.last_advice / self.v_max, 0, 1)[:, None]],
                           axis=1)
        rows = np.ones(len(f), dtype=bool) if rings is None else np.asarray(rings, dtype=bool)
        self.buffer[rows, :-1] = self.buffer[rows, 1:]
        self.buffer[rows, -1] = f[rows]
        fresh = self.fresh & rows
        self.buffer[fresh] = f[fresh][:, None, :]
        self.fresh[rows] = False
        return self.buffer.copy()

    def record(self, advice_mps: np.ndarray) -> None:
        a = np.asarray(advice_mps, dtype=float)
        self.last_advice = np.where(np.isnan(a), 0.0, a)


class ResidualObserver:
    """Builds a residual policy's observation from the PC state (SPEC section 3).

    ``(PC state, a_PC / v_max)``; TA-RP appends the normalised true traits; PeRP appends
    the latent mean of each DTI encoder over the ring's :class:`HoldHistory`. ``a_PC`` is
    the frozen base PCP's greedy advice. Stateful (PeRP's history, which only PeRP keeps):
    call :meth:`reset` at episode starts and :meth:`record` with the advice actually given.
    """

    def __init__(self, base: MLP, scenario: Scenario, variant: str = "rp",
                 dti: Sequence[LSTMEncoder] = (), dti_window: int = 8) -> None:
        if variant not in RESIDUAL_VARIANTS:
            raise ValueError(f"variant={variant!r} is invalid; allowed: {list(RESIDUAL_VARIANTS)}")
        if variant == "perp" and not dti:
            raise ValueError("variant='perp' needs the DTI encoders")
        self.base = base
        self.scenario = get_scenario(scenario)
        self.variant = variant
        self.dti = list(dti) if variant == "perp" else []
        self.dti_window = int(dti_window)
        self.base_speeds = pcp_speeds(base, self.scenario)
        self.history: HoldHistory | None = None

    @property
    def obs_dim(self) -> int:
        extra = {"rp": 0, "ta-rp": 2, "perp": sum(m.latent_dim for m in self.dti)}[self.variant]
        return 4 + extra

    def reset(self, num_envs: int, rings=None) -> None:
        if not self.dti:
            return  # only PeRP's encoders read the history: rp and ta-rp keep none
        if self.history is None or self.history.buffer.shape[0] != num_envs:
            self.history = HoldHistory(num_envs, self.dti_window, self.scenario)
        self.history.reset(rings)

    def base_advice(self, pc_obs: np.ndarray) -> np.ndarray:
        """The base PCP's greedy advice [m/s]."""
        return self.base_speeds[self.base.act(pc_obs[:, :3])]

    def observe(self, pc_obs: np.ndarray, traits: np.ndarray | None = None,
                rings: np.ndarray | None = None):
        """``(residual observation (B, obs_dim) float32, a_PC (B,) m/s)``; only ``rings``
        (bool mask, default all) advance their history."""
        pc = np.asarray(pc_obs, dtype=np.float32)[:, :3]
        a_pc = self.base_advice(pc)
        parts = [pc, (a_pc / self.scenario.v_max_mps)[:, None]]
        if self.variant == "ta-rp":
            if traits is None:
                raise ValueError("ta-rp needs the normalised traits")
            parts.append(np.asarray(traits)[:, :2])
        if self.dti:  # PeRP: the encoders' latents over the history window
            if self.history is None:
                self.reset(len(pc))
            windows = self.history.push(pc, rings)
            parts.extend(m.encode(windows) for m in self.dti)
        return np.concatenate(parts, axis=1).astype(np.float32), a_pc

    def record(self, advice_mps: np.ndarray) -> None:
        if self.history is not None:
            self.history.record(advice_mps)


# ---------------------------------------------------------------------------- advisors
class PCPAdvisor(Advisor):
    """A piecewise-constant policy: greedy speed index ``i`` -> speed ``i * A_max / (n - 1)``
    (the net's :func:`pcp_speeds`)."""

    name = "pcp"

    def __init__(self, net: MLP, scenario: Scenario, config: dict | None = None) -> None:
        self.net = net
        self.speeds = pcp_speeds(net, scenario)
        self.config = config or {}

    def advise(self, observations):
        return self.speeds[self.net.act(np.asarray(observations)[:, :3])]

    def describe(self):
        return _describe_learned(self)


class ResidualAdvisor(Advisor):
    """RP / TA-RP / PeRP: greedy residual offset over the frozen base PCP."""

    def __init__(self, net: MLP, observer: ResidualObserver, n_actions: int = 10,
                 eps_mps: float = 1.0, config: dict | None = None) -> None:
        self.net = net
        self.observer = observer
        self.name = observer.variant
        self.observe_traits = observer.variant == "ta-rp"
        self.n_actions, self.eps_mps = n_actions, eps_mps
        self.config = config or {}
        if net.obs_dim != observer.obs_dim:
            raise ValueError(f"residual net expects {net.obs_dim} inputs; the observer gives "
                             f"{observer.obs_dim}")

    def reset(self, num_envs):
        self.observer.reset(num_envs)

    def advise(self, observations):
        obs = np.asarray(observations)
        traits = obs[:, 3:5] if self.observe_traits else None
        robs, a_pc = self.observer.observe(obs[:, :3], traits)
        advice = residual_advice(a_pc, residual_indices(self.net, robs, self.n_actions),
                                 self.observer.scenario, self.n_actions, self.eps_mps)
        self.observer.record(advice)
        return advice

    def describe(self):
        return _describe_learned(self)


def _describe_learned(policy) -> dict:
    """A learned advisor's ``describe()``: its name, hold length, training seed and the
    road its weights were trained on (``trained_on``; another road than the one scored is
    a transfer)."""
    return {"name": policy.name, "hold_steps": policy.config.get("hold_steps"),
            "seed": policy.config.get("seed"), "trained_on": policy.config.get("scenario")}


def _pc_state(obs: np.ndarray, scenario: Scenario):
    """``(v_ego, v_leader, gap)`` in m/s and m from normalised observations."""
    obs = np.asarray(obs, dtype=float)
    return obs[:, 0] * scenario.v_max_mps, obs[:, 1] * scenario.v_max_mps, obs[:, 2] * scenario.h_max_m


class FollowerStopper(Advisor):
    """Stern et al. (2018)'s FollowerStopper, evaluated once per hold, as advice.

    The command is the desired speed ``U`` when the gap is large, the leader's speed when
    it is small, zero when it is very small, interpolated between three gap thresholds
    ``dx_k = dx0_k + (dv_-)^2 / (2 d_k)`` that grow with the closing speed ``dv_- =
    min(v_leader - v_ego, 0)``:

    ``0`` if gap <= dx_1; ``v (gap - dx_1) / (dx_2 - dx_1)`` up to dx_2; ``v + (U - v)
    (gap - dx_2) / (dx_3 - dx_2)`` up to dx_3; ``U`` beyond, with ``v = min(max(v_leader,
    0), U)``. Stateless; it sees only the PC state at each hold boundary (the original runs
    at 20 Hz). ``U`` defaults to the scenario's OSL speed (7.5 m/s on carp/Ring-v0; Stern et
    al. used 6.5-7.5 m/s on their 260 m ring).
    """

    name = "followerstopper"

    def __init__(self, scenario: Scenario, desired_speed_mps: float,
                 dx0_m: tuple[float, float, float] = (4.5, 5.25, 6.0),
                 decel_mps2: tuple[float, float, float] = (1.5, 1.0, 0.5)) -> None:
        self.scenario = get_scenario(scenario)
        self.desired_speed_mps = float(desired_speed_mps)
        self.dx0_m, self.decel_mps2 = tuple(dx0_m), tuple(decel_mps2)

    def advise(self, observations):
        v_ego, v_lead, gap = _pc_state(observations, self.scenario)
        U = self.desired_speed_mps
        dv = np.minimum(v_lead - v_ego, 0.0)
        dx1, dx2, dx3 = (x0 + dv ** 2 / (2 * d) for x0, d in zip(self.dx0_m, self.decel_mps2))
        v = np.clip(v_lead, 0.0, U)
        cmd = np.where(gap <= dx1, 0.0,
              np.where(gap <= dx2, v * (gap - dx1) / (dx2 - dx1),
              np.where(gap <= dx3, v + (U - v) * (gap - dx2) / (dx3 - dx2), U)))
        return np.clip(cmd, 0.0, self.scenario.max_advice_mps)

    def describe(self):
        return {"name": self.name, "desired_speed_mps": self.desired_speed_mps}


class PISaturation(Advisor):
    """Stern et al. (2018)'s proportional-integral controller with saturation, as advice.

    ``U`` is the average ego speed over the last ``memory_s`` seconds (38 s in the paper),
    here the mean of the ego speeds seen at hold boundaries in that window (all the
    advisor observes). Target ``v_target = U + v_catch * clip((gap - g_l) / (g_u - g_l),
    0, 1)``; weight ``alpha = clip((gap - dx_s) / gamma, 0, 1)`` with ``dx_s = max(2 s *
    (v_ego - v_leader), 4 m)``, ``beta = 1 - alpha / 2``; command ``v_cmd <- beta (alpha
    v_target + (1 - alpha) v_leader) + (1 - beta) v_cmd`` (the filter state is kept across
    holds; it starts at the ego's speed). Constants as in the paper: g_l = 7 m, g_u = 30 m,
    v_catch = 1 m/s, gamma = 2 m.
    """

    name = "pi-saturation"

    def __init__(self, scenario: Scenario, hold_steps: int, memory_s: float = 38.0,
                 gap_lower_m: float = 7.0, gap_upper_m: float = 30.0,
                 catch_up_mps: float = 1.0, gamma_m: float = 2.0) -> None:
        self.scenario = get_scenario(scenario)
        self.hold_s = hold_steps * self.scenario.step_s
        self.memory_holds = max(1, int(round(memory_s / self.hold_s)))
        self.memory_s = memory_s
        self.g_l, self.g_u, self.v_catch, self.gamma = gap_lower_m, gap_upper_m, catch_up_mps, gamma_m
        self.reset(1)

    def reset(self, num_envs):
        self._speeds: list[np.ndarray] = []
        self._cmd: np.ndarray | None = None

    def advise(self, observations):
        v_ego, v_lead, gap = _pc_state(observations, self.scenario)
        self._speeds = (self._speeds + [v_ego])[-self.memory_holds:]
        U = np.mean(self._speeds, axis=0)
        v_target = U + self.v_catch * np.clip((gap - self.g_l) / (self.g_u - self.g_l), 0, 1)
        dx_s = np.maximum(2.0 * (v_ego - v_lead), 4.0)
        alpha = np.clip((gap - dx_s) / self.gamma, 0.0, 1.0)
        beta = 1.0 - 0.5 * alpha
        prev = v_ego if self._cmd is None else self._cmd
        self._cmd = beta * (alpha * v_target + (1 - alpha) * v_lead) + (1 - beta) * prev
        return np.clip(self._cmd, 0.0, self.scenario.max_advice_mps)

    def describe(self):
        return {"name": self.name, "memory_s": self.memory_s}


# ---------------------------------------------------------------------------- references
def _offsets_from_traits(obs: np.ndarray) -> np.ndarray:
    """The true offsets [m/s] from TA-RP observations (the normalised offset is entry 4:
    ``(m - min) / (max - min)`` over the spec's offsets)."""
    from carp_bench.behaviour.driver import OFFSETS_MPS

    lo, hi = min(OFFSETS_MPS), max(OFFSETS_MPS)
    return np.asarray(obs, dtype=float)[:, 4] * (hi - lo) + lo


class OracleOffset(Advisor):
    """SPEC section 10's ``oracle-offset``: constant advice ``clip(v* - m, 0, A_max)``, with
    ``v*`` the scenario's OSL speed and ``m`` the driver's true intentional offset, so that
    the driver drives at ``v*``. It observes the true traits: privileged, a yardstick
    rather than an upper bound (advice that changes over time can beat it)."""

    name = "oracle-offset"
    observe_traits = True

    def __init__(self, scenario: Scenario, osl_speed_mps: float) -> None:
        self.scenario = get_scenario(scenario)
        self.osl_speed_mps = float(osl_speed_mps)

    def advise(self, observations):
        offset = _offsets_from_traits(observations)
        return np.clip(self.osl_speed_mps - offset, 0.0, self.scenario.max_advice_mps)

    def describe(self):
        return {"name": self.name, "osl_speed_mps": self.osl_speed_mps}


class AdaptiveOffset(Advisor):
    """A no-trait adaptive rule (SPEC section 10): estimate the driver's offset from what
    the advisor sees, and advise ``clip(v* - m_hat, 0, A_max)``.

    At each hold boundary, if the ego drove freely during the hold (gap to the leader
    above ``free_gap_m`` and the leader not slower than the speed the ego aimed at, less
    ``tolerance_mps``), the ego's speed minus the advice of the last hold is a sample of
    the driver's offset: ``m_hat <- m_hat + gain * (v_ego - a_prev - m_hat)``. Otherwise
    (held up by traffic) the estimate is kept. ``m_hat`` starts at 0, so the first advice
    is the OSL speed. It sees only the PC state at hold boundaries and its own advice.

    Constants (``gain = 0.8``, ``free_gap_m = 10``, ``tolerance_mps = 2``) were chosen on
    60 episodes of run seed 3 (``carp-bench evaluate`` at δ = 50, 70, 100), not on the
    seeds of Table 1 (run seed 0) or of the board's protocol.
    """

    name = "adaptive-offset"

    def __init__(self, scenario: Scenario, osl_speed_mps: float, gain: float = 0.8,
                 free_gap_m: float = 10.0, tolerance_mps: float = 2.0) -> None:
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"gain={gain!r} is invalid; allowed: a number in (0, 1]")
        self.scenario = get_scenario(scenario)
        self.osl_speed_mps = float(osl_speed_mps)
        self.gain, self.free_gap_m, self.tolerance_mps = float(gain), float(free_gap_m), float(tolerance_mps)
        self.reset(0)

    def reset(self, num_envs: int) -> None:
        self.offset_estimate_mps = np.zeros(num_envs)
        self._previous = np.full(num_envs, np.nan)

    def advise(self, observations):
        v_ego, v_lead, gap = _pc_state(observations, self.scenario)
        if self._previous.shape != v_ego.shape:
            self.reset(len(v_ego))
        aimed = self._previous + self.offset_estimate_mps
        free = ~np.isnan(self._previous) & (gap > self.free_gap_m) & (v_lead > aimed - self.tolerance_mps)
        error = v_ego - aimed
        self.offset_estimate_mps = np.where(free, self.offset_estimate_mps + self.gain * error,
                                            self.offset_estimate_mps)
        self._previous = np.clip(self.osl_speed_mps - self.offset_estimate_mps, 0.0,
                                 self.scenario.max_advice_mps)
        return self._previous.copy()

    def describe(self):
        return {"name": self.name, "osl_speed_mps": self.osl_speed_mps, "gain": self.gain,
                "free_gap_m": self.free_gap_m, "tolerance_mps": self.tolerance_mps}


# ---------------------------------------------------------------------------- shipped
def shipped_root(scenario: str = SHIPPED_SCENARIO) -> Path:
    """The folder of the weights shipped for ``scenario`` (one of
    :data:`SHIPPED_SCENARIOS`) inside the installed package."""
    if scenario not in SHIPPED_SCENARIOS:
        raise ValueError(f"scenario={scenario!r} has no shipped weights; allowed: "
                         f"{list(SHIPPED_SCENARIOS)}")
    root = Path(str(resources.files("carp_bench") / "_baselines"))
    return root if scenario == SHIPPED_SCENARIO else root / scenario.split("/", 1)[1]


def weights_scenario(scenario: str) -> str:
    """The shipped scenario whose weights stand in for a residual's base PCP and DTI models
    on ``scenario`` when a config names none (``base_path`` / ``dti_paths`` unset):
    ``scenario`` itself where weights ship for it (:data:`SHIPPED_SCENARIOS`), else
    :data:`SHIPPED_SCENARIO` (the paper's ring, a transfer). Training and loading both
    resolve an unset base this way, so a run folder loads the base it was trained on."""
    return scenario if scenario in SHIPPED_SCENARIOS else SHIPPED_SCENARIO


def baseline_dir(name: str, hold_steps: int, scenario: str = SHIPPED_SCENARIO) -> Path:
    """Folder of a shipped baseline inside the installed package (trained on ``scenario``)."""
    return shipped_root(scenario) / name / f"d{int(hold_steps)}"


def _weights_of_dir(path: Path) -> tuple[Path, dict]:
    """``(path/policy.safetensors, the config.json beside it)`` of a trained folder."""
    weights = path / "policy.safetensors"
    if not weights.is_file():
        raise ValueError(f"no weights at {weights}; train them with `carp-bench train`")
    return weights, json.loads((path / "config.json").read_text())


def load_dti(trait: str, hold_steps: int, path: str | Path | None = None,
             scenario: str = SHIPPED_SCENARIO) -> LSTMEncoder:
    """A DTI encoder (``trait`` in reaction, offset): shipped (for ``scenario``), or from
    ``path``."""
    folder = (Path(path) if path is not None
              else baseline_dir(f"dti-{trait}", hold_steps, scenario))
    return LSTMEncoder(load_safetensors(_weights_of_dir(folder)[0])[0])


def load_residual_base(hold_steps: int, scenario: str = SHIPPED_SCENARIO,
                       path: str | Path | None = None) -> MLP:
    """The base PCP that a residual advisor (RP, TA-RP, PeRP) adds to: the
    ``policy.safetensors`` of the folder ``path`` (a trained PCP's), else (None or empty,
    a config's unset ``base_path``) the shipped ``pcp-osl`` of ``hold_steps`` for
    ``scenario`` (a road's whose weights it is). ``ValueError`` naming ``base_path`` when
    ``path`` holds none."""
    if not path:
        return load_mlp(baseline_dir(RESIDUAL_BASE, hold_steps, scenario) / "policy.safetensors")
    try:
        return load_mlp(Path(path) / "policy.safetensors")
    except ValueError as err:
        raise ValueError(f"base_path={str(path)!r} holds no base PCP ({err}); allowed: the "
                         "folder of a trained PCP (its policy.safetensors), e.g. a run of "
                         "carp-bench train pcp-osl") from None


def shipped_holds(name: str, scenario: str = SHIPPED_SCENARIO) -> list[int]:
    """The hold lengths [steps] that ``name``'s weights for ``scenario`` ship at, sorted."""
    return sorted(int(d.name[1:]) for d in (shipped_root(scenario) / name).glob("d*"))


def shipped_for(name: str, hold_steps: int | None = None) -> list[str]:
    """The scenarios with shipped weights of ``name`` (at ``hold_steps``, if given)."""
    return [sc for sc in SHIPPED_SCENARIOS
            if (shipped_root(sc) / name).is_dir()
            and (hold_steps is None or (shipped_root(sc) / name / f"d{int(hold_steps)}").is_dir())]


def _check_weights_of(name: str, scenario: Scenario, weights_of) -> str:
    """The scenario whose shipped weights of ``name`` to use on ``scenario``: its own where
    they ship; another's only when asked for by ``weights_of`` (a transfer)."""
    shipped = shipped_for(name)
    if weights_of is not None:
        if weights_of not in shipped:
            raise ValueError(f"weights_of={weights_of!r} is invalid; allowed: None or one of "
                             f"{shipped} (the scenarios shipped {name} weights were trained on)")
        return weights_of
    if scenario.id not in shipped:
        raise ValueError(f"shipped {name} weights exist for {shipped} only; pass path= to "
                         f"weights trained on {scenario.id}, or weights_of= one of {shipped} "
                         f"to score those weights on {scenario.id} (a transfer); on the "
                         "command line: a trained folder as the policy, or --weights-of "
                         "SCENARIO")
    return scenario.id


def load_baseline(name: str, hold_steps: int, scenario: str | Scenario = SHIPPED_SCENARIO,
                  path: str | Path | None = None, weights_of: str | None = None) -> Advisor:
    """The learned baseline ``name`` for ``hold_steps``: shipped, or from a folder ``path``
    holding ``policy.safetensors`` and ``config.json`` (what training writes).

    The shipped weights are those trained on ``scenario`` (:data:`SHIPPED_SCENARIOS`); on
    a scenario without its own, ``weights_of="carp/Ring-v0"`` (or another shipped
    scenario) scores those weights there, observing through the scenario's own
    normalisers (``h_max_m``, ``v_max_mps``), as the transfer table scores them.
    """
    scenario = get_scenario(scenario)
    if path is None:
        trained_on = _check_weights_of(name, scenario, weights_of)
        if not baseline_dir(name, hold_steps, trained_on).is_dir():
            holds = shipped_holds(name, trained_on)
            raise ValueError(f"hold_steps={hold_steps!r} has no shipped {name} weights (trained on "
                             f"{trained_on}); allowed: a hold length in {holds}, or weights "
                             f"trained at this one (carp-bench train {name} --hold-steps "
                             f"{hold_steps} --out DIR; then the folder DIR/d{hold_steps}: the path "
                             "of load_baseline in Python, the policy on the command line)")
    folder = Path(path) if path is not None else baseline_dir(name, hold_steps, trained_on)
    weights, config = _weights_of_dir(folder)
    if path is not None:  # a trained folder: an unset base is that of the road it trained on
        trained_on = weights_scenario(str(config.get("scenario", SHIPPED_SCENARIO)))
    net = load_mlp(weights)
    if name in PCP_NAMES or config.get("kind") == "pcp":
        advisor = PCPAdvisor(net, scenario, config)
        if name in PCP_NAMES:  # pcp or pcp-osl; a trained folder keeps "pcp"
            advisor.name = name
        return advisor
    base_path = config.get("base_path")  # relative to the folder; unset: the road's shipped
    base = load_residual_base(hold_steps, trained_on,
                              (folder / base_path).resolve() if base_path else None)
    dti = []
    if config["variant"] == "perp":
        dti_paths = config.get("dti_paths") or {}
        dti = [load_dti(t, hold_steps, (folder / dti_paths[t]).resolve() if t in dti_paths
                        else None, trained_on) for t in DTI_TRAITS]
    observer = ResidualObserver(base, scenario, config["variant"], dti,
                                config.get("dti_window", 8))
    return ResidualAdvisor(net, observer, config.get("n_actions", 10),
                           config.get("eps_mps", 1.0), config)


def load_trained(folder: str | Path, hold_steps: int, scenario: str | Scenario = SHIPPED_SCENARIO,
                 within: str | Path | None = None) -> Advisor:
    """A learned policy from a folder that training wrote: ``folder/d<hold_steps>/`` (or
    ``folder`` itself) holding ``policy.safetensors`` and ``config.json``, as ``carp-bench
    train`` and ``carp-bench reproduce table1 --from-scratch`` write them. The config says
    which baseline it is (``kind`` pcp, or a residual ``variant``); a PCP of the shared
    trainer (``carp-bench train-shared --out``) loads as the :class:`SharedAdvisor`.

    With ``within``, every file the policy loads (its weights, a residual's base PCP and
    DTI encoders, given in the config relative to the folder) must lie inside ``within``:
    a leaderboard submission then covers, and hashes, all of them.
    """
    folder = Path(folder)
    if (folder / f"d{int(hold_steps)}" / "config.json").is_file():
        folder = folder / f"d{int(hold_steps)}"
    config_path = folder / "config.json"
    if not config_path.is_file():
        raise ValueError(f"no trained policy at {folder} for hold_steps={hold_steps}; allowed: a "
                         "folder with d<δ>/policy.safetensors and config.json (carp-bench train "
                         "or reproduce --from-scratch writes them)")
    config = json.loads(config_path.read_text())
    name = "pcp" if config.get("kind") == "pcp" else config.get("variant")
    if name not in LEARNED_BASELINES:
        raise ValueError(f"{config_path} describes kind={config.get('kind')!r}, "
                         f"variant={config.get('variant')!r}; allowed: a PCP or a residual "
                         f"variant in {list(RESIDUAL_VARIANTS)}")
    if within is not None:
        _check_within(folder, config, name, config_path, Path(within))
    if name == "pcp" and _is_shared(config):  # the shared trainer's: it sees its own advice
        return SharedAdvisor(load_baseline(SHARED_ADVISOR_NAME, hold_steps, scenario,
                                           path=folder))
    return load_baseline(name, hold_steps, scenario, path=folder)


def _is_shared(config: dict) -> bool:
    """Was this PCP trained by the shared trainer (``carp-bench train-shared``, which
    writes ``"advisor": "shared"``; its earlier files are known by their ``penetration``)?"""
    return config.get("advisor") == "shared" or "penetration" in config


def _check_within(folder: Path, config: dict, name: str, config_path: Path, within: Path) -> None:
    """Every folder the policy of ``config`` loads lies inside ``within``."""
    needed = {"weights": folder}
    if name != "pcp":
        needed["base PCP (config base_path)"] = (folder / config["base_path"]
                                                 if config.get("base_path") else None)
    if name == "perp":
        dti = config.get("dti_paths") or {}
        needed.update({f"dti-{t} (config dti_paths)": folder / dti[t] if t in dti else None
                       for t in DTI_TRAITS})
    root = within.resolve()
    for what, path in needed.items():
        if path is None or not (path.resolve() == root or root in path.resolve().parents):
            raise ValueError(f"{config_path}: its {what} is {'the shipped one' if path is None else path}, "
                             f"outside {within}; allowed: a self-contained folder (base PCP and "
                             "DTI models inside it, given relative to it in config.json)")


def _learned(name: str):
    def factory(scenario, hold_steps, path=None, weights_of=None):
        return load_baseline(name, hold_steps, scenario, path, weights_of)

    return factory


class SharedAdvisor(Advisor):
    """The shipped shared advisor: a PC policy that also sees its own advice in force
    (``a / 35``, 0 before the first hold); trained by :mod:`carp_bench.training.shared`."""

    name = "shared"

    def __init__(self, pcp: PCPAdvisor) -> None:
        self.net, self.speeds, self.config = pcp.net, pcp.speeds, pcp.config
        #: trained observing the true traits too (``observe_traits``): privileged
        self.observe_traits = bool(self.config.get("observe_traits", False))
        self._last = np.zeros(0)

    def reset(self, num_envs: int) -> None:
        self._last = np.zeros(num_envs)

    def advise(self, observations):
        obs = np.asarray(observations, dtype=np.float32)[:, :5 if self.observe_traits else 3]
        if self._last.shape != (len(obs),):
            self._last = np.zeros(len(obs))
        x = np.concatenate([obs, (self._last / self.speeds[-1])[:, None]], axis=1)
        self._last = self.speeds[self.net.act(x.astype(np.float32))]
        return self._last

    def describe(self):
        return {"name": self.name, "penetration": self.config.get("penetration"),
                "hold_steps": self.config.get("hold_steps")}


#: Folder name of the shipped shared advisor under ``carp_bench/_baselines/``.
SHARED_ADVISOR_NAME = "shared-p10"


def _shared_policy(scenario, hold_steps, path=None, weights_of=None):
    trained_on = SHIPPED_SCENARIO
    if not path:
        trained_on = _check_weights_of(SHARED_ADVISOR_NAME, get_scenario(scenario), weights_of)
    folder = Path(path) if path else baseline_dir(SHARED_ADVISOR_NAME, hold_steps, trained_on)
    if not (folder / "policy.safetensors").is_file():
        raise ValueError(f"no shared advisor for hold_steps={hold_steps} at {folder}; train "
                         "one with `carp-bench train-shared --hold-steps ...`")
    return SharedAdvisor(load_baseline(SHARED_ADVISOR_NAME, hold_steps, scenario, path=folder))


def load_builtin_policies() -> None:
    """Register every built-in policy by name (idempotent): ``osl``, ``idm``, the learned
    baselines, ``followerstopper``, ``pi-saturation``, ``shared``, the reference
    advisors ``oracle-offset`` and ``adaptive-offset``, and ``reaction-offset`` (which
    observes the history: :mod:`carp_bench.history_advisor`).

    Nothing registers on import: the CLI, the leaderboard's workers and the experiment
    workers call this, so every process knows the same policies.
    """
    register_reference_policies()
    for name in LEARNED_BASELINES:
        register_policy(name, _learned(name))
    register_policy("followerstopper", lambda scenario, hold_steps, speed_mps=None:
                    FollowerStopper(scenario, osl_speed(get_scenario(scenario), speed_mps)))
    register_policy("pi-saturation", lambda scenario, hold_steps:
                    PISaturation(scenario, hold_steps))
    register_policy("shared", _shared_policy)
    register_policy("oracle-offset", lambda scenario, hold_steps, speed_mps=None:
                    OracleOffset(scenario, osl_speed(get_scenario(scenario), speed_mps)))
    register_policy("adaptive-offset", lambda scenario, hold_steps, speed_mps=None:
                    AdaptiveOffset(scenario, osl_speed(get_scenario(scenario), speed_mps)))
    from carp_bench.history_advisor import ReactionOffset

    register_policy("reaction-offset", lambda scenario, hold_steps, speed_mps=None:
                    ReactionOffset(scenario, hold_steps,
                                   osl_speed(get_scenario(scenario), speed_mps)))
