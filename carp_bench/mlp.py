"""The one MLP format: the shipped learned baselines and the leaderboard's safetensors kind.

An advisor MLP is numbers in a safetensors file, run with numpy (no torch, no pickle).
:func:`mlp_from_sb3` is the one exporter from Stable-Baselines3: ``carp-bench train``
(:func:`carp_bench.training.rl.export_policy`) and ``carp-bench export-sb3``
(:mod:`carp_bench.leaderboard.export`) both write what it returns with :func:`save_mlp`;
the shipped baselines and a leaderboard submission both load with :func:`load_mlp`.

**Layout.** Tensors, float32 (float64 is accepted and rounded to float32 on load; any
other dtype is refused):

* ``layers.{i}.weight`` of shape ``(out_i, in_i)`` and ``layers.{i}.bias`` ``(out_i,)``
  for ``i = 0 .. L-1``; ``in_0`` is the observation size and ``in_{i+1} = out_i``;
* with ``output = "argmax"``: ``advice_levels_mps`` ``(out_{L-1},)``, the speed [m/s]
  advised for each output unit.

The metadata holds ``format = "carp-bench-mlp/1"``, ``activation`` and ``output``.

**Forward pass.** ``h = act(W_i h + b_i)`` for every layer but the last, which is linear;
``activation`` is ``tanh`` or ``relu``. The observations are cast to float32 (what the
policy saw in training) and the maths runs in float64 on the float32 weights, so the
greedy action does not depend on the summation order of a float32 matrix product; the
shipped baselines' actions are those their SB3 models chose (the ``check`` block of each
``config.json``, tested). ``output`` is

* ``speed_mps``: the last layer has one unit, the advised speed [m/s];
* ``argmax``: the advised speed is ``advice_levels_mps[argmax(logits)]`` (a PCP: one unit
  per speed level);
* ``logits``: action logits whose greedy action :meth:`MLP.act` is an index that the
  caller interprets (a residual policy: the index of an offset);
* ``offset``: the last layer has one unit, a residual offset in units of the residual's
  step (a residual trained with ``ResidualConfig.action_head="offset"``; the caller rounds
  it into the offsets, :func:`carp_bench.baselines.residual_indices`).

``logits`` and ``offset`` advise no speed by themselves, so a leaderboard submission must
use one of the two others (:data:`ADVICE_OUTPUTS`).

**Legacy layout.** Files written before this format (tensors ``pi.{i}.weight`` /
``pi.{i}.bias``, tanh, logits: old training runs and trained submissions) are read as an
MLP with ``activation="tanh"``, ``output="logits"``: the same numbers, the same actions.
Nothing writes that layout any more.

**ONNX.** :func:`mlp_to_onnx` writes an advising MLP as an ONNX graph for the
leaderboard's ``onnx`` kind: one float32 input ``(batch, obs_dim)``, output the advised
speed [m/s] ``(batch,)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["MLP", "ACTIVATIONS", "OUTPUTS", "ADVICE_OUTPUTS", "FORMAT", "save_mlp", "load_mlp", "load_safetensors",
           "save_safetensors", "mlp_from_layers", "mlp_from_sb3", "mlp_to_onnx"]

ACTIVATIONS = ("tanh", "relu")
OUTPUTS = ("speed_mps", "argmax", "logits", "offset")
#: The outputs that advise a speed by themselves (what a leaderboard submission may use).
ADVICE_OUTPUTS = ("speed_mps", "argmax")
#: The ``format`` metadata of a file in this layout.
FORMAT = "carp-bench-mlp/1"


@dataclass(frozen=True)
class MLP:
    """Weights ``(out, in)``, biases, activation and output head of an advisor MLP."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activation: str = "tanh"
    output: str = "speed_mps"
    advice_levels_mps: np.ndarray | None = None
    _layers64: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation={self.activation!r} is invalid; allowed: {list(ACTIVATIONS)}")
        if self.output not in OUTPUTS:
            raise ValueError(f"output={self.output!r} is invalid; allowed: {list(OUTPUTS)}")
        if not self.weights or len(self.weights) != len(self.biases):
            raise ValueError("an MLP needs one or more layers, each with a weight and a bias")
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if w.ndim != 2 or b.shape != (w.shape[0],):
                raise ValueError(f"layers.{i}: weight {w.shape} and bias {b.shape} do not fit; "
                                 "allowed: weight (out, in) and bias (out,)")
            if i and w.shape[1] != self.weights[i - 1].shape[0]:
                raise ValueError(f"layers.{i}.weight has {w.shape[1]} inputs; allowed: "
                                 f"{self.weights[i - 1].shape[0]} (the outputs of layers.{i - 1})")
            if not (np.isfinite(w).all() and np.isfinite(b).all()):
                raise ValueError(f"layers.{i} has non-finite values")
        n_out = self.n_out
        if self.output == "speed_mps" and n_out != 1:
            raise ValueError(f"output='speed_mps' needs 1 output unit, the last layer has {n_out}")
        levels = self.advice_levels_mps
        if self.output == "argmax" and (levels is None or np.shape(levels) != (n_out,)):
            raise ValueError(f"output='argmax' needs advice_levels_mps of shape ({n_out},)")
        if self.output != "argmax" and levels is not None:
            raise ValueError(f"advice_levels_mps is for output='argmax' only, not {self.output!r}")
        object.__setattr__(self, "_layers64", tuple(
            (np.asarray(w, np.float64), np.asarray(b, np.float64))
            for w, b in zip(self.weights, self.biases)))

    @property
    def obs_dim(self) -> int:
        return int(self.weights[0].shape[1])

    @property
    def n_out(self) -> int:
        """Units of the last layer (1 for a speed, else one per action)."""
        return int(self.weights[-1].shape[0])

    def logits(self, obs: np.ndarray) -> np.ndarray:
        """The last layer's values ``(B, n_out)`` (float64) for observations ``(B, obs_dim)``."""
        h = np.asarray(obs, dtype=np.float32).astype(np.float64)
        last = len(self._layers64) - 1
        for i, (w, b) in enumerate(self._layers64):
            h = h @ w.T + b
            if i < last:
                h = np.tanh(h) if self.activation == "tanh" else np.maximum(h, 0.0)
        return h

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The greedy action index ``(B,)``: the argmax of the logits."""
        return np.argmax(self.logits(obs), axis=-1)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Advised speeds ``(B,)`` [m/s] for observations ``(B, obs_dim)``."""
        if self.output not in ADVICE_OUTPUTS:
            raise ValueError(f"output={self.output!r} gives a residual's action, not speeds; "
                             f"allowed for advice: {list(ADVICE_OUTPUTS)}")
        if self.output == "argmax":
            return np.asarray(self.advice_levels_mps, dtype=np.float64)[self.act(obs)]
        return self.logits(obs)[:, 0]


def mlp_from_layers(layers: Sequence[tuple[np.ndarray, np.ndarray]], **kwargs) -> MLP:
    """An MLP from ``[(weight (out, in), bias (out,)), ...]``, rounded to float32."""
    levels = kwargs.pop("advice_levels_mps", None)
    return MLP(weights=tuple(np.asarray(w, np.float32) for w, _ in layers),
               biases=tuple(np.asarray(b, np.float32) for _, b in layers),
               advice_levels_mps=None if levels is None else np.asarray(levels, np.float32),
               **kwargs)


# ---------------------------------------------------------------------------- files
def save_safetensors(path: str | Path, tensors: dict[str, np.ndarray],
                     metadata: dict[str, str] | None = None) -> Path:
    """Write ``tensors`` (numpy arrays) as a safetensors file, with string ``metadata``.

    The same tensors and metadata give the same bytes: safetensors writes its JSON header
    in a per-process random key order (a hash map), so the header is written again with
    sorted keys, at the same length (the data offsets do not move). A policy trained again
    to the same numbers is then the same file, which a checksum or ``git diff`` shows."""
    import json

    from safetensors.numpy import save

    blob = save({k: np.ascontiguousarray(v) for k, v in tensors.items()},
                metadata=dict(metadata) if metadata else None)
    n = int.from_bytes(blob[:8], "little")
    header = json.dumps(json.loads(blob[8:8 + n]), sort_keys=True, separators=(",", ":"),
                        ensure_ascii=False).encode()
    if len(header) > n:  # safetensors' header is compact JSON padded with spaces
        raise RuntimeError(f"safetensors header of {len(header)} bytes does not fit {n}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(blob[:8] + header.ljust(n) + blob[8 + n:])
    return path


#: The first bytes of the files a model is often saved as instead: a pickle (protocol 2-5:
#: ``pickle.dump``, an old torch ``.pt``) and a zip (``torch.save``, an SB3 ``model.zip``,
#: pickles inside). A file that safetensors cannot read and that starts so is said to look
#: like one (it is never unpickled).
_LOOKS_LIKE = (((b"\x80\x02", b"\x80\x03", b"\x80\x04", b"\x80\x05"),
                "a pickle (a renamed .pkl or .pt?)"),
               ((b"PK\x03\x04",), "a zip archive (torch.save or an SB3 model.zip, pickles "
                                  "inside)"))


def load_safetensors(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """``(tensors, metadata)`` of a safetensors file, as numpy arrays (no pickle, no torch);
    ``ValueError`` naming the file and why it is none: missing, unreadable, or a pickle or
    zip renamed (recognised by its first bytes; never unpickled)."""
    from safetensors import safe_open

    path = Path(path)
    try:
        with safe_open(str(path), framework="numpy") as f:
            return {k: f.get_tensor(k) for k in f.keys()}, dict(f.metadata() or {})
    except Exception as err:  # safetensors raises its own error types
        why = str(err)
        try:
            with open(path, "rb") as f:
                head = f.read(4)
            why = next((f"its first bytes are those of {what}" for magic, what in _LOOKS_LIKE
                        if head.startswith(magic)), why)
        except OSError:
            pass
        raise ValueError(f"{str(path)!r} is not a readable safetensors file: {why}; allowed: "
                         "a safetensors file (safetensors.numpy.save_file, or "
                         "carp-bench export-sb3 for an SB3 model)") from None


def save_mlp(mlp: MLP, path: str | Path) -> Path:
    """Write ``mlp`` in the layout above (float32)."""
    tensors = {}
    for i, (w, b) in enumerate(zip(mlp.weights, mlp.biases)):
        tensors[f"layers.{i}.weight"] = np.ascontiguousarray(w, dtype=np.float32)
        tensors[f"layers.{i}.bias"] = np.ascontiguousarray(b, dtype=np.float32)
    if mlp.output == "argmax":
        tensors["advice_levels_mps"] = np.asarray(mlp.advice_levels_mps, dtype=np.float32)
    return save_safetensors(path, tensors, {"format": FORMAT, "activation": mlp.activation,
                                            "output": mlp.output})


def _legacy_layout(tensors: dict[str, np.ndarray], meta: dict[str, str]):
    """The old ``pi.{i}`` tensors (tanh, logits) renamed to ``layers.{i}``; else None."""
    if "layers.0.weight" in tensors or "pi.0.weight" not in tensors:
        return None
    renamed = {("layers." + k[3:] if k.startswith("pi.") else k): v for k, v in tensors.items()}
    return renamed, {**meta, "activation": "tanh", "output": "logits"}


def load_mlp(path: str | Path, activation: str | None = None,
             output: str | None = None) -> MLP:
    """Read an MLP in the layout above (or the legacy one); ``ValueError`` says what is
    wrong. ``activation`` / ``output``, when given (a manifest's), must agree with the
    file's metadata, and stand in for it where the file has none."""
    path = Path(path)
    tensors, meta = load_safetensors(path)
    tensors, meta = _legacy_layout(tensors, meta) or (tensors, meta)
    for key, given in (("activation", activation), ("output", output)):
        if given is not None and meta.get(key, given) != given:
            raise ValueError(f"{key}={given!r} in the manifest but {meta[key]!r} in {path.name}")
    activation = activation or meta.get("activation", "tanh")
    output = output or meta.get("output", "speed_mps")
    n = 0
    while f"layers.{n}.weight" in tensors:
        n += 1
    if n == 0:
        raise ValueError(f"{path.name} has no 'layers.0.weight'; allowed layout: layers.{{i}}."
                         "weight (out, in), layers.{i}.bias (out,) (see carp_bench/mlp.py)")
    expected = {f"layers.{i}.{p}" for i in range(n) for p in ("weight", "bias")}
    if output == "argmax":
        expected.add("advice_levels_mps")
    for key, t in tensors.items():
        if t.dtype not in (np.float32, np.float64):
            raise ValueError(f"{path.name}: tensor {key!r} has dtype {t.dtype}; allowed: float32 "
                             "(float64 is converted to float32)")
    missing, extra = expected - set(tensors), set(tensors) - expected
    if missing or extra:
        raise ValueError(f"{path.name}: missing tensors {sorted(missing)}, unexpected "
                         f"{sorted(extra)[:10]}" + (f" and {len(extra) - 10} more" if len(extra) > 10 else ""))
    return mlp_from_layers([(tensors[f"layers.{i}.weight"], tensors[f"layers.{i}.bias"])
                            for i in range(n)], activation=activation, output=output,
                           advice_levels_mps=tensors.get("advice_levels_mps"))


# ---------------------------------------------------------------------------- SB3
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


def mlp_from_sb3(model, advice_levels_mps: Sequence[float] | None = None,
                 box_output: str = "speed_mps") -> MLP:
    """The deterministic policy of an SB3 model as an :class:`MLP`.

    Supported: on-policy actor-critics (PPO, A2C, TRPO from sb3-contrib) and DQN with an
    MLP on a flat ``Box`` observation. A ``Discrete(n)`` action becomes ``output="argmax"``
    with ``advice_levels_mps`` (the speed [m/s] of each action) when they are given, else
    ``output="logits"`` (the action is an index the caller maps, as a residual's offset);
    a ``Box(low, high, (1,))`` action becomes ``output=box_output``: ``speed_mps`` (an
    advised speed) or ``offset`` (a residual's offset, ``Box(-n, n, (1,))``). Observation
    normalisation (``VecNormalize``) is not part of the model and is not exported.
    """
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
        head_layers, acts = _linears(policy.q_net.q_net, activation_of)
    else:
        body_layers, acts = _linears(policy.mlp_extractor.policy_net, activation_of)
        head_layers = body_layers + [policy.action_net]
    if len(acts) > 1:
        raise ValueError(f"mixed activations {sorted(acts)} cannot be exported")
    activation = acts.pop() if acts else "tanh"
    layers = [(m.weight.detach().cpu().numpy(), m.bias.detach().cpu().numpy()) for m in head_layers]
    space = model.action_space
    if isinstance(space, spaces.Discrete):
        if advice_levels_mps is None:
            return mlp_from_layers(layers, activation=activation, output="logits")
        return mlp_from_layers(layers, activation=activation, output="argmax",
                               advice_levels_mps=advice_levels_mps)
    if isinstance(space, spaces.Box) and space.shape == (1,):
        if getattr(policy, "squash_output", False):
            raise ValueError("squashed (tanh) outputs cannot be exported as a speed")
        if advice_levels_mps is not None:
            raise ValueError("advice_levels_mps is for a Discrete action space; this one is "
                             f"{space}")
        if box_output not in ("speed_mps", "offset"):
            raise ValueError(f"box_output={box_output!r} is invalid; allowed: ['speed_mps', 'offset']")
        return mlp_from_layers(layers, activation=activation, output=box_output)
    raise ValueError(f"action space {space} cannot be exported; allowed: Discrete(n) advice "
                     "levels or Box(0, max_advice, (1,))")


# ---------------------------------------------------------------------------- ONNX
def mlp_to_onnx(mlp: MLP, path: str | Path, opset: int = 17) -> Path:
    """Write ``mlp`` as an ONNX graph: ``obs (batch, obs_dim) -> advice_mps (batch,)``
    (float32 maths, as onnxruntime runs it)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    if mlp.output not in ADVICE_OUTPUTS:
        raise ValueError(f"output={mlp.output!r} advises no speed; allowed: {list(ADVICE_OUTPUTS)}")
    nodes, inits = [], []
    h = "obs"
    last = len(mlp.weights) - 1
    for i, (w, b) in enumerate(zip(mlp.weights, mlp.biases)):
        inits += [numpy_helper.from_array(np.asarray(w.T, dtype=np.float32), f"W{i}"),
                  numpy_helper.from_array(np.asarray(b, dtype=np.float32), f"b{i}")]
        nodes.append(helper.make_node("Gemm", [h, f"W{i}", f"b{i}"], [f"z{i}"]))
        h = f"z{i}"
        if i < last:
            nodes.append(helper.make_node("Tanh" if mlp.activation == "tanh" else "Relu",
                                          [h], [f"h{i}"]))
            h = f"h{i}"
    if mlp.output == "argmax":
        inits.append(numpy_helper.from_array(np.asarray(mlp.advice_levels_mps, dtype=np.float32),
                                             "levels"))
        nodes += [helper.make_node("ArgMax", [h], ["index"], axis=1, keepdims=0),
                  helper.make_node("Gather", ["levels", "index"], ["advice_mps"], axis=0)]
    else:
        inits.append(numpy_helper.from_array(np.array([1], dtype=np.int64), "axis1"))
        nodes.append(helper.make_node("Squeeze", [h, "axis1"], ["advice_mps"]))
    graph = helper.make_graph(
        nodes, "carp_bench_mlp_advisor",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", mlp.obs_dim])],
        [helper.make_tensor_value_info("advice_mps", TensorProto.FLOAT, ["batch"])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)],
                              producer_name="carp-bench")
    onnx.checker.check_model(model)
    path = Path(path)
    onnx.save(model, str(path))
    return path
