"""``carp-bench train | train-shared``: train the learned baselines and the shared advisor
(torch and SB3 are imported only when a command runs)."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

from carp_bench.cli.common import (
    Command, add_hold_steps, add_progress, add_scenario, add_seed, nonnegative_int,
    positive_int,
)

__all__ = ["COMMANDS"]


def _shipped_updates(what: str, hold_steps: int, started_from: bool) -> int:
    """The shipped baselines' training budget, in updates, of ``what`` at ``hold_steps``
    (a share of it for a run ``started_from`` another run's policy, as in the curriculum)."""
    from carp_bench.experiments.from_scratch import SHIPPED_BUDGET

    if what in ("pcp", "pcp-osl"):
        return SHIPPED_BUDGET.pcp_updates
    return SHIPPED_BUDGET.updates(what, hold_steps, started_from)


def _configure_train(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=["pcp", "pcp-osl", "rp", "ta-rp", "perp", "dti"])
    add_hold_steps(p, 50)
    add_seed(p, help="run seed (one run)")
    p.add_argument("--seeds", type=nonnegative_int, nargs="+", default=None,
                   help="several seeds; the best on validation CF is kept (and shipped)")
    p.add_argument("--updates", type=int, default=None,
                   help="RL budget in updates of one episode per ring (sets total timesteps; "
                        "default: the shipped baselines' budget for this δ, a share of it "
                        "with --start-from; ScratchBudget in "
                        "carp_bench/experiments/from_scratch.py)")
    p.add_argument("--timesteps", type=int, default=None, help="RL budget in holds")
    p.add_argument("--num-envs", type=int, default=None, help="rings per batch (default 64)")
    p.add_argument("--algo", choices=["trpo", "ppo"], default=None,
                   help="RL algorithm (default: the variant's: trpo for pcp, ppo for the residuals)")
    p.add_argument("--backend", choices=["numpy", "numba"], default="numpy",
                   help="world of the training rings: numpy (the reference) or numba (faster; "
                        "the fast extra)")
    p.add_argument("--trait", choices=["reaction", "offset", "both"], default="both",
                   help="dti: which model(s)")
    p.add_argument("--epochs", type=int, default=None, help="dti: epochs")
    p.add_argument("--episodes-per-value", type=int, default=None, help="dti: dataset size")
    p.add_argument("--base", type=str, default=None,
                   help="folder of the base PCP (default: the shipped one of this delta)")
    p.add_argument("--start-from", type=str, default=None,
                   help="rp, ta-rp, perp: the checkpoint.zip of a run of the same variant (e.g. at "
                        "another δ) whose policy this run starts from")
    p.add_argument("--run-dir", type=Path, default=Path("runs"),
                   help="checkpoints and logs (runs/ is gitignored)")
    p.add_argument("--resume", action="store_true", help="continue from the run's checkpoint")
    p.add_argument("--tensorboard", action="store_true", help="write TensorBoard logs")
    p.add_argument("--ship", action="store_true",
                   help="copy the result into the package's shipped baselines (carp/Ring-v0 "
                        "only: the shipped weights are the ring's)")
    p.add_argument("--out", type=Path, default=None,
                   help="also write the result as a self-contained folder OUT/d<δ>/ (base "
                        "PCP inside): score it with `carp-bench evaluate OUT --hold-steps δ`, "
                        "submit it with `carp-bench submit OUT` (which writes its manifest, "
                        "of kind trained, if it has none)")
    add_scenario(p, help="scenario of the training rings (pcp, rp, ta-rp, perp)")
    add_progress(p)


def _run_train(args) -> int:
    from carp_bench.extras import require_extras

    require_extras("train", for_what="carp-bench train")
    from carp_bench.training.configs import (
        PCP_OSL_SPREAD_MPS, DTIConfig, PCPConfig, ResidualConfig,
    )
    from carp_bench.scenarios import get_scenario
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

    from carp_bench.baselines import SHIPPED_SCENARIO

    if args.ship and args.scenario != SHIPPED_SCENARIO:
        raise ValueError(f"--ship is for {SHIPPED_SCENARIO} only (got --scenario "
                         f"{args.scenario}); use --out DIR for a trained folder")
    seeds = args.seeds or [args.seed]
    results = []
    for seed in seeds:
        kw = dict(hold_steps=args.hold_steps, seed=seed, backend=args.backend,
                  scenario=args.scenario)
        if args.num_envs:
            kw["num_envs"] = args.num_envs
        if args.algo:
            kw["algo"] = args.algo
        if args.what == "pcp":
            cfg = PCPConfig(**kw)
        elif args.what == "pcp-osl":
            cfg = PCPConfig(init_spread_mps=PCP_OSL_SPREAD_MPS, **kw)
        else:
            cfg = ResidualConfig(variant=args.what, base_path=args.base,
                                 start_from=args.start_from, **kw)
        holds = cfg.n_steps or get_scenario(cfg.scenario).holds(cfg.hold_steps)
        updates = args.updates or _shipped_updates(args.what, cfg.hold_steps,
                                                   args.start_from is not None)
        cfg.total_timesteps = updates * cfg.num_envs * holds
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
    if args.out:
        from carp_bench.training.rl import export_self_contained

        dest = export_self_contained(Path(best["path"]), args.out / f"d{args.hold_steps}",
                                     Path(args.base) if args.base else None)
        print(f"wrote {dest}")
    return 0


def _configure_train_shared(p: argparse.ArgumentParser) -> None:
    from carp_bench.training.shared import SharedAdvisorConfig

    d = SharedAdvisorConfig()
    p.add_argument("--penetration", type=float, default=d.penetration,
                   help="fraction of vehicles advised during training, in (0, 1]")
    add_hold_steps(p, d.hold_steps)
    p.add_argument("--timesteps", type=positive_int, default=d.total_timesteps,
                   help="training samples (one advisor's hold each)")
    p.add_argument("--copies", type=positive_int, default=d.n_copies,
                   help="rings simulated side by side")
    add_seed(p, d.seed, help="seed of the policy initialisation and the episode seeds")
    p.add_argument("--out", type=Path, default=None,
                   help="export folder (default: runs/shared-p<rate>/d<hold>)")
    add_progress(p)


def _run_train_shared(args) -> int:
    from carp_bench.extras import require_extras

    require_extras("train", for_what="carp-bench train-shared")
    from carp_bench.training.shared import SharedAdvisorConfig, train_shared_advisor

    cfg = SharedAdvisorConfig(penetration=args.penetration, hold_steps=args.hold_steps,
                              total_timesteps=args.timesteps, n_copies=args.copies,
                              seed=args.seed)
    out = args.out or Path("runs") / f"shared-p{round(args.penetration * 100)}" / f"d{args.hold_steps}"
    start = time.perf_counter()
    _, history = train_shared_advisor(cfg, out, progress=not args.no_progress)
    print(f"trained in {time.perf_counter() - start:.0f} s; mean reward per hold: first "
          f"rollout {history[0]:.3f}, last {history[-1]:.3f}")
    print(f"wrote {out}")
    print(json.dumps(asdict(cfg), default=str))
    return 0


COMMANDS = (
    Command("train", "train a learned baseline (pcp, rp, ta-rp, perp) or the DTI models",
            "carp-bench train pcp --hold-steps 50 --seeds 0 1 --updates 60\n"
            "carp-bench train rp --hold-steps 50 --seed 0 --updates 80 --ship\n"
            "carp-bench train dti --trait offset --hold-steps 50",
            _configure_train, _run_train),
    Command("train-shared", "train one advisor shared by every advised vehicle at a "
                            "penetration rate",
            "carp-bench train-shared --penetration 0.1 --hold-steps 50 --timesteps 96000",
            _configure_train_shared, _run_train_shared,
            description="Train one advisor shared by every advised vehicle (TRPO on the "
                        "SuperSuit pipeline of the advisors-only env at the given penetration)."),
)
