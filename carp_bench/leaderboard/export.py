"""Export a Stable-Baselines3 model to a safe submission (ONNX or safetensors MLP).

The network is read by :func:`carp_bench.mlp.mlp_from_sb3`, the exporter training uses
for the shipped baselines too, so a submission and a shipped PCP are the same format.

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

from carp_bench.leaderboard.submission import write_manifest
from carp_bench.mlp import MLP, mlp_from_sb3, mlp_to_onnx, save_mlp
from carp_bench.scenarios import DEFAULT_SCENARIO, get_scenario
from carp_bench.validation import check_bool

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


def sb3_policy_to_mlp(model, max_advice_mps: float) -> MLP:
    """The deterministic advisor of an SB3 model as an advising :class:`MLP`: a
    ``Discrete(n)`` action is the speed level ``linspace(0, max_advice_mps, n)[action]``."""
    from gymnasium import spaces

    space = model.action_space
    levels = (np.linspace(0.0, max_advice_mps, int(space.n))
              if isinstance(space, spaces.Discrete) else None)
    return mlp_from_sb3(model, advice_levels_mps=levels)


def export_sb3(model_path: str | Path, out_dir: str | Path, *, name: str, authors: Sequence[str],
               contact: str, scenario: str = DEFAULT_SCENARIO,
               hold_steps: Sequence[int] | None = None,
               fmt: str = "onnx", algo: str | None = None, observe_traits: bool = False,
               description: str = "", overwrite: bool = False) -> Path:
    """Write a submission directory (manifest + policy file) from an SB3 model.

    ``hold_steps`` [simulation steps]: the hold lengths the policy is scored at; default
    the scenario's protocol's (all of them, e.g. 50, 70, 100), else the scenario's allowed
    ones. One network serves every hold length. The manifest's fields are checked as
    ``carp-bench submit`` checks them (and a built-in's name refused) before anything is
    written; a folder that already holds a submission is refused unless ``overwrite``.
    """
    from carp_bench.leaderboard.submission import (SubmissionError, check_manifest_fields,
                                                   reserved_names)

    observe_traits = check_bool(observe_traits, "observe_traits")
    if fmt not in ("onnx", "safetensors"):
        raise ValueError(f"format={fmt!r} is invalid; allowed: 'onnx', 'safetensors'")
    if not Path(model_path).is_file():
        raise ValueError(f"model_path={str(model_path)!r} is not a file; allowed: an SB3 model "
                         "saved with model.save (a .zip)")
    out = Path(out_dir)
    if (out / "manifest.json").exists() and not overwrite:
        raise ValueError(f"{out} already holds a submission (manifest.json); allowed: another "
                         "folder, or overwrite=True")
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
    policy = ({"file": "policy.onnx"} if fmt == "onnx" else
              {"file": "policy.safetensors", "activation": mlp.activation, "output": mlp.output})
    fields = dict(name=name, authors=list(authors), contact=contact, scenario=sc.id,
                  hold_steps=[int(h) for h in hold_steps], kind=fmt, policy=policy,
                  observe_traits=observe_traits)
    if description:
        fields["description"] = description
    check_manifest_fields(fields, out)
    if isinstance(name, str) and name.casefold() in reserved_names():
        raise SubmissionError(f"name={name!r} is reserved for the built-in policy "
                              f"{reserved_names()[name.casefold()]!r}; allowed: a name of your "
                              "own")
    out.mkdir(parents=True, exist_ok=True)
    if fmt == "onnx":
        mlp_to_onnx(mlp, out / "policy.onnx")
    else:
        save_mlp(mlp, out / "policy.safetensors")
    write_manifest(out, **fields)
    return out
