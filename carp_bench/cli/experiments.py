"""``carp-bench reproduce | penetration``: the paper's Table 1 and the penetration-rate
sweep (:mod:`carp_bench.experiments`)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from carp_bench.cli.common import (
    Command, add_backend, add_episodes, add_executor, add_hold_steps, add_progress,
    add_scenario, add_seed, format_table,
)

__all__ = ["COMMANDS"]


def _configure_reproduce(p: argparse.ArgumentParser) -> None:
    from carp_bench.experiments.table1 import HOLDS, TABLE1_POLICIES

    p.add_argument("table", choices=["table1", "per-offset", "transfer", "targets"],
                   help="table1: score every baseline; per-offset: CF per driver offset from "
                        "the leaderboard's results, beside the paper's per-intent table; "
                        "transfer: every policy on every road, from the scenarios' boards; "
                        "targets: do the learned baselines beat the rules with the same "
                        "information, from the carp/Ring-v0 board")
    p.add_argument("--leaderboard-dir", type=Path, default=Path("leaderboards"),
                   help="per-offset, transfer, targets: where the results are")
    p.add_argument("--from-scratch", action="store_true",
                   help="table1: train every baseline first (PCP seeds, DTI, residuals), into "
                        "--out only; an interrupted run resumes with the same command")
    p.add_argument("--out", type=Path, default=None, help="--from-scratch: the run's directory")
    p.add_argument("--ship", action="store_true",
                   help="--from-scratch, maintainers: afterwards make the run's policies the "
                        "package's shipped baselines (writes into carp_bench/_baselines/)")
    p.add_argument("--budget", choices=["shipped", "tiny"], default="shipped",
                   help="--from-scratch: the shipped baselines' training budgets, or a tiny "
                        "smoke run")
    add_episodes(p, 100)
    add_seed(p)
    add_hold_steps(p, list(HOLDS), many=True)
    p.add_argument("--policies", nargs="+", default=list(TABLE1_POLICIES),
                   help="rows of the table (policy names)")
    p.add_argument("--json", type=Path, default=None, help="write the table and claims here")
    p.add_argument("--markdown", type=Path, default=None, help="write the table as Markdown")
    p.add_argument("--write-readmes", action="store_true",
                   help="write each shipped baseline's README with these scores")
    add_progress(p)


def _run_reproduce(args) -> int:
    from carp_bench.experiments.table1 import claims, format_table1, reproduce_table1, write_readmes

    if args.from_scratch:
        from carp_bench.extras import require_extras

        require_extras("train", for_what="carp-bench reproduce --from-scratch")
        return _run_from_scratch(args)
    if args.table == "transfer":
        from carp_bench.experiments.transfer import format_transfer_table, transfer_table
        from carp_bench.leaderboard.render import load_results

        results = load_results(args.leaderboard_dir)
        texts = []
        for hold in args.hold_steps:
            table = transfer_table(results, hold)
            if not table:
                raise ValueError(f"no published results at δ={hold} under "
                                 f"{args.leaderboard_dir}")
            texts.append(format_transfer_table(table, hold, markdown=args.markdown is not None))
            print(texts[-1] + "\n")
        if args.markdown:
            args.markdown.write_text("\n\n".join(texts) + "\n")
        return 0
    if args.table in ("per-offset", "targets"):
        from carp_bench.experiments.table1 import cf_by_offset, format_cf_by_offset
        from carp_bench.leaderboard.protocol import board_of
        from carp_bench.leaderboard.render import load_results

        results = [r for r in load_results(args.leaderboard_dir)
                   if board_of(r) == "carp/Ring-v0" and r["protocol"].get("published")]
        if not results:
            raise ValueError(f"no published carp/Ring-v0 results under {args.leaderboard_dir}")
        if args.table == "targets":
            from carp_bench.experiments.targets import check_targets, format_targets

            rows = check_targets(results, tuple(args.hold_steps))
            table = format_targets(rows, markdown=args.markdown is not None)
            print("The learned baselines against the rules with the same information, on the "
                  "board's episodes (disjoint from training and selection):\n")
            print(table)
            print(f"\n{sum(r['holds'] for r in rows)} of {len(rows)} targets hold")
            if args.markdown:
                args.markdown.write_text(table + "\n")
            return 0
        table = format_cf_by_offset(cf_by_offset(results, tuple(args.hold_steps)),
                                    tuple(args.hold_steps), args.policies)
        print("CF by driver offset on the board's protocol (mean ± std; the paper's mean in "
              "parentheses):\n")
        print(table)
        if args.markdown:
            args.markdown.write_text(table + "\n")
        return 0

    t = time.time()
    ours = reproduce_table1(args.episodes, args.seed, tuple(args.hold_steps), args.policies,
                            progress=not args.no_progress)
    print(f"Table 1 on carp/Ring-v0 (numpy backend): CF / μ / σ, mean ± std over "
          f"{args.episodes} episodes (run seed {args.seed}, sampled traits), ours beside the "
          "paper's (SUMO)")
    print(format_table1(ours, tuple(args.hold_steps)))
    checks = []
    for pcp in ("pcp", "pcp-osl"):
        if not all(p in ours for p in ("rp", pcp, "osl")):
            continue
        rows = claims(ours, tuple(args.hold_steps), pcp)
        checks += rows
        label = {"pcp": "the paper's recipe", "pcp-osl": "RP's base"}[pcp]
        print(f"\nthe paper's claims on our table, RP against {pcp} ({label}):")
        for c in rows:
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


def _run_from_scratch(args) -> int:
    from carp_bench.experiments.from_scratch import BUDGETS, run_from_scratch
    from carp_bench.experiments.table1 import PAPER_TABLE1

    if args.table != "table1" or args.out is None:
        raise ValueError("--from-scratch needs `reproduce table1` and --out DIR")
    budget = BUDGETS[args.budget]
    if args.episodes != 100:
        import dataclasses

        budget = dataclasses.replace(budget, score_episodes=args.episodes)
    start = time.time()
    state = run_from_scratch(args.out, tuple(args.hold_steps), budget,
                             progress=not args.no_progress)
    score = state["done"]["score"]
    rows = []
    for name, per in score["ours"].items():
        for d, s in per.items():
            paper = PAPER_TABLE1.get(name, {}).get(int(d))
            shipped = score["shipped"].get(name, {}).get(d)
            rows.append({"policy": name, "hold": d,
                         "ours": f"{s['cf']['mean']:.2f} ± {s['cf']['std']:.2f}",
                         "shipped": (f"{shipped['cf']['mean']:.2f} ± {shipped['cf']['std']:.2f}"
                                     if shipped else "-"),
                         "paper": f"{paper[0][0]:.2f} ± {paper[0][1]:.2f}" if paper else "-"})
    train_s = sum(v["seconds"] for k, v in state["done"].items() if k != "score")
    print(f"Table 1 from scratch in {args.out} ({args.budget} budget; trained in "
          f"{train_s / 60:.1f} min, scored in {score['seconds']:.0f} s; this call "
          f"{time.time() - start:.0f} s). Mean CF ± std over {budget.score_episodes} episodes "
          "(run seed 0):")
    print(format_table(rows, [("policy", "policy"), ("hold", "δ"), ("ours", "CF (from scratch)"),
                              ("shipped", "CF (shipped)"), ("paper", "CF (paper)")]))
    print(f"evaluate or submit a trained one: carp-bench evaluate {args.out / 'rp'} "
          f"--hold-steps {' '.join(map(str, args.hold_steps))}")
    if args.json:
        args.json.write_text(json.dumps(state, indent=1))
    if args.ship:
        from carp_bench.experiments.from_scratch import ship_from_scratch

        for dest in ship_from_scratch(args.out, tuple(args.hold_steps)):
            print(f"shipped {dest}")
    return 0


def _rates(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--rates {text!r} is invalid; allowed: a comma list of fractions in (0, 1]") from None


def _configure_penetration(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", default="osl,idm",
                   help="comma list of policy names (see `carp-bench list`)")
    p.add_argument("--rates", type=_rates, default="0.025,0.05,0.1,0.25,0.5,1.0",
                   help="comma list of penetration rates in (0, 1]")
    add_hold_steps(p, 50)
    add_episodes(p, 20, help="episodes per (policy, rate)")
    add_seed(p)
    add_scenario(p)
    p.add_argument("--placement", default="even", help="even, random or platoon")
    add_backend(p)
    add_executor(p)
    p.add_argument("--out", type=Path, required=True, help="directory for the CSV and PNG")
    add_progress(p)


def _run_penetration(args) -> int:
    from carp_bench.extras import require_extras

    require_extras("viz", for_what="carp-bench penetration (its plot)")
    from carp_bench.experiments.penetration import (
        penetration_sweep, plot_sweep, summarise_sweep, write_csv,
    )

    policies = [p.strip() for p in args.policy.split(",") if p.strip()]
    records = penetration_sweep(policies, args.rates, args.hold_steps, args.episodes,
                                args.seed, args.scenario, args.placement, args.backend,
                                args.executor, args.workers, args.address,
                                progress=not args.no_progress)
    rows = summarise_sweep(records)
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(records, args.out / "episodes.csv")
    csv_path = write_csv(rows, args.out / "penetration.csv")
    png = plot_sweep(rows, args.out / "penetration.png",
                     f"{args.scenario}, δ={args.hold_steps}, {args.episodes} episodes, "
                     f"{args.placement} placement")

    def cell(row, key, digits=2):
        return (f"{row[key + '_mean']:.{digits}f} [{row[key + '_ci_low']:.{digits}f}, "
                f"{row[key + '_ci_high']:.{digits}f}]")

    table = [{"policy": r["policy"], "rate": f"{r['rate']:g}", "k": str(r["num_advised"]),
              "speed": cell(r, "system_mean_speed_mps"), "spread": cell(r, "system_speed_std_mps"),
              "cf": cell(r, "ego_cf_mean"), "coll": f"{r['collisions_mean']:.2f}"} for r in rows]
    print(format_table(table, [("policy", "policy"), ("rate", "rate"), ("k", "advised"),
                               ("speed", "all-vehicle μ [m/s] (95% CI)"),
                               ("spread", "speed spread [m/s]"), ("cf", "mean ego CF"),
                               ("coll", "collisions/ep")]))
    print(f"wrote {csv_path}, {args.out / 'episodes.csv'} and {png}")
    return 0


COMMANDS = (
    Command("reproduce", "score every baseline at δ = 50, 70, 100 beside the paper's Table 1",
            "carp-bench reproduce table1 --episodes 100 --json runs/table1.json\n"
            "carp-bench reproduce per-offset    # CF per driver offset, from the board\n"
            "carp-bench reproduce transfer --hold-steps 50   # every policy on every road\n"
            "carp-bench reproduce table1 --from-scratch --out runs/scratch   # train, then score",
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
