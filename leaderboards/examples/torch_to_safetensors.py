"""A torch MLP -> a safetensors submission for carp-bench (no ONNX needed).

    python leaderboards/examples/torch_to_safetensors.py my-mlp
    carp-bench submit my-mlp --episodes 5 --hold-steps 50

The safetensors kind is an MLP as numbers (carp_bench/mlp.py, SUBMITTING.md):
tensors ``layers.{i}.weight`` ``(out, in)`` and ``layers.{i}.bias`` ``(out,)``, float32
(float64 is converted to float32 on load); ``tanh`` or ``relu`` between layers, the last
layer linear; ``output = "speed_mps"`` (one unit: the advised speed in m/s) or
``"argmax"`` (one unit per advice level, with ``advice_levels_mps`` the speed of each).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from safetensors.torch import save_file


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--name", default="torch-safetensors-example")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    # Your trained network: Linear layers with tanh between them, the last one linear with
    # one output, the advised speed in m/s (here: untrained, its bias set to 7.5 m/s).
    net = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    with torch.no_grad():
        net[2].weight.mul_(0.1)
        net[2].bias.fill_(7.5)
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    tensors = {}
    for i, layer in enumerate(linears):
        tensors[f"layers.{i}.weight"] = layer.weight.detach().float().contiguous()
        tensors[f"layers.{i}.bias"] = layer.bias.detach().float().contiguous()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(args.out_dir / "policy.safetensors"),
              metadata={"activation": "tanh", "output": "speed_mps"})
    manifest = {
        "name": args.name, "authors": ["Ada Lovelace"], "contact": "ada@example.org",
        "scenario": "carp/Ring-v0", "hold_steps": [50, 70, 100], "kind": "safetensors",
        "policy": {"file": "policy.safetensors", "activation": "tanh", "output": "speed_mps"},
    }
    (args.out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print(f"wrote {args.out_dir}; score it with `carp-bench submit {args.out_dir}`")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
