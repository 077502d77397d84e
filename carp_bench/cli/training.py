"""``carp-bench train | train-shared``: train the learned baselines and the shared advisor
(torch and SB3 are imported only when a command runs)."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

from carp_bench.cli.common import (
    Command, add_executor, add_hold_steps, add_progress, add_scenario, add_seed,
    finite_float, nonnegative_int, output_dir, positive_int,
)
from carp_bench.world import DEFAULT_BACKEND

__all__ = ["COMMANDS"]


def _configure_train(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=["pcp", "pcp-osl", "rp", "ta-rp", "perp", "dti"])
    add_hold_steps(p, [50], many=True,
                   help="hold length(s) δ in simulation steps; one run per δ and seed")
    add_seed(p, help="run seed (one run)")
    p.add_argument("--seeds", type=nonnegative_int, nargs="+", default=None,
                   help="several seeds; the best on validation CF is kept (and shipped)")
    p.add_argument("--updates", type=positive_int, default=None,
                   help="RL budget in updates of one episode per ring (sets total timesteps; "
                        "default: the shipped baselines' budget for this δ, a share of it "
                        "with --start-from; ScratchBudget in "
                        "carp_bench/experiments/from_scratch.py)")
    p.add_argument("--timesteps", type=positive_int, default=None, help="RL budget in holds")
    p.add_argument("--num-envs", type=positive_int, default=None, help="rings per batch (default 64)")
    p.add_argument("--algo", choices=["trpo", "ppo"], default=None,
                   help="RL algorithm (default: the variant's: trpo for pcp, ppo for the residuals)")
    p.add_argument("--backend", choices=["numpy", "numba"], default=DEFAULT_BACKEND,
                   help="world of the training rings: numba (compiled, the default) or numpy "
                        "(the reference: the same trajectories, rewards to ~1e-15)")
    p.add_argument("--trait", choices=["reaction", "offset", "both"], default="both",
                   help="dti: which model(s)")
    p.add_argument("--epochs", type=positive_int, default=None, help="dti: epochs")
    p.add_argument("--episodes-per-value", type=positive_int, default=None, help="dti: dataset size")
    p.add_argument("--reward", choices=["rp", "system"], default="rp",
                   help="rp, ta-rp, perp: R_RP (the paper's) or the hold's system score (the "
                        "penetration tasks' board score)")
    p.add_argument("--base", type=str, feeds="base_path", default=None,
                   help="folder of the base PCP (default: the shipped pcp-osl of this "
                        "delta, trained on the road, or on carp/Ring-v0 where none ships)")
    p.add_argument("--base-speed", type=float, feeds="speed_mps", default=None,
                   help="rp, ta-rp, perp: the base is constant advice of this speed [m/s] "
                        "(a one-level PCP written under RUN_DIR/bases/; e.g. a road's "
                        "reference speed v*) instead of --base")
    p.add_argument("--train-num-advised", type=positive_int, feeds="num_advised", default=None, metavar="K",
                   help="rp, ta-rp, perp: advised vehicles per training ring (default: the "
                        "scenario's; validation runs the scenario's own)")
    p.add_argument("--log-std-init", type=finite_float, default=None,
                   help="rp, ta-rp, perp: initial log std of the exploration (default: the "
                        "variant's recipe)")
    p.add_argument("--start-from", type=str, default=None,
                   help="rp, ta-rp, perp: the checkpoint.zip of a run of the same variant (e.g. at "
                        "another δ) whose policy this run starts from")
    p.add_argument("--run-dir", type=Path, default=Path("runs"),
                   help="checkpoints and logs (default runs/, gitignored)")
    p.add_argument("--resume", action="store_true",
                   help="skip runs that finished with the same config, continue the others "
                        "from their checkpoints (without it every run starts afresh)")
    p.add_argument("--tensorboard", action="store_true", help="write TensorBoard logs")
    p.add_argument("--ship", action="store_true",
                   help="copy the result into the package's shipped baselines (carp/Ring-v0 "
                        "only: the shipped weights are the ring's)")
    p.add_argument("--out", type=output_dir, default=None,
                   help="also write the result as a self-contained folder OUT/d<δ>/ (base "
                        "PCP inside): score it with `carp-bench evaluate OUT --hold-steps δ`, "
                        "submit it with `carp-bench submit OUT` (which writes its manifest, "
                        "of kind trained, if it has none)")
    add_scenario(p, help="scenario(s) of the training rings (pcp, rp, ta-rp, perp); with "
                         "several, one run per road too, each road's under "
                         "RUN_DIR/<scenario id>/ (and OUT/<scenario id>/)", many=True)
    add_executor(p, default="serial", what="the runs (seeds, hold lengths, roads, DTI traits)")
    add_progress(p)


def _run_train(args) -> int:
    from carp_bench.extras import require_extras

    require_extras("train", for_what="carp-bench train")
    from carp_bench.experiments.train import train

    seeds = [args.seed] if args.what == "dti" or not args.seeds else args.seeds
    report = train(args.what, args.hold_steps, seeds, scenario=args.scenario,
                   updates=args.updates, timesteps=args.timesteps, num_envs=args.num_envs,
                   algo=args.algo, backend=args.backend, base=args.base, reward=args.reward,
                   start_from=args.start_from, trait=args.trait, epochs=args.epochs,
                   episodes_per_value=args.episodes_per_value, run_dir=args.run_dir,
                   resume=args.resume, tensorboard=args.tensorboard, ship=args.ship,
                   out=args.out, executor=args.executor, workers=args.workers,
                   address=args.address, progress=not args.no_progress,
                   train_num_advised=args.train_num_advised, log_std_init=args.log_std_init,
                   base_speed=args.base_speed)
    for job, run in zip(report.jobs, report.runs):
        res, again = run["summary"], "" if run["ran"] else " (finished before: not trained again)"
        hold = job.config.hold_steps
        if args.what == "dti":
            acc = res["accuracy"]
            print(f"{job.name} δ={hold}: {res['train_seconds']:.0f} s; held-out accuracy "
                  f"nearest-centroid {acc['nearest_centroid']:.3f}, logistic "
                  f"{acc['logistic_regression']:.3f} (chance {acc['chance']:.3f}); "
                  f"{run['path']}{again}")
            continue
        v = res["validation"].get("system_cf", res["validation"]["cf"])
        road = f" on {job.config.scenario}" if len(args.scenario) > 1 else ""
        print(f"{args.what} δ={hold}{road} seed={job.config.seed}: {res['seconds']:.0f} s, "
              f"{res['timesteps']} holds; validation "
              f"{'system score' if 'system_cf' in res['validation'] else 'CF'} "
              f"{v['mean']:.2f} ± {v['std']:.2f}; "
              f"{res['path']}{again}")
    if len(seeds) > 1:
        for (road, hold), best in report.best.items():
            where = f" at δ={hold}" if len(args.hold_steps) > 1 else ""
            where += f" on {road}" if len(args.scenario) > 1 else ""
            print(f"best seed{where}: {best['path']}")
    for dest in report.shipped:
        print(f"shipped to {dest}")
    for dest in report.exported:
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
    p.add_argument("--reward", choices=("pc", "rp", "system"), default=d.reward,
                   help="each advisor's reward: its own vehicle's speed (pc), R_RP, whose "
                        "speed term is every vehicle's mean speed (rp), or the hold's system "
                        "score, the penetration tasks' board score (system)")
    p.add_argument("--observe-traits", action="store_true",
                   help="the advisor also observes its driver's true traits (privileged)")
    p.add_argument("--out", type=output_dir, default=None,
                   help="export folder (default: runs/shared-p<rate>/d<hold>)")
    add_scenario(p)
    add_progress(p)


def _run_train_shared(args) -> int:
    from carp_bench.extras import require_extras

    require_extras("train", for_what="carp-bench train-shared")
    from carp_bench.training.shared import SharedAdvisorConfig, train_shared_advisor

    cfg = SharedAdvisorConfig(penetration=args.penetration, hold_steps=args.hold_steps,
                              total_timesteps=args.timesteps, n_copies=args.copies,
                              seed=args.seed, scenario=args.scenario, reward=args.reward,
                              observe_traits=args.observe_traits)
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
            "carp-bench train rp --scenario carp/Ring-v0 --hold-steps 50 --seed 0 --updates 80 --ship\n"
            "carp-bench train dti --trait offset --hold-steps 50\n"
            "carp-bench train pcp --hold-steps 50 70 100 --seeds 0 1 2 --executor ray --resume",
            _configure_train, _run_train),
    Command("train-shared", "train one advisor shared by every advised vehicle at a "
                            "penetration rate",
            "carp-bench train-shared --penetration 0.1 --hold-steps 50 --timesteps 96000",
            _configure_train_shared, _run_train_shared,
            description="Train one advisor shared by every advised vehicle (TRPO on the "
                        "SuperSuit pipeline of the advisors-only env at the given penetration)."),
)
