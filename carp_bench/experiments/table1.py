"""The paper's Table 1: every baseline at every hold length, beside the paper's figures.

:func:`reproduce_table1` scores the shipped baselines (and the references) on
``carp/Ring-v0`` with :func:`carp_bench.evaluation.evaluate`; :data:`PAPER_TABLE1` holds
the paper's figures (SPEC section 7); :func:`write_readmes` writes each shipped baseline's
README with its scores. ``carp-bench reproduce table1`` runs it.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from carp_bench.tables import format_table, markdown_table

__all__ = ["PAPER_TABLE1", "TABLE1_POLICIES", "HOLDS", "reproduce_table1", "claims",
           "format_table1", "write_readmes"]

#: SPEC section 7 (the paper's Table 1): (CF, mu, sigma) as (mean, std) per hold length.
PAPER_TABLE1: dict[str, dict[int, tuple[tuple[float, float], ...]]] = {
    "osl": {d: ((6.50, 1.98), (6.54, 2.21), (1.59, 1.20)) for d in (50, 70, 100)},
    "pcp": {50: ((6.83, 2.28), (7.29, 1.33), (3.06, 1.02)),
            70: ((6.56, 1.72), (6.98, 1.76), (2.25, 1.15)),
            100: ((6.00, 2.26), (6.39, 2.32), (2.36, 1.34))},
    "ta-rp": {50: ((7.34, 0.56), (7.79, 0.56), (3.09, 0.79)),
              70: ((6.63, 1.28), (7.05, 1.23), (2.69, 0.81)),
              100: ((7.36, 0.64), (7.72, 0.71), (2.67, 1.13))},
    "rp": {50: ((7.42, 0.34), (7.86, 0.31), (3.26, 0.85)),
           70: ((7.31, 0.59), (7.71, 0.62), (2.80, 0.93)),
           100: ((7.27, 0.73), (7.62, 0.83), (2.75, 1.33))},
    "perp": {50: ((7.27, 0.66), (7.70, 0.65), (3.10, 0.91)),
             70: ((7.15, 0.91), (7.55, 0.95), (2.83, 1.07)),
             100: ((7.36, 0.44), (7.80, 0.50), (3.16, 1.04))},
}
#: Rows of our Table 1: the paper's, then the references of SPEC section 10 (``idm``,
#: ``oracle-offset``, which observes the true traits, and the no-trait ``adaptive-offset``)
#: and the model-based advisors.
TABLE1_POLICIES = ("osl", "pcp", "ta-rp", "rp", "perp", "idm", "oracle-offset",
                   "adaptive-offset", "followerstopper", "pi-saturation")
HOLDS = (50, 70, 100)


def _pm(mean: float, std: float) -> str:
    return f"{mean:.2f} ± {std:.2f}"


def reproduce_table1(episodes: int = 100, seed: int = 0, holds=HOLDS,
                     policies=TABLE1_POLICIES, progress: bool = True) -> dict:
    """Score every baseline at each hold length; ``{policy: {delta: summary}}`` plus the
    timing of each evaluation."""
    from carp_bench.evaluation import evaluate
    from carp_bench.policies import make_policy
    from carp_bench.scenarios import get_scenario

    scenario = get_scenario("carp/Ring-v0")
    out: dict = {}
    for name in policies:
        for d in holds:
            t = time.time()
            res = evaluate(make_policy(name, scenario, d), scenario, d, episodes, seed,
                           progress=progress)
            s = res.summary
            out.setdefault(name, {})[d] = {k: s[k] for k in ("cf", "mu", "sigma")}
            out[name][d]["seconds"] = time.time() - t
    return out


def claims(ours: dict, holds=HOLDS) -> list[dict]:
    """The paper's claims checked on our table: RP beats PCP by at least 8 % CF with a
    smaller spread, and beats OSL."""
    rows = []
    for d in holds:
        rp, pcp, osl = ours["rp"][d]["cf"], ours["pcp"][d]["cf"], ours["osl"][d]["cf"]
        gain = (rp["mean"] - pcp["mean"]) / abs(pcp["mean"]) * 100
        rows.append({"hold": d, "rp_vs_pcp_pct": gain, "rp_gain_ok": gain >= 8.0,
                     "rp_std": rp["std"], "pcp_std": pcp["std"],
                     "spread_ok": rp["std"] < pcp["std"],
                     "rp_vs_osl": rp["mean"] - osl["mean"], "osl_ok": rp["mean"] > osl["mean"]})
    return rows


def format_table1(ours: dict, holds=HOLDS, markdown: bool = False) -> str:
    rows = []
    for name, per_hold in ours.items():
        for d in holds:
            s = per_hold[d]
            row = {"policy": name, "hold": str(d),
                   "cf": _pm(s["cf"]["mean"], s["cf"]["std"]),
                   "mu": _pm(s["mu"]["mean"], s["mu"]["std"]),
                   "sigma": _pm(s["sigma"]["mean"], s["sigma"]["std"])}
            paper = PAPER_TABLE1.get(name, {}).get(d)
            row["paper"] = (" / ".join(_pm(*x) for x in paper) if paper else "-")
            rows.append(row)
    cols = [("policy", "policy"), ("hold", "δ"), ("cf", "CF (ours)"), ("mu", "μ (ours)"),
            ("sigma", "σ (ours)"), ("paper", "paper CF / μ / σ")]
    return markdown_table(rows, cols) if markdown else format_table(rows, cols)


_DESCRIPTIONS = {
    "pcp": ("Piecewise-constant policy (PCP)",
            "TRPO on R_PC = v_ego with an ideal driver (follows advice at once), Discrete(36) "
            "speeds 0..35 m/s, MLP 2x64 tanh, started at the OSL speed; the best of seeds 0 "
            "and 1 on 20 validation episodes (sampled traits) is shipped.",
            "carp-bench train pcp --hold-steps {d} --seeds 0 1 --updates 40 --ship"),
    "rp": ("Residual policy (RP)",
           "TRPO on R_RP over the frozen shipped PCP of the same hold length, simulated driver "
           "with sampled traits; observation (PC state, a_PC / v_max); Discrete(21) offsets "
           "-10..+10 m/s; advice clip(a_PC + offset, 0, 35); SB3's default (near-uniform) "
           "initial policy.",
           "carp-bench train rp --hold-steps {d} --seed 0 --updates 100 --ship"),
    "ta-rp": ("Trait-aware residual policy (TA-RP)",
              "As RP, and it also observes the driver's true traits (reaction time / 6 s, "
              "(offset + 7.5) / 15): an oracle.",
              "carp-bench train ta-rp --hold-steps {d} --seed 0 --updates 100 --ship"),
    "perp": ("Personalised residual policy (PeRP)",
             "As RP, and it also observes the latent means of the two shipped DTI encoders "
             "(dti-reaction, dti-offset) over the last 8 hold-boundary observations.",
             "carp-bench train perp --hold-steps {d} --seed 0 --updates 100 --ship"),
    "dti-reaction": ("Driver Trait Inference, reaction time",
                     "LSTM VAE (hidden 32, latent 2) on windows of 8 hold-boundary features "
                     "(PC state, previous advice) of drivers under the shipped PCP's advice; "
                     "reaction time varies (2..6 s, equal counts), offset fixed at 0.",
                     "carp-bench train dti --trait reaction --hold-steps {d} --ship"),
    "dti-offset": ("Driver Trait Inference, intentional offset",
                   "As dti-reaction, with the offset varying (-7.5..7.5 m/s, equal counts) "
                   "and the reaction time fixed at 4 s.",
                   "carp-bench train dti --trait offset --hold-steps {d} --ship"),
}


def write_readmes(ours: dict, holds=HOLDS, episodes: int = 100, seed: int = 0) -> list[Path]:
    """A README per shipped baseline (what it is, how it was trained, its scores)."""
    from carp_bench.baselines import baseline_dir

    written = []
    for name, (title, what, command) in _DESCRIPTIONS.items():
        root = baseline_dir(name, holds[0]).parent
        lines = [f"# {name}: {title}", "", what, "",
                 "Weights: `d<δ>/policy.safetensors` (numpy-loadable, no pickles); config and "
                 "training record: `d<δ>/config.json`.", "", "## Training", "",
                 "| δ | command | wall time (2 shared cores) |", "|---|---|---|"]
        for d in holds:
            cfg_path = baseline_dir(name, d) / "config.json"
            secs = json.loads(cfg_path.read_text()).get("train_seconds") if cfg_path.is_file() else None
            lines.append(f"| {d} | `{command.format(d=d)}` | "
                         f"{'-' if secs is None else f'{secs / 60:.1f} min'} |")
        if name in ours:
            lines += ["", f"## Scores on carp/Ring-v0 ({episodes} episodes, run seed {seed}, "
                      "sampled traits; `carp-bench reproduce table1`)", "",
                      "| δ | CF | μ [m/s] | σ [m/s] | paper CF / μ / σ |", "|---|---|---|---|---|"]
            for d in holds:
                s = ours[name][d]
                paper = PAPER_TABLE1.get(name, {}).get(d)
                lines.append(f"| {d} | {_pm(s['cf']['mean'], s['cf']['std'])} | "
                             f"{_pm(s['mu']['mean'], s['mu']['std'])} | "
                             f"{_pm(s['sigma']['mean'], s['sigma']['std'])} | "
                             f"{' / '.join(_pm(*x) for x in paper) if paper else '-'} |")
        if name.startswith("dti-"):
            lines += ["", "## Held-out trait classification from the 2-D latent", "",
                      "| δ | nearest centroid | logistic regression | chance | test windows |",
                      "|---|---|---|---|---|"]
            for d in holds:
                cfg_path = baseline_dir(name, d) / "config.json"
                if cfg_path.is_file():
                    a = json.loads(cfg_path.read_text())["accuracy"]
                    lines.append(f"| {d} | {a['nearest_centroid']:.3f} | "
                                 f"{a['logistic_regression']:.3f} | {a['chance']:.3f} | "
                                 f"{a['test_windows']} |")
        root.mkdir(parents=True, exist_ok=True)
        (root / "README.md").write_text("\n".join(lines) + "\n")
        written.append(root / "README.md")
    return written
