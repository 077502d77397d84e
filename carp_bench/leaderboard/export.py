"""Export a Stable-Baselines3 model to a safe submission (ONNX or safetensors MLP).

Loading an SB3 ``.zip`` unpickles it, so run the exporter on *your own* models only; the
point of exporting is that nobody else ever has to load that pickle.

Supported: on-policy actor-critics (PPO, A2C, TRPO from sb3-contrib) and DQN with an MLP
on a flat ``Box`` observation (the advisor envs of this package): one network that maps
the advisor's observation to its advice, as a PCP does. A residual policy needs its base
policy's advice as input; score those as a ``builtin`` or an ``entry_point`` instead. Discrete actions map to
advised speeds with the env's :class:`~carp_bench.envs.spaces.AdviceCodec` levels
(``linspace(0, max_advice, n)``), so the exported policy outputs ``advice_levels[argmax]``;
a ``Box(0, max_advice, (1,))`` action is exported as the (clipped) speed itself.
Observation normalisation (``VecNormalize``) is not exported: train on the raw, already
normalised observations.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from carp_bench.leaderboard.mlp import MLP, mlp_to_onnx, save_safetensors
from carp_bench.leaderboard.submission import write_manifest
from carp_bench.scenarios import get_scenario

__all__ = ["sb3_policy_to_mlp", "export_sb3", "load_sb3"]

_ALGOS = ("PPO", "A2C", "DQN", "TRPO")


def load_sb3(path: str | Path, algo: str | None = None):
    """Load an SB3 model (your own: this unpickles it), trying each known algorithm."""
    import stable_baselines3 as sb3

    classes = {"PPO": sb3.PPO, "A2C": sb3.A2C, "DQN": sb3.DQN}
    try:
        import sb3_contrib

        classes["TRPO"] = sb3_contrib.TRPO
    except ImportError:  # pragma: no cover - optional
        pass
    names = [algo.upper()] if algo else list(classes)
    errors = []
    for name in names:
        if name not in classes:
            raise ValueError(f"algo={algo!r} is invalid; allowed: {sorted(classes)}")
        try:
            return classes[name].load(str(path), device="cpu")
        except Exception as err:  # wrong class for this file: try the next one
            errors.append(f"{name}: {type(err).__name__}: {err}")
    raise ValueError(f"could not load {path} as any of {names}: " + "; ".join(errors))


def _linears(module, activation_of) -> tuple[list, set]:
    """The Linear layers of an MLP body, in order, and the set of its activations."""
    import torch.nn as nn

    layers, acts = [], set()
    for m in module.modules():
        if isinstance(m, nn.Linear):
            layers.append(m)
        elif type(m) in activation_of:
            acts.add(activation_of[type(m)])
        elif not list(m.children()) and not isinstance(m, (nn.Identity, nn.Flatten)):
            raise ValueError(f"cannot export layer {type(m).__name__}; allowed: Linear, Tanh, ReLU")
    return layers, acts


def sb3_policy_to_mlp(model, max_advice_mps: float) -> MLP:
    """The deterministic advisor of an SB3 model as an :class:`MLP`."""
    import torch.nn as nn
    from gymnasium import spaces

    activation_of = {nn.Tanh: "tanh", nn.ReLU: "relu"}
    policy = model.policy
    if not isinstance(model.observation_space, spaces.Box) or len(model.observation_space.shape) != 1:
        raise ValueError("only flat Box observations can be exported")
    fe = getattr(policy, "features_extractor", None)
    if fe is not None and not isinstance(getattr(fe, "flatten", None), nn.Flatten) and \
            type(fe).__name__ != "FlattenExtractor":
        raise ValueError(f"features extractor {type(fe).__name__} cannot be exported; "
                         "allowed: FlattenExtractor (the MlpPolicy default)")
    if hasattr(policy, "q_net"):  # DQN
        body = policy.q_net.q_net
        head_layers, acts = _linears(body, activation_of)
    else:
        body_layers, acts = _linears(policy.mlp_extractor.policy_net, activation_of)
        head_layers = body_layers + [policy.action_net]
    if len(acts) > 1:
        raise ValueError(f"mixed activations {sorted(acts)} cannot be exported")
    activation = acts.pop() if acts else "tanh"
    layers = [(m.weight.detach().cpu().numpy(), m.bias.detach().cpu().numpy()) for m in head_layers]
    space = model.action_space
    if isinstance(space, spaces.Discrete):
        levels = np.linspace(0.0, max_advice_mps, int(space.n))
        return MLP(weights=tuple(np.asarray(w, np.float32) for w, _ in layers),
                   biases=tuple(np.asarray(b, np.float32) for _, b in layers),
                   activation=activation, output="argmax", advice_levels_mps=levels)
    if isinstance(space, spaces.Box) and space.shape == (1,):
        if getattr(policy, "squash_output", False):
            raise ValueError("squashed (tanh) outputs cannot be exported as a speed")
        return MLP(weights=tuple(np.asarray(w, np.float32) for w, _ in layers),
                   biases=tuple(np.asarray(b, np.float32) for _, b in layers),
                   activation=activation, output="speed_mps")
    raise ValueError(f"action space {space} cannot be exported; allowed: Discrete(n) advice "
                     "levels or Box(0, max_advice, (1,))")


def export_sb3(model_path: str | Path, out_dir: str | Path, *, name: str, authors: Sequence[str],
               contact: str, scenario: str = "carp/Ring-v0",
               hold_steps: Sequence[int] | None = None,
               fmt: str = "onnx", algo: str | None = None, observe_traits: bool = False,
               description: str = "") -> Path:
    """Write a submission directory (manifest + policy file) from an SB3 model.

    ``hold_steps`` [simulation steps]: the hold lengths the policy is scored at; default
    the scenario's protocol's (all of them, e.g. 50, 70, 100), else the scenario's allowed
    ones. One network serves every hold length.
    """
    if fmt not in ("onnx", "safetensors"):
        raise ValueError(f"format={fmt!r} is invalid; allowed: 'onnx', 'safetensors'")
    sc = get_scenario(scenario)
    if hold_steps is None:
        try:
            from carp_bench.leaderboard.protocol import get_protocol

            hold_steps = get_protocol(sc).hold_steps
        except ValueError:  # a scenario without a board
            hold_steps = sc.hold_steps_allowed
    mlp = sb3_policy_to_mlp(load_sb3(model_path, algo), sc.max_advice_mps)
    expected = 3 + (2 if observe_traits else 0)
    if mlp.obs_dim != expected:
        raise ValueError(f"the model observes {mlp.obs_dim} values; the advisor observation has "
                         f"{expected} (observe_traits={observe_traits})")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if fmt == "onnx":
        mlp_to_onnx(mlp, out / "policy.onnx")
        policy = {"file": "policy.onnx"}
    else:
        save_safetensors(mlp, out / "policy.safetensors")
        policy = {"file": "policy.safetensors", "activation": mlp.activation, "output": mlp.output}
    fields = dict(name=name, authors=list(authors), contact=contact, scenario=sc.id,
                  hold_steps=[int(h) for h in hold_steps], kind=fmt, policy=policy,
                  observe_traits=bool(observe_traits))
    if description:
        fields["description"] = description
    write_manifest(out, **fields)
    return out
