"""``carp-bench train | plot | reproduce``: training, figures and the paper's Table 1.

    carp-bench train pcp --hold-steps 50 --seeds 0 1 --updates 60 --ship
    carp-bench train rp --hold-steps 50 --seed 0 --updates 80 --ship
    carp-bench train dti --trait offset --hold-steps 50 --ship
    carp-bench plot dti-latents --hold-steps 50 --out dti.png
    carp-bench reproduce table1 --episodes 100

Importing this module registers the subcommands (and, via :mod:`carp_bench.baselines`,
the learned and model-based policies); torch and SB3 are imported only when training.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from carp_bench import baselines as _baselines  # noqa: F401  (registers the policies)
from carp_bench.cli import format_table, register_subcommand

__all__ = ["PAPER_TABLE1", "reproduce_table1", "TABLE1_POLICIES"]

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
#: Rows of our Table 1: the paper's, then references and the model-based advisors.
TABLE1_POLICIES = ("osl", "pcp", "ta-rp", "rp", "perp", "idm", "followerstopper",
                   "pi-saturation")
HOLDS = (50, 70, 100)


# ---------------------------------------------------------------------------- train
def _configure_train(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=["pcp", "rp", "ta-rp", "perp", "dti"])
    p.add_argument("--hold-steps", type=int, default=50)
    p.add_argument("--seed", type=int, default=0, help="run seed (one run)")
    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="several seeds; the best on validation CF is kept (and shipped)")
    p.add_argument("--updates", type=int, default=None,
                   help="RL budget in updates of one episode per ring (sets total timesteps)")
    p.add_argument("--timesteps", type=int, default=None, help="RL budget in holds")
    p.add_argument("--num-envs", type=int, default=None, help="rings per batch (default 64)")
    p.add_argument("--algo", choices=["trpo", "ppo"], default=None)
    p.add_argument("--trait", choices=["reaction", "offset", "both"], default="both",
                   help="dti: which model(s)")
    p.add_argument("--epochs", type=int, default=None, help="dti: epochs")
    p.add_argument("--episodes-per-value", type=int, default=None, help="dti: dataset size")
    p.add_argument("--base", type=str, default=None,
                   help="folder of the base PCP (default: the shipped one of this delta)")
    p.add_argument("--run-dir", type=Path, default=Path("runs"),
                   help="checkpoints and logs (default runs/, gitignored)")
    p.add_argument("--resume", action="store_true", help="continue from the run's checkpoint")
    p.add_argument("--tensorboard", action="store_true", help="write TensorBoard logs")
    p.add_argument("--ship", action="store_true",
                   help="copy the result into the package's shipped baselines")
    p.add_argument("--no-progress", action="store_true")


def _run_train(args) -> int:
    from carp_bench.training.configs import DTIConfig, PCPConfig, ResidualConfig
    from carp_bench.training.rl import run_path, select_best, ship, train_rl

    if args.what == "dti":
        from carp_bench.training.dti import train_dti

        traits = ["reaction", "offset"] if args.trait == "both" else [args.trait]
        for trait in traits:
            kw = dict(trait=trait, hold_steps=args.hold_steps, seed=args.seed,
                      base_path=args.base)
            if args.epochs:
                kw["epochs"] = args.epochs
            if args.episodes_per_value:
                kw["episodes_per_value"] = args.episodes_per_value
            cfg = DTIConfig(**kw)
            out = args.run_dir / f"dti-{trait}" / f"d{args.hold_steps}" / f"seed{args.seed}"
            res = train_dti(cfg, out, progress=not args.no_progress)
            acc = res["accuracy"]
            print(f"dti-{trait} δ={args.hold_steps}: {res['train_seconds']:.0f} s; held-out "
                  f"accuracy nearest-centroid {acc['nearest_centroid']:.3f}, logistic "
                  f"{acc['logistic_regression']:.3f} (chance {acc['chance']:.3f}); {out}")
            if args.ship:
                import shutil

                dest = ship(out, f"dti-{trait}", args.hold_steps)
                shutil.copy2(out / "latents.safetensors", dest / "latents.safetensors")
                print(f"shipped to {dest}")
        return 0

    seeds = args.seeds or [args.seed]
    results = []
    for seed in seeds:
        kw = dict(hold_steps=args.hold_steps, seed=seed)
        if args.num_envs:
            kw["num_envs"] = args.num_envs
        if args.algo:
            kw["algo"] = args.algo
        if args.what == "pcp":
            cfg = PCPConfig(**kw)
        else:
            cfg = ResidualConfig(variant=args.what, base_path=args.base, **kw)
        holds = cfg.n_steps or -(-3000 // cfg.hold_steps)
        if args.updates:
            cfg.total_timesteps = args.updates * cfg.num_envs * holds
        if args.timesteps:
            cfg.total_timesteps = args.timesteps
        res = train_rl(cfg, args.run_dir, resume=args.resume, tensorboard=args.tensorboard,
                       progress=not args.no_progress)
        v = res["validation"]["cf"]
        print(f"{args.what} δ={args.hold_steps} seed={seed}: {res['seconds']:.0f} s, "
              f"{res['timesteps']} holds; validation CF {v['mean']:.2f} ± {v['std']:.2f}; "
              f"{res['path']}")
        results.append(res)
    best = select_best(results)
    if len(results) > 1:
        print(f"best seed: {best['path']}")
    if args.ship:
        print(f"shipped to {ship(Path(best['path']), args.what, args.hold_steps)}")
    return 0


# ---------------------------------------------------------------------------- plot
def _configure_plot(p: argparse.ArgumentParser) -> None:
    p.add_argument("figure", choices=["dti-latents"])
    p.add_argument("--hold-steps", type=int, default=50)
    p.add_argument("--out", type=Path, default=Path("dti-latents.png"))
    p.add_argument("--path", type=Path, nargs=2, default=None, metavar=("REACTION", "OFFSET"),
                   help="folders of the two DTI models (default: the shipped ones)")


def _run_plot(args) -> int:
    from carp_bench.baselines import baseline_dir, load_safetensors
    from carp_bench.plots import _pyplot

    hold = args.hold_steps or 50
    out = args.out or Path(f"dti-latents-d{hold}.png")
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    for ax, trait, folder in zip(axes, ("reaction", "offset"),
                                 getattr(args, "path", None)
                                 or [baseline_dir(f"dti-{t}", hold) for t in ("reaction", "offset")]):
        data, _ = load_safetensors(Path(folder) / "latents.safetensors")
        acc = json.loads((Path(folder) / "config.json").read_text())["accuracy"]
        z, y = data["latent"], data["label"]
        values = sorted(set(y.tolist()))
        cmap = plt.get_cmap("viridis", len(values))
        for i, v in enumerate(values):
            m = y == v
            ax.scatter(z[m, 0], z[m, 1], s=4, alpha=0.5, color=cmap(i),
                       label=f"{v:g} {'s' if trait == 'reaction' else 'm/s'}")
        ax.set_title(f"DTI latent, {'reaction time' if trait == 'reaction' else 'offset'}, "
                     f"δ={args.hold_steps}\nheld-out accuracy: centroid "
                     f"{acc['nearest_centroid']:.2f}, logistic {acc['logistic_regression']:.2f}"
                     f" (chance {acc['chance']:.2f})", fontsize=9)
        ax.set_xlabel("z1")
        ax.set_ylabel("z2")
        ax.legend(markerscale=3, fontsize=7, loc="best")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    print(f"wrote {out}")
    return 0


def _register_plot() -> None:
    """``carp-bench plot dti-latents`` beside any other ``plot`` figures.

    The leaderboard registers ``carp-bench plot {speed-time,position-time} RESULT
    --episode N``; rather than replace it, its parser is extended with the
    ``dti-latents`` choice (its required arguments become required only for its own
    figures) and each run goes to the owner of the chosen figure."""
    from carp_bench.cli import SUBCOMMANDS

    try:
        import carp_bench.leaderboard.cli  # noqa: F401  (registers its `plot` first)
    except Exception:  # pragma: no cover - the leaderboard is optional here
        pass
    prev = SUBCOMMANDS.get("plot")
    if prev is None:
        register_subcommand("plot", _configure_plot, _run_plot)
        return
    prev_configure, prev_run = prev

    def configure(p: argparse.ArgumentParser) -> None:
        prev_configure(p)
        figure, required = None, []
        for action in p._actions:
            if action.option_strings:
                if action.required:
                    action.required = False
                    required.append(action.dest)
            elif figure is None and action.choices is not None:
                figure = action.dest
                action.choices = list(action.choices) + ["dti-latents"]
            elif figure is not None:
                action.nargs = "?"
                required.append(action.dest)
        if figure is None:  # not a figure-choice parser: leave it alone
            raise RuntimeError("cannot extend `carp-bench plot`")
        if "--path" not in p._option_string_actions:
            p.add_argument("--path", type=Path, nargs=2, default=None,
                           metavar=("REACTION", "OFFSET"),
                           help="dti-latents: folders of the two DTI models (default: shipped)")
        for opt, kw in (("--hold-steps", dict(type=int, default=None)),
                        ("--out", dict(type=Path, default=None))):
            if opt not in p._option_string_actions:
                p.add_argument(opt, **kw)
        p.set_defaults(_plot_figure=figure, _plot_required=required)
        p.description = (p.description or "") + " `dti-latents`: the DTI latent spaces."

    def run(args) -> int:
        if getattr(args, args._plot_figure) == "dti-latents":
            return _run_plot(args)
        missing = [d for d in args._plot_required if getattr(args, d, None) is None]
        if missing:
            raise ValueError(f"plot {getattr(args, args._plot_figure)} needs: "
                             + ", ".join(missing))
        return prev_run(args)

    register_subcommand("plot", configure, run)


# ---------------------------------------------------------------------------- reproduce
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
    """The acceptance checks of issue 4 on our table."""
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
    if not markdown:
        return format_table(rows, cols)
    lines = ["| " + " | ".join(h for _, h in cols) + " |",
             "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(r[k] for k, _ in cols) + " |" for r in rows]
    return "\n".join(lines)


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


def _configure_reproduce(p: argparse.ArgumentParser) -> None:
    p.add_argument("table", choices=["table1"])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hold-steps", type=int, nargs="+", default=list(HOLDS))
    p.add_argument("--policies", nargs="+", default=list(TABLE1_POLICIES))
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--markdown", type=Path, default=None, help="write the table as Markdown")
    p.add_argument("--write-readmes", action="store_true",
                   help="write each shipped baseline's README with these scores")
    p.add_argument("--no-progress", action="store_true")


def _run_reproduce(args) -> int:
    t = time.time()
    ours = reproduce_table1(args.episodes, args.seed, tuple(args.hold_steps), args.policies,
                            progress=not args.no_progress)
    print(f"Table 1 on carp/Ring-v0 (numpy backend): CF / μ / σ, mean ± std over "
          f"{args.episodes} episodes (run seed {args.seed}, sampled traits), ours beside the "
          "paper's (SUMO)")
    print(format_table1(ours, tuple(args.hold_steps)))
    checks = []
    if all(p in ours for p in ("rp", "pcp", "osl")):
        checks = claims(ours, tuple(args.hold_steps))
        print("\nclaims (issue 4):")
        for c in checks:
            print(f"  δ={c['hold']}: RP vs PCP CF {c['rp_vs_pcp_pct']:+.1f}% "
                  f"({'ok' if c['rp_gain_ok'] else 'NOT'} ≥ 8%); CF std RP {c['rp_std']:.2f} vs "
                  f"PCP {c['pcp_std']:.2f} ({'ok' if c['spread_ok'] else 'NOT'} smaller); RP − "
                  f"OSL {c['rp_vs_osl']:+.2f} ({'ok' if c['osl_ok'] else 'NOT'} > 0)")
    print(f"\n{time.time() - t:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({"ours": {k: {str(d): v for d, v in per.items()}
                                                  for k, per in ours.items()},
                                         "claims": checks, "episodes": args.episodes,
                                         "seed": args.seed}, indent=1))
    if args.markdown:
        args.markdown.write_text(format_table1(ours, tuple(args.hold_steps), markdown=True) + "\n")
    if args.write_readmes:
        for path in write_readmes(ours, tuple(args.hold_steps), args.episodes, args.seed):
            print(f"wrote {path}")
    return 0


register_subcommand("train", _configure_train, _run_train)
_register_plot()
register_subcommand("reproduce", _configure_reproduce, _run_reproduce)
