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
from typing import Sequence

from carp_bench.tables import format_table, markdown_table

__all__ = ["PAPER_TABLE1", "PAPER_CF_BY_OFFSET", "TABLE1_POLICIES", "HOLDS",
           "reproduce_table1", "claims", "format_table1", "write_readmes", "cf_by_offset",
           "format_cf_by_offset"]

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
#: The paper's CF by intentional offset (its per-intent table in the appendix), mean ± std,
#: per policy -> offset [m/s] -> (δ = 50, 70, 100).
PAPER_CF_BY_OFFSET: dict[str, dict[float, tuple[tuple[float, float], ...]]] = {
    "pcp": {
        -7.5: ((3.34, 0.86), (1.73, 0.25), (1.04, 0.5)),
        -5.0: ((4.47, 0.38), (4.58, 0.23), (3.37, 0.31)),
        -2.5: ((6.8, 0.33), (7.04, 0.64), (5.7, 0.23)),
        0.0: ((7.45, 0.86), (6.95, 1.35), (7.5, 1.19)),
        2.5: ((7.61, 0.29), (7.59, 0.15), (7.72, 0.13)),
        5.0: ((7.5, 0.18), (7.43, 0.15), (7.62, 0.24)),
        7.5: ((7.4, 0.15), (7.52, 0.25), (7.49, 0.26)),
    },
    "ta-rp": {
        -7.5: ((5.68, 0.52), (3.78, 0.55), (5.75, 0.1)),
        -5.0: ((7.3, 0.14), (5.21, 0.66), (7.98, 0.17)),
        -2.5: ((7.49, 0.17), (6.48, 0.53), (7.64, 0.17)),
        0.0: ((7.63, 0.16), (7.1, 0.57), (7.23, 0.49)),
        2.5: ((7.6, 0.24), (7.71, 0.27), (7.69, 0.19)),
        5.0: ((7.57, 0.2), (7.47, 0.18), (7.54, 0.18)),
        7.5: ((7.46, 0.14), (7.62, 0.23), (7.53, 0.2)),
    },
    "rp": {
        -7.5: ((6.75, 0.23), (5.98, 0.35), (5.57, 0.21)),
        -5.0: ((7.6, 0.34), (7.56, 0.24), (7.75, 0.33)),
        -2.5: ((7.59, 0.26), (7.43, 0.39), (7.54, 0.34)),
        0.0: ((7.51, 0.34), (7.44, 0.17), (7.47, 0.37)),
        2.5: ((7.45, 0.21), (7.6, 0.24), (7.45, 0.18)),
        5.0: ((7.45, 0.17), (7.59, 0.25), (7.6, 0.29)),
        7.5: ((7.43, 0.19), (7.61, 0.21), (7.51, 0.22)),
    },
    "perp": {
        -7.5: ((5.71, 0.61), (4.63, 0.39), (6.41, 0.36)),
        -5.0: ((7.2, 0.31), (6.66, 0.48), (7.54, 0.46)),
        -2.5: ((7.69, 0.19), (7.6, 0.64), (7.54, 0.28)),
        0.0: ((7.48, 0.33), (7.22, 0.61), (7.47, 0.31)),
        2.5: ((7.53, 0.28), (7.45, 0.19), (7.47, 0.26)),
        5.0: ((7.55, 0.24), (7.55, 0.24), (7.54, 0.22)),
        7.5: ((7.52, 0.21), (7.52, 0.23), (7.53, 0.27)),
    },
}


#: Rows of our Table 1: the paper's, then the references of SPEC section 10 (``idm``,
#: ``oracle-offset``, which observes the true traits, and the no-trait ``adaptive-offset``)
#: and the model-based advisors.
TABLE1_POLICIES = ("osl", "pcp", "pcp-osl", "ta-rp", "rp", "perp", "idm", "oracle-offset",
                   "adaptive-offset", "followerstopper", "pi-saturation")
HOLDS = (50, 70, 100)


def _pm(mean: float, std: float) -> str:
    return f"{mean:.2f} ± {std:.2f}"


def reproduce_table1(episodes: int = 100, seed: int = 0, holds=HOLDS,
                     policies=TABLE1_POLICIES, progress: bool = True,
                     scenario: str = "carp/Ring-v0") -> dict:
    """Score every baseline at each hold length on ``scenario`` (the paper's ring,
    version 0, by default); ``{policy: {delta: summary}}`` plus the timing of each
    evaluation. On the numpy backend, the reference (as the committed
    ``baselines/table1.json`` was scored), whatever the default backend is."""
    from carp_bench.evaluation import evaluate
    from carp_bench.policies import make_policy
    from carp_bench.scenarios import get_scenario

    scenario = get_scenario(scenario)
    out: dict = {}
    for name in policies:
        for d in holds:
            t = time.time()
            res = evaluate(make_policy(name, scenario, d), scenario, d, episodes, seed,
                           backend="numpy", progress=progress)
            s = res.summary
            out.setdefault(name, {})[d] = {k: s[k] for k in ("cf", "mu", "sigma")}
            out[name][d]["seconds"] = time.time() - t
    return out


def claims(ours: dict, holds=HOLDS, pcp_name: str = "pcp") -> list[dict]:
    """The paper's claims checked on our table: RP beats PCP by at least 8 % CF with a
    smaller spread, and beats OSL. ``pcp_name``: the PCP compared with, ``pcp`` (the
    paper's recipe) or ``pcp-osl`` (the PCP our residuals sit on)."""
    rows = []
    for d in holds:
        rp, pcp, osl = ours["rp"][d]["cf"], ours[pcp_name][d]["cf"], ours["osl"][d]["cf"]
        gain = (rp["mean"] - pcp["mean"]) / abs(pcp["mean"]) * 100
        rows.append({"hold": d, "pcp": pcp_name, "rp_vs_pcp_pct": gain, "rp_gain_ok": gain >= 8.0,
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
    "pcp": ("Piecewise-constant policy (PCP), the paper's recipe",
            "TRPO on R_PC = v_ego with an ideal driver (follows advice at once), Discrete(36) "
            "speeds 0..35 m/s, MLP 2x64 tanh, from SB3's default (near-uniform) initial "
            "policy; the best of seeds 0-4 on 20 validation episodes (sampled traits) is "
            "shipped. It settles on one high constant advice (README: the PCP's advice).",
            "carp-bench train pcp --scenario {scenario} --hold-steps {d} --seeds 0 1 2 3 4 --updates 40 --backend numba{ship}"),
    "pcp-osl": ("Piecewise-constant policy started at the OSL speed (the residuals' base)",
                "As pcp, but the initial policy is a discretised Gaussian (std 2 m/s) around "
                "the scenario's OSL speed; the best of seeds 0 and 1 (carp/Ring-v0; 0, 1 and 2 on "
                "the rings shipped from a from-scratch run) is shipped. RP, TA-RP, "
                "PeRP and the DTI data are built on it (README: why the residuals sit on "
                "pcp-osl).",
                "carp-bench train pcp-osl --scenario {scenario} --hold-steps {d} --seeds {seeds} --updates 40 --backend numba{ship}"),
    "rp": ("Residual policy (RP)",
           "R_RP over the frozen shipped pcp-osl of the same hold length, simulated driver "
           "with sampled traits; observation (PC state, a_PC / v_max); the 21 offsets "
           "-10..+10 m/s; advice clip(a_PC + offset, 0, 35). Learner: PPO with gSDE "
           "exploration drawn once per episode (initial log std -0.5), one output rounded "
           "to the 21 offsets (ResidualConfig.action_head='offset'); the same number of "
           "advisor decisions at every hold length.",
           "carp-bench train rp --scenario {scenario} --hold-steps {d} --seed {seed} --updates {updates} --backend numba{ship}"),
    "ta-rp": ("Trait-aware residual policy (TA-RP)",
              "As RP, and it also observes the driver's true traits (reaction time / 6 s, "
              "(offset + 7.5) / 15): an oracle. Learner as RP's, initial log std -1; at "
              "delta = 70 and 100 it starts from its delta = 50 policy (a curriculum over "
              "hold lengths) and trains half the decisions.",
              "carp-bench train ta-rp --scenario {scenario} --hold-steps {d} --seed {seed} --updates {updates} --backend numba{ship}"),
    "perp": ("Personalised residual policy (PeRP)",
             "As RP, and it also observes the latent means of the two shipped DTI encoders "
             "(dti-reaction, dti-offset) over the last 8 hold-boundary observations. Learner "
             "as RP's, initial log std -1.5 at delta = 50 and 70, -1 at 100 (RESIDUAL_RECIPES).",
             "carp-bench train perp --scenario {scenario} --hold-steps {d} --seed {seed} --updates {updates} --backend numba{ship}"),
    "dti-reaction": ("Driver Trait Inference, reaction time",
                     "LSTM VAE (hidden 32, latent 2) on windows of 8 hold-boundary features "
                     "(PC state, previous advice) of drivers under the shipped pcp-osl's advice "
                     "plus a constant residual per episode drawn from -8..8 m/s "
                     "(DTIConfig.advice_residual_mps); "
                     "reaction time varies (2..6 s, equal counts), offset fixed at 0. The "
                     "latent's first coordinate is also fitted to the standardised true trait "
                     "(DTIConfig.beta_trait = 1; the paper's VAE is unsupervised).",
                     "carp-bench train dti --trait reaction --scenario {scenario} --hold-steps {d}{ship}"),
    "dti-offset": ("Driver Trait Inference, intentional offset",
                   "As dti-reaction, with the offset varying (-7.5..7.5 m/s, equal counts) "
                   "and the reaction time fixed at 4 s.",
                   "carp-bench train dti --trait offset --scenario {scenario} --hold-steps {d}{ship}"),
}


def _updates(config: dict) -> int | None:
    """The updates a shipped policy was trained for, from its ``config.json`` (an update is
    one episode on each ring)."""
    if "total_timesteps" not in config:
        return None
    from carp_bench.scenarios import get_scenario

    holds = config.get("n_steps") or get_scenario(
        config.get("scenario", "carp/Ring-v0")).holds(config["hold_steps"])
    return round(config["total_timesteps"] / (config["num_envs"] * holds))


def _start_from(config: dict) -> str:
    """The ``--start-from`` option of a run that started from another run's checkpoint,
    with the checkpoint named as ``carp-bench train`` writes it (``runs/<name>/d<δ>/...``)."""
    start = config.get("start_from")
    if not start:
        return ""
    return " --start-from " + "/".join(["runs", *Path(start).parts[-4:]])


def training_rows(name: str, command: str, holds, scenario: str,
                  pcp_osl_seeds: Sequence[int] | None = None) -> list[str]:
    """The rows of a shipped baseline's README "Training" table: per hold length the
    ``carp-bench train`` command (``command``, the :data:`_DESCRIPTIONS` template, filled
    from the weights' ``config.json``: the seed kept, the updates, ``--start-from``) on
    ``scenario``, and its wall time. ``--ship`` only for ``carp/Ring-v0``, the one road it
    ships to; another road's weights are shipped from a from-scratch run, whose
    ``pcp_osl_seeds`` (its budget's) ``pcp-osl`` lists (default: 0 and 1, carp/Ring-v0's)."""
    from carp_bench.baselines import baseline_dir

    seeds = " ".join(map(str, pcp_osl_seeds if pcp_osl_seeds is not None else (0, 1)))
    rows = []
    for d in holds:
        cfg_path = baseline_dir(name, d, scenario) / "config.json"
        config = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
        secs = config.get("train_seconds")
        run = command.format(d=d, updates=_updates(config), seed=config.get("seed", 0),
                             scenario=scenario, seeds=seeds,
                             ship=" --ship" if scenario == "carp/Ring-v0" else "")
        run += _start_from(config)
        rows.append(f"| {d} | `{run}` | {'-' if secs is None else f'{secs / 60:.1f} min'} |")
    return rows


def write_readmes(ours: dict, holds=HOLDS, episodes: int = 100, seed: int = 0,
                  scenario: str = "carp/Ring-v0",
                  pcp_osl_seeds: Sequence[int] | None = None) -> list[Path]:
    """A README per shipped baseline of ``scenario`` (what it is, how it was trained, its
    scores); ``pcp_osl_seeds``: see :func:`training_rows`."""
    from carp_bench.baselines import baseline_dir

    written = []
    for name, (title, what, command) in _DESCRIPTIONS.items():
        root = baseline_dir(name, holds[0], scenario).parent
        lines = [f"# {name}: {title}", "", what, "",
                 "Weights: `d<δ>/policy.safetensors` (numpy-loadable, no pickles); config and "
                 "training record: `d<δ>/config.json`.", "", "## Training", "",
                 "| δ | command | wall time (2 shared cores) |", "|---|---|---|"]
        lines += training_rows(name, command, holds, scenario, pcp_osl_seeds)
        if name in ours:
            lines += ["", f"## Scores on {scenario} ({episodes} episodes, run seed {seed}, "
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
                cfg_path = baseline_dir(name, d, scenario) / "config.json"
                if cfg_path.is_file():
                    a = json.loads(cfg_path.read_text())["accuracy"]
                    lines.append(f"| {d} | {a['nearest_centroid']:.3f} | "
                                 f"{a['logistic_regression']:.3f} | {a['chance']:.3f} | "
                                 f"{a['test_windows']} |")
        root.mkdir(parents=True, exist_ok=True)
        (root / "README.md").write_text("\n".join(lines) + "\n")
        written.append(root / "README.md")
    return written


def cf_by_offset(results: list[dict], holds=HOLDS, scenario: str = "carp/Ring-v0") -> dict:
    """``{policy: {delta: {offset: {"mean", "std", "episodes"}}}}``: CF per driver offset,
    from the per-trait aggregates of ``scenario``'s leaderboard results (one result per
    policy, e.g. :func:`carp_bench.leaderboard.render.load_results`; other scenarios'
    results, and those of its other boards such as the history board, are left out)."""
    from carp_bench.leaderboard.protocol import board_of

    out: dict = {}
    for r in results:
        if board_of(r) != scenario:
            continue
        name = r["submission"]["name"]
        for d in holds:
            entry = r["results"].get(str(d))
            if entry is None:
                continue
            rows = entry["aggregates"]["per_trait"]["offset_mps"]
            out.setdefault(name, {})[d] = {
                float(row["offset_mps"]): {"mean": row["cf"]["mean"], "std": row["cf"]["std"],
                                           "episodes": row["episodes"]}
                for row in rows if row.get("cf")}
    return out


def format_cf_by_offset(ours: dict, holds=HOLDS, policies=TABLE1_POLICIES) -> str:
    """A Markdown table per hold length: rows policies, columns offsets, cells our mean CF
    ± std and, where the paper has one, its figure in parentheses."""
    offsets = sorted({o for per in ours.values() for d in per.values() for o in d})
    parts = []
    for d in holds:
        rows = []
        for name in [p for p in policies if p in ours and d in ours[p]]:
            row = {"policy": name}
            paper = PAPER_CF_BY_OFFSET.get(name, {})
            for o in offsets:
                cell = ours[name][d].get(o)
                text = "–" if cell is None else f"{cell['mean']:.2f} ± {cell['std']:.2f}"
                if o in paper:
                    mean, _ = paper[o][holds.index(d)]
                    text += f" ({mean:.2f})"
                row[o] = text
            rows.append(row)
        columns = [("policy", f"δ = {d}: policy")] + [(o, f"{o:+g} m/s") for o in offsets]
        parts.append(markdown_table(rows, columns))
    return "\n\n".join(parts)
