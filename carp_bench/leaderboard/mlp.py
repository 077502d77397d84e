"""The safe policy formats: an MLP as numbers, written as safetensors or as ONNX.

**safetensors MLP** (kind ``safetensors``). Tensors, float32 (float64 is accepted and
converted to float32 on load: the forward pass runs in float32, so float64 adds size, not
precision; any other dtype is refused):

* ``layers.{i}.weight`` of shape ``(out_i, in_i)`` and ``layers.{i}.bias`` ``(out_i,)``
  for ``i = 0 .. L-1``; ``in_0`` is the observation size (3, or 5 when the manifest says
  ``observe_traits``) and ``in_{i+1} = out_i``;
* with ``output = "argmax"``: ``advice_levels_mps`` ``(out_{L-1},)``, the speed [m/s]
  advised for each output unit.

The forward pass is ``h = act(W_i h + b_i)`` for every layer but the last, which is
linear. ``activation`` is ``tanh`` or ``relu``. ``output`` is ``speed_mps`` (the last
layer has one unit: the advised speed [m/s]) or ``argmax`` (the advised speed is
``advice_levels_mps[argmax(logits)]``). ``activation`` and ``output`` are stored in the
file's metadata and may be repeated in the manifest (they must then agree).

**ONNX** (kind ``onnx``). One float32 input ``(batch, obs_dim)``; the first output is the
advised speed [m/s], shape ``(batch,)`` or ``(batch, 1)``. Any graph onnxruntime runs on
CPU is accepted; :func:`mlp_to_onnx` writes the MLP above as one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["MLP", "ACTIVATIONS", "OUTPUTS", "save_safetensors", "load_safetensors", "mlp_from_layers",
           "mlp_to_onnx"]

ACTIVATIONS = ("tanh", "relu")
OUTPUTS = ("speed_mps", "argmax")


@dataclass(frozen=True)
class MLP:
    """Weights ``(out, in)``, biases, activation and output head of an advisor MLP."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activation: str = "tanh"
    output: str = "speed_mps"
    advice_levels_mps: np.ndarray | None = None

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
        n_out = self.weights[-1].shape[0]
        if self.output == "speed_mps" and n_out != 1:
            raise ValueError(f"output='speed_mps' needs 1 output unit, the last layer has {n_out}")
        if self.output == "argmax":
            levels = self.advice_levels_mps
            if levels is None or np.shape(levels) != (n_out,):
                raise ValueError(f"output='argmax' needs advice_levels_mps of shape ({n_out},)")

    @property
    def obs_dim(self) -> int:
        return int(self.weights[0].shape[1])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Advised speeds ``(B,)`` [m/s] for observations ``(B, obs_dim)`` (float32 maths)."""
        h = np.asarray(obs, dtype=np.float32)
        act = np.tanh if self.activation == "tanh" else (lambda z: np.maximum(z, 0, dtype=np.float32))
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ w.T + b
            if i < last:
                h = act(h)
        if self.output == "argmax":
            return np.asarray(self.advice_levels_mps, dtype=np.float64)[np.argmax(h, axis=1)]
        return h[:, 0].astype(np.float64)


def save_safetensors(mlp: MLP, path: str | Path) -> Path:
    """Write ``mlp`` in the documented safetensors layout."""
    from safetensors.numpy import save_file

    tensors = {}
    for i, (w, b) in enumerate(zip(mlp.weights, mlp.biases)):
        tensors[f"layers.{i}.weight"] = np.ascontiguousarray(w, dtype=np.float32)
        tensors[f"layers.{i}.bias"] = np.ascontiguousarray(b, dtype=np.float32)
    if mlp.output == "argmax":
        tensors["advice_levels_mps"] = np.asarray(mlp.advice_levels_mps, dtype=np.float32)
    path = Path(path)
    save_file(tensors, str(path), metadata={"format": "carp-bench-mlp/1",
                                            "activation": mlp.activation, "output": mlp.output})
    return path


def load_safetensors(path: str | Path, activation: str | None = None,
                     output: str | None = None) -> MLP:
    """Read an MLP in the documented layout; ``ValueError`` says what is wrong."""
    from safetensors import safe_open

    path = Path(path)
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as err:  # safetensors raises its own error types
        raise ValueError(f"{path.name} is not a readable safetensors file: {err}") from None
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
                         "weight (out, in), layers.{i}.bias (out,) (see carp_bench/leaderboard/mlp.py)")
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
    f32 = lambda a: np.asarray(a, dtype=np.float32)  # noqa: E731
    return MLP(weights=tuple(f32(tensors[f"layers.{i}.weight"]) for i in range(n)),
               biases=tuple(f32(tensors[f"layers.{i}.bias"]) for i in range(n)),
               activation=activation, output=output,
               advice_levels_mps=(f32(tensors["advice_levels_mps"]) if output == "argmax" else None))


def mlp_to_onnx(mlp: MLP, path: str | Path, opset: int = 17) -> Path:
    """Write ``mlp`` as an ONNX graph: ``obs (batch, obs_dim) -> advice_mps (batch,)``."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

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


def mlp_from_layers(layers: Sequence[tuple[np.ndarray, np.ndarray]], **kwargs) -> MLP:
    """An MLP from ``[(weight (out, in), bias (out,)), ...]``."""
    return MLP(weights=tuple(np.asarray(w, np.float32) for w, _ in layers),
               biases=tuple(np.asarray(b, np.float32) for _, b in layers), **kwargs)
