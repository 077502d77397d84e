"""``carp-bench evaluate | osl-sweep | constant-sweep | list``: score a policy, find the
OSL speed and the best constant advice, list what is registered."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from carp_bench.cli.common import (
    Command, add_backend, add_episodes, add_hold_steps, add_progress, add_scenario, add_seed,
    format_table, output_file, summary_columns, summary_row, write_output,
)
from carp_bench.tables import mean_pm
from carp_bench.validation import distinct

__all__ = ["COMMANDS"]


def _speeds(text: str) -> list[float]:
    """``"4:14:0.5"`` (start:stop:step, inclusive) or ``"7,8,9"``."""
    try:
        if ":" in text:
            start, stop, step = (float(x) for x in text.split(":"))
            if step <= 0:
                raise ValueError
            speeds = [float(x) for x in np.arange(start, stop + step / 2, step)]
            if not speeds:
                raise ValueError
            return speeds
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--speeds {text!r} is invalid; allowed: START:STOP:STEP (START <= STOP, STEP > 0) "
            "or a comma list") from None


def _configure_evaluate(p: argparse.ArgumentParser) -> None:
    p.add_argument("policy", help="policy name (see `carp-bench list`), or a folder of a trained "
                                   "baseline (d<δ>/policy.safetensors + config.json)")
    add_hold_steps(p, [50], many=True)
    add_episodes(p, 20)
    p.add_argument("--speed", type=float, feeds="speed_mps", default=None, help="osl: the constant advice [m/s]")
    p.add_argument("--weights-of", default=None, metavar="SCENARIO",
                   help="a learned baseline: score the weights shipped for SCENARIO on "
                        "--scenario (a transfer; default: the road's own)")
    p.add_argument("--offset", type=float, feeds="offset_mps", default=None,
                   help="fix every driver's intentional offset [m/s] (default: sampled; "
                        "the other traits stay those each episode's seed draws)")
    p.add_argument("--reaction-time", type=float, feeds="reaction_time_s", default=None,
                   help="fix every driver's reaction time [s] (default: sampled; the other "
                        "traits stay those each episode's seed draws)")
    p.add_argument("--json", type=output_file, default=None,
                   help="write the summaries and per-episode records here (one shape for any "
                        "number of hold lengths: runs[] and episodes[])")
    add_scenario(p, many=True, help="registered scenario id(s) (see `carp-bench list`); "
                 "several: one table each, in the order given")
    add_backend(p)
    add_seed(p)
    add_progress(p)


def _check_takes(policy: str, value, option: str, flag: str) -> None:
    """``ValueError`` when ``flag`` (``value`` not None) is given for a policy whose factory
    does not take ``option``, or for a trained folder, which takes none: an option dropped
    silently would score another policy than the one asked for."""
    from carp_bench.policies import policy_names, policy_options

    if value is None:
        return
    folder = Path(policy).is_dir()
    takes = () if folder else policy_options(policy) if policy in policy_names() else None
    if takes is not None and option not in takes:
        those = [n for n in policy_names() if option in (policy_options(n) or ())]
        what = f"the trained folder {policy!r}" if folder else f"policy {policy!r}"
        raise ValueError(f"{flag} is invalid for {what}, which does not take it; allowed: "
                         f"{flag} with one of {those}")


def _run_evaluate(args) -> int:
    from carp_bench.envs.seeding import episode_seeds
    from carp_bench.evaluation import evaluate, fixed_traits
    from carp_bench.policies import make_policy
    from carp_bench.scenarios import get_scenario

    # the traits not fixed are the ones each episode's own seed draws (as when none is)
    traits = fixed_traits(episode_seeds(args.seed, args.episodes),
                          reaction_time_s=args.reaction_time, offset_mps=args.offset)
    distinct(args.scenario, "scenario", "scenario")  # the same tables again, and JSON runs
    distinct(args.hold_steps, "hold_steps", "hold length")
    _check_takes(args.policy, args.speed, "speed_mps", "--speed")
    _check_takes(args.policy, args.weights_of, "weights_of", "--weights-of")
    results = []
    for i, scenario in enumerate(get_scenario(s) for s in args.scenario):
        rows = []
        for hold in args.hold_steps:
            options = {"speed_mps": args.speed} if args.speed is not None else {}
            if args.weights_of is not None:
                options["weights_of"] = args.weights_of
            if Path(args.policy).is_dir():
                from carp_bench.baselines import load_trained

                policy = load_trained(args.policy, hold, scenario)
            else:
                policy = make_policy(args.policy, scenario, hold, **options)
            res = evaluate(policy, scenario, hold, args.episodes, args.seed, traits=traits,
                           backend=args.backend, progress=not args.no_progress)
            rows.append(summary_row(args.policy, hold, res.summary))
            results.append(res.to_dict())
        print(("\n" if i else "") + f"{scenario.id}  backend={args.backend}  seed={args.seed}")
        print(format_table(rows, summary_columns(scenario.num_advised > 1)))
    failed = [e for r in results for e in r["episodes"] if e["status"] != "ok"]
    if failed:
        print(f"{len(failed)} episode(s) failed, e.g. episode {failed[0]['episode']} "
              f"(δ={failed[0]['hold_steps']}): {failed[0]['reason']}")
    if args.json:
        write_output(args.json, json.dumps(evaluate_json(args, results), indent=1))
        print(f"wrote {args.json}")
    return 0


#: The ``format`` of ``carp-bench evaluate --json`` files.
EVALUATE_FORMAT = "carp-bench-evaluate/1"


def evaluate_json(args, results: list[dict]) -> dict:
    """What ``evaluate --json`` writes, one shape whatever the number of scenarios and hold
    lengths: ``format``, ``scenario`` (the first given), ``scenarios`` (all, in order),
    ``backend``, ``seed``, ``runs`` (one per scenario and hold length, in the order
    given: ``scenario``, ``hold_steps``, ``policy`` (its ``describe()``), ``summary``,
    ``episodes`` (how many)) and ``episodes`` (every record of every run, each with its
    ``hold_steps``; those of scenario ``s`` are the runs' with ``scenario == s``, in order)."""
    return {"format": EVALUATE_FORMAT, "scenario": args.scenario[0],
            "scenarios": list(args.scenario), "backend": args.backend, "seed": args.seed,
            "runs": [{"scenario": r["scenario"], "hold_steps": r["hold_steps"],
                      "policy": r["policy"], "summary": r["summary"],
                      "episodes": len(r["episodes"])} for r in results],
            "episodes": [e for r in results for e in r["episodes"]]}


def _configure_osl_sweep(p: argparse.ArgumentParser) -> None:
    add_hold_steps(p, 50)
    add_episodes(p, 10, help="episodes per speed")
    p.add_argument("--speeds", type=_speeds, default="4:14:0.25",
                   help="START:STOP:STEP or a comma list [m/s]")
    p.add_argument("--json", type=output_file, default=None, help="write the curve here")
    p.add_argument("--plot", type=output_file, default=None, help="PNG of the curve (needs matplotlib)")
    add_scenario(p)
    add_backend(p)
    add_seed(p, default=None, help="run seed of the episodes; default: the scenario's "
             "development protocol (stream 'sweep'), never a board's episodes")
    add_progress(p)


def _run_osl_sweep(args) -> int:
    from carp_bench.evaluation import osl_sweep

    if args.plot:
        from carp_bench.extras import require_extras

        require_extras("viz", for_what="carp-bench osl-sweep --plot")
        if args.plot.suffix.lower() not in (".png", ".pdf", ".svg"):
            raise ValueError(f"--plot {str(args.plot)!r} is invalid; allowed: a .png, .pdf or "
                             ".svg file")
    curve = osl_sweep(args.scenario, args.hold_steps, args.speeds, args.episodes, args.seed,
                      backend=args.backend, progress=not args.no_progress)
    best = max(curve, key=lambda c: c["system_mean_speed_mps"])
    rows = [{"speed": f"{c['speed_mps']:.2f}",
             "sys": mean_pm(c["system_mean_speed_mps"], c["system_mean_speed_std"],
                            args.episodes, 3),
             "cf": f"{c['cf']:.2f}", "mu": f"{c['mu']:.2f}", "sigma": f"{c['sigma']:.2f}",
             "best": "<- best" if c is best else ""} for c in curve]
    source = ("the development protocol" if args.seed is None else f"run seed {args.seed}")
    print(f"OSL sweep on {args.scenario}, δ={args.hold_steps}, {args.episodes} episodes per "
          f"speed ({source}), offset-0 drivers")
    print(format_table(rows, [("speed", "advice [m/s]"), ("sys", "all-vehicle μ [m/s]"),
                              ("cf", "ego CF"), ("mu", "ego μ"), ("sigma", "ego σ"),
                              ("best", "")]))
    print(f"best constant advice: {best['speed_mps']:.2f} m/s "
          f"(all-vehicle mean speed {best['system_mean_speed_mps']:.3f} m/s)")
    if args.json:
        write_output(args.json, json.dumps({"curve": curve, "best_speed_mps": best["speed_mps"]},
                                           indent=1))
        print(f"wrote {args.json}")
    if args.plot:
        from carp_bench.plots import plot_osl_curve

        plot_osl_curve(curve, best, args.plot, title=f"OSL sweep, {args.scenario}")
        print(f"wrote {args.plot}")
    return 0


def _configure_constant_sweep(p: argparse.ArgumentParser) -> None:
    add_hold_steps(p, None, many=True,
                   help="hold lengths δ whose mean board score (CF, or the system score of a "
                        "penetration task) is the score (default: the board's)")
    add_episodes(p, 70, help="development episodes per speed and hold length")
    p.add_argument("--speeds", type=_speeds, default="0:35:1",
                   help="START:STOP:STEP or a comma list [m/s]")
    from carp_bench.development import STREAMS

    p.add_argument("--stream", default="sweep", choices=sorted(STREAMS),
                   help="the development protocol's stream of episodes")
    p.add_argument("--oracle", action="store_true",
                   help="sweep the privileged reference oracle-offset's v* instead of constant "
                        "advice (how a penetration task's reference speed is chosen)")
    p.add_argument("--json", type=output_file, default=None, help="write the sweep here")
    add_scenario(p)
    add_backend(p)
    add_progress(p)


def _run_constant_sweep(args) -> int:
    from carp_bench.evaluation import constant_sweep
    from carp_bench.leaderboard.protocol import board_hold_steps, board_score
    from carp_bench.scoring.metrics import metric

    holds = args.hold_steps or board_hold_steps(args.scenario)
    score = board_score(args.scenario)
    res = constant_sweep(args.scenario, args.speeds, holds, args.episodes,
                         stream=args.stream, backend=args.backend,
                         progress=not args.no_progress, score=score, oracle=args.oracle)
    label = "ego CF" if score == "cf" else metric(score).label
    holds = res["hold_steps"]
    rows = [{"speed": f"{c['speed_mps']:.2f}",
             "score": mean_pm(c["score"], c["score_std"], res["episodes"], 3),
             **{f"cf{h}": f"{c['cf_by_hold'][h]:.3f}" for h in holds},
             "mu": f"{c['mu']:.2f}", "sigma": f"{c['sigma']:.2f}",
             "best": ("<- best" if c["speed_mps"] == res["best_speed_mps"] else
                      "runner-up" if c["speed_mps"] == res["runner_up_speed_mps"] else "")}
            for c in res["curve"]]
    print(f"{'oracle-offset v*' if args.oracle else 'constant'} sweep on {res['scenario']}, development stream {res['stream']!r}, "
          f"{res['episodes']} episodes per speed, δ ∈ {holds}, backend {res['backend']}; "
          f"score: the board's, {label}, mean over δ (± std over episodes)")
    print(format_table(rows, [("speed", "advice [m/s]"), ("score", "score")]
                       + [(f"cf{h}", f"{label} δ={h}") for h in holds]
                       + [("mu", "ego μ"), ("sigma", "ego σ"), ("best", "")]))
    best = max(c["score"] for c in res["curve"])
    what = "best oracle-offset v*" if args.oracle else "best constant advice"
    line = f"{what}: {res['best_speed_mps']:g} m/s (score {best:.3f})"
    d = res["paired_difference"]
    if d is not None:
        lo, hi = d["ci95"]
        line += (f"; minus the runner-up {res['runner_up_speed_mps']:g} m/s, paired over the "
                 f"same episodes: {d['mean']:+.3f} ± {d['std_err']:.3f} (95 % CI "
                 f"[{lo:+.3f}, {hi:+.3f}])")
    print(line)
    if args.json:
        write_output(args.json, json.dumps(res, indent=1))
        print(f"wrote {args.json}")
    return 0


def _run_list(args) -> int:
    from carp_bench.policies import policy_names
    from carp_bench.scenarios import get_scenario, scenario_ids

    print("scenarios:")
    for sid in scenario_ids():
        print(f"  {sid}: {get_scenario(sid).description}")
    print("policies: " + ", ".join(policy_names()))
    return 0


COMMANDS = (
    Command("evaluate", "score a policy and print CF / μ / σ",
            "carp-bench evaluate osl --hold-steps 50 70 100 --episodes 20 --seed 0\n"
            "carp-bench evaluate rp --offset -5 --json runs/rp.json",
            _configure_evaluate, _run_evaluate),
    Command("osl-sweep", "find the best constant advice (OSL) by sweep",
            "carp-bench osl-sweep --speeds 6:9:0.5 --episodes 10 --plot osl.png",
            _configure_osl_sweep, _run_osl_sweep),
    Command("constant-sweep", "find the best constant advice for the board's score "
            "(the best-constant null) on the development protocol",
            "carp-bench constant-sweep --scenario carp/Ring-v0 --speeds 0:35:1 --episodes 70",
            _configure_constant_sweep, _run_constant_sweep),
    Command("list", "list the registered scenarios and policies", "carp-bench list",
            lambda p: None, _run_list),
)
