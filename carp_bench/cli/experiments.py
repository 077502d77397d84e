"""``carp-bench reproduce | penetration``: the paper's Table 1 and the penetration-rate
sweep (:mod:`carp_bench.experiments`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from carp_bench.cli.common import (
    Command, add_backend, add_episodes, add_executor, add_hold_steps, add_progress,
    add_scenario, add_seed, output_dir, output_file,
)

__all__ = ["COMMANDS"]


def _configure_reproduce(p: argparse.ArgumentParser) -> None:
    from carp_bench.experiments.table1 import HOLDS, TABLE1_POLICIES

    from carp_bench.experiments.reproduce import TABLES

    p.add_argument("table", choices=list(TABLES),
                   help="table1: score every baseline; per-offset: CF per driver offset from "
                        "the leaderboard's results, beside the paper's per-intent table; "
                        "transfer: every policy on every road, from the scenarios' boards; "
                        "targets: do the learned baselines beat the nulls and the rules with "
                        "the same information, per board, with paired CIs; version1: does advising a "
                        "high speed beat no advice (version 0) or not (version 1), paired, "
                        "with the headways; recipes: every training seed of a from-scratch "
                        "run (--out) on the board protocol's episodes, mean and spread over "
                        "seeds, the shipped seed, and each recipe's verdict; tasks: every "
                        "policy on the penetration tasks (version 1 of the roads of several "
                        "lanes) against both nulls, paired, on the system score")
    p.add_argument("--leaderboard-dir", type=Path, default=Path("leaderboards"),
                   help="per-offset, transfer, targets, tasks: where the results are")
    p.add_argument("--from-scratch", action="store_true",
                   help="table1: train every baseline first (PCP seeds, DTI, residuals), into "
                        "--out only; an interrupted run resumes with the same command")
    p.add_argument("--out", type=output_dir, default=None,
                   help="--from-scratch, recipes: the from-scratch run's directory (recipes "
                        "only reads it)")
    p.add_argument("--ship", action="store_true",
                   help="--from-scratch, maintainers: afterwards make the run's policies the "
                        "package's shipped baselines (writes into carp_bench/_baselines/)")
    p.add_argument("--budget", choices=["shipped", "tiny"], default="shipped",
                   help="--from-scratch: the shipped baselines' training budgets, or a tiny "
                        "smoke run")
    add_episodes(p, 100)
    add_seed(p)
    add_hold_steps(p, list(HOLDS), many=True, feeds="holds")
    add_scenario(p, default=None,
                 help="table1: the ring scored (default: carp/Ring-v0, the paper's); "
                      "--from-scratch: the one-lane ring every step trains and scores on "
                      "(default: the default scenario); targets: that scenario's boards only "
                      "(default: every board with published results); recipes: the board "
                      "protocol the run's every seed is scored on (default: the run's)")
    p.add_argument("--policies", nargs="+", default=list(TABLE1_POLICIES),
                   help="rows of the table (policy names)")
    p.add_argument("--json", type=output_file, default=None, feeds="json_path",
                   help="write the table and claims here")
    p.add_argument("--markdown", type=output_file, default=None, feeds="markdown_path",
                   help="write the table as Markdown")
    p.add_argument("--write-readmes", action="store_true",
                   help="write each shipped baseline's README with these scores")
    add_backend(p, default=None,
                help="recipes: the world the seeds are scored in (default: numba, the "
                     "compiled default, whose metrics equal the protocol's numpy to 1e-12; "
                     "numpy: as the protocol, several times slower)")
    add_executor(p, default="serial",
                 what="--from-scratch: the training runs (seeds, hold lengths, DTI models)")
    add_progress(p)


def _check_reproduce_options(args) -> None:
    """Refuse an option the table does not read (it would be ignored, silently). An
    option's argument of :func:`~carp_bench.experiments.reproduce.reproduce` is the one
    it ``feeds`` (:class:`~carp_bench.cli.common.CommandParser`)."""
    from carp_bench.experiments.reproduce import TABLE_ARGUMENTS, table_arguments

    reads = table_arguments(args.table, args.from_scratch)
    what = f"reproduce {args.table}" + (" --from-scratch" if args.from_scratch else "")
    arguments = {name for names in TABLE_ARGUMENTS.values() for name in names}
    for name, flag in args._parser.flag_of.items():
        if (name not in arguments or name in reads
                or getattr(args, flag.dest) == args._parser.get_default(flag.dest)):
            continue
        those = [t for t, names in TABLE_ARGUMENTS.items() if name in names]
        raise ValueError(f"{flag.text} is not read by `{what}` (it would be ignored); "
                         f"allowed: {flag.text} with {those}")


def _run_reproduce(args) -> int:
    from carp_bench.experiments.reproduce import reproduce

    _check_reproduce_options(args)

    if args.from_scratch:
        from carp_bench.extras import require_extras

        require_extras("train", for_what="carp-bench reproduce --from-scratch")
    rep = reproduce(args.table, leaderboard_dir=args.leaderboard_dir, holds=args.hold_steps,
                    episodes=args.episodes, seed=args.seed, policies=args.policies,
                    from_scratch=args.from_scratch, out=args.out, budget=args.budget,
                    ship=args.ship, json_path=args.json, markdown_path=args.markdown,
                    write_readmes=args.write_readmes, executor=args.executor,
                    workers=args.workers, address=args.address, progress=not args.no_progress,
                    scenario=args.scenario, backend=args.backend)
    print(rep.text)
    return 0


def _rates(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--rates {text!r} is invalid; allowed: a comma list of fractions in (0, 1]") from None


def _configure_penetration(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", default="osl,idm", feeds="policies",
                   help="comma list of policy names (see `carp-bench list`)")
    p.add_argument("--rates", type=_rates, feeds="penetration", default="0.025,0.05,0.1,0.25,0.5,1.0",
                   help="comma list of penetration rates in (0, 1]")
    add_hold_steps(p, 50)
    add_episodes(p, 20, help="episodes per (policy, rate)")
    add_seed(p)
    add_scenario(p)
    p.add_argument("--placement", default="even", help="even, random or platoon")
    add_backend(p)
    add_executor(p)
    p.add_argument("--out", type=output_dir, required=True, help="directory for the CSV and PNG")
    add_progress(p)


def _run_penetration(args) -> int:
    from carp_bench.experiments.penetration import format_sweep, run_penetration

    policies = [p.strip() for p in args.policy.split(",") if p.strip()]
    run = run_penetration(policies, args.rates, args.out, args.hold_steps, args.episodes,
                          args.seed, args.scenario, args.placement, args.backend,
                          args.executor, args.workers, args.address,
                          progress=not args.no_progress)
    print(format_sweep(run.rows))
    print(f"wrote {run.csv}, {run.episodes_csv} and {run.png}")
    return 0


COMMANDS = (
    Command("reproduce", "score every baseline at δ = 50, 70, 100 beside the paper's Table 1",
            "carp-bench reproduce table1 --episodes 100 --json runs/table1.json\n"
            "carp-bench reproduce per-offset    # CF per driver offset, from the board\n"
            "carp-bench reproduce transfer --hold-steps 50   # every policy on every road\n"
            "carp-bench reproduce table1 --from-scratch --out runs/scratch   # train, then score\n"
            "carp-bench reproduce recipes --out runs/scratch   # every training seed, scored\n"
            "carp-bench reproduce table1 --from-scratch --out runs/scratch --executor ray "
            "--address HOST:6379",
            _configure_reproduce, _run_reproduce),
    Command("penetration", "sweep the penetration rate: many advised vehicles, a CSV and a plot",
            "carp-bench penetration --policy rp,osl,idm --rates 0.025,0.1,0.5 --hold-steps 50 "
            "--episodes 20 --out runs/penetration",
            _configure_penetration, _run_penetration,
            description="For every policy and rate, run episodes in which round(rate x N) "
                        "vehicles (at least one, placed as --placement) each get the "
                        "single-vehicle policy's advice and have their own simulated driver. "
                        "The same episode seeds are used for every policy and rate."),
)
