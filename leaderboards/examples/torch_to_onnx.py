"""A torch advisor -> an ONNX submission for carp-bench, end to end.

    python leaderboards/examples/torch_to_onnx.py my-advisor          # writes my-advisor/
    carp-bench submit my-advisor --episodes 5 --hold-steps 50          # a trial run, not ranked
    carp-bench submit my-advisor                                       # the full protocol

The network here is small and fitted in a second to a hand rule (advise the leader's
speed, at most 7.5 m/s), so the example runs anywhere; put your trained network in its
place. What it shows is the contract (SUBMITTING.md):

* input: float32 observations ``(B, 3)``: ``(v_ego / 35 m/s, v_leader / 35 m/s,
  gap / 654 m)`` on carp/Ring-v0, each clipped to [0, 1]; ``B`` varies from call to
  call, so the batch dimension must be dynamic;
* output: the advised speed in m/s, float32, ``(B,)`` or ``(B, 1)``.

Exporters (torch 2.13): ``--exporter dynamo`` is torch's default ``torch.onnx.export``
(the ``torch.export``-based one), which needs the ``onnxscript`` package (in
``pip install "carp-bench[leaderboard]"``); ``--exporter legacy`` passes
``dynamo=False`` (the TorchScript exporter: no extra package, a DeprecationWarning).
``auto`` (the default) takes dynamo when onnxscript is installed, else legacy.
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np
import torch

V_MAX_MPS = 35.0  # carp/Ring-v0's speed normaliser (Scenario.v_max_mps)


class Advisor(torch.nn.Module):
    """observations (B, 3) in [0, 1] -> advised speed (B,) [m/s], in [0, 35]."""

    def __init__(self, hidden: int = 16) -> None:
        super().__init__()
        self.body = torch.nn.Sequential(torch.nn.Linear(3, hidden), torch.nn.Tanh(),
                                        torch.nn.Linear(hidden, 1))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return V_MAX_MPS * torch.sigmoid(self.body(obs)).squeeze(-1)


def fit(model: Advisor, steps: int = 300, seed: int = 0) -> Advisor:
    """Fit ``model`` to "advise the leader's speed, at most 7.5 m/s" (a stand-in for your
    training)."""
    torch.manual_seed(seed)
    # One thread: on a network this small, more only wait on each other (300 steps take
    # about a second on one thread, and ten times that on two threads of a busy 2-core
    # machine).
    torch.set_num_threads(1)
    obs = torch.rand(2048, 3)
    target = torch.clamp(obs[:, 1] * V_MAX_MPS, max=7.5)
    opt = torch.optim.Adam(model.parameters(), lr=0.02)
    for _ in range(steps):
        opt.zero_grad()
        loss = torch.nn.functional.mse_loss(model(obs), target)
        loss.backward()
        opt.step()
    return model.eval()


def export_onnx(model: torch.nn.Module, path: Path, exporter: str = "auto") -> str:
    """Write ``model`` as ONNX with a dynamic batch dimension; return the exporter used."""
    if exporter == "auto":
        try:
            import onnxscript  # noqa: F401
            exporter = "dynamo"
        except ImportError:
            exporter = "legacy"
    example = torch.zeros(4, 3, dtype=torch.float32)
    if exporter == "dynamo":  # needs onnxscript
        torch.onnx.export(model, (example,), str(path), input_names=["obs"],
                          output_names=["advice_mps"],
                          dynamic_shapes=({0: torch.export.Dim("batch")},),
                          external_data=False)  # one file: the weights inside the .onnx
    elif exporter == "legacy":  # the TorchScript exporter: no extra package
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(model, (example,), str(path), input_names=["obs"],
                              output_names=["advice_mps"],
                              dynamic_axes={"obs": {0: "batch"}, "advice_mps": {0: "batch"}},
                              dynamo=False)
    else:
        raise ValueError(f"exporter={exporter!r} is invalid; allowed: 'auto', 'dynamo', 'legacy'")
    return exporter


def check_onnx(model: torch.nn.Module, path: Path) -> None:
    """The ONNX graph advises what the torch model does, at several batch sizes."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for batch in (1, 7, 25):
        obs = np.random.default_rng(batch).random((batch, 3), dtype=np.float32)
        got = session.run(None, {"obs": obs})[0]
        want = model(torch.from_numpy(obs)).detach().numpy()
        assert got.shape in ((batch,), (batch, 1)), got.shape
        np.testing.assert_allclose(got.reshape(batch), want, rtol=1e-4, atol=1e-4)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path, help="the submission directory to write")
    parser.add_argument("--name", default="torch-onnx-example")
    parser.add_argument("--exporter", choices=("auto", "dynamo", "legacy"), default="auto")
    args = parser.parse_args(argv)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    model = fit(Advisor())
    used = export_onnx(model, args.out_dir / "policy.onnx", args.exporter)
    check_onnx(model, args.out_dir / "policy.onnx")
    manifest = {
        "name": args.name,
        "authors": ["Ada Lovelace"],
        "contact": "ada@example.org",
        "scenario": "carp/Ring-v0",
        "hold_steps": [50, 70, 100],
        "kind": "onnx",
        "policy": {"file": "policy.onnx"},
        "description": "A small torch MLP exported to ONNX (the SUBMITTING.md example).",
    }
    (args.out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print(f"wrote {args.out_dir / 'policy.onnx'} (exporter: {used}) and "
          f"{args.out_dir / 'manifest.json'}; score it with `carp-bench submit {args.out_dir}`")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
