"""The ``carp-bench`` command line.

    carp-bench evaluate osl --scenario carp/Ring-v0 --hold-steps 50 --episodes 20 --seed 0 --json out.json
    carp-bench evaluate idm --hold-steps 70
    carp-bench osl-sweep --scenario carp/Ring-v0 --episodes 10
    carp-bench list
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

__all__ = ["main", "build_parser", "format_table", "SUBCOMMANDS"]

#: Extra subcommands other modules add: name -> (configure(parser), run(args) -> int).
SUBCOMMANDS: dict[str, tuple[Callable, Callable]] = {}
#: Modules imported by :func:`main` that register subcommands and policies on import.
EXTENSION_MODULES: list[str] = ["carp_bench.baselines", "carp_bench.training.cli",
                                "carp_bench.leaderboard.cli", "carp_bench.penetration",
                                "carp_bench.shared_advisor"]


def load_extensions() -> None:
    """Import :data:`EXTENSION_MODULES` (they register policies and subcommands); a worker
    process calls this too, so it knows the same policies as the command line."""
    import importlib

    for module in EXTENSION_MODULES:
        importlib.import_module(module)


def register_subcommand(name: str, configure: Callable, run: Callable) -> None:
    """Add ``carp-bench NAME``: ``configure(subparser)`` adds arguments, ``run(args)`` runs."""
    SUBCOMMANDS[name] = (configure, run)


def _speeds(text: str) -> list[float]:
    """``"4:14:0.5"`` (start:stop:step, inclusive) or ``"7,8,9"``."""
    try:
        if ":" in text:
            start, stop, step = (float(x) for x in text.split(":"))
            if step <= 0:
                raise ValueError
            return [float(x) for x in np.arange(start, stop + step / 2, step)]
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--speeds {text!r} is invalid; allowed: START:STOP:STEP or a comma list") from None


def format_table(rows: Sequence[dict], columns: Sequence[tuple[str, str]]) -> str:
    """A plain-text table; ``columns`` are ``(key, header)`` pairs; cells are strings."""
    widths = [max(len(h), *(len(str(r.get(k, ""))) for r in rows)) for k, h in columns]
    line = "  ".join(h.ljust(w) for (_, h), w in zip(columns, widths))
    out = [line, "  ".join("-" * w for w in widths)]
    for r in rows:
        out.append("  ".join(str(r.get(k, "")).ljust(w) for (k, _), w in zip(columns, widths)))
    return "\n".join(out)


def _pm(stat: dict | None, digits: int = 2) -> str:
    if not stat:
        return "-"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def summary_row(label: str, hold_steps: int, summary: dict) -> dict:
    return {"policy": label, "hold": str(hold_steps), "n": str(summary["episodes"]),
            "cf": _pm(summary.get("cf")), "mu": _pm(summary.get("mu")),
            "sigma": _pm(summary.get("sigma")),
            "sys": _pm(summary.get("system_mean_speed_mps")),
            "jumps": _pm(summary.get("advice_jumps"), 1),
            "coll": str(summary["collisions"]), "failed": str(summary.get("failed", 0))}


SUMMARY_COLUMNS = [("policy", "policy"), ("hold", "δ"), ("n", "episodes"), ("cf", "CF"),
                   ("mu", "μ [m/s]"), ("sigma", "σ [m/s]"), ("sys", "all-vehicle μ [m/s]"),
                   ("jumps", "jumps>4"), ("coll", "collisions"), ("failed", "failed")]


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="carp/Ring-v0", help="registered scenario id")
    p.add_argument("--backend", default="numpy", help="simulation backend (numpy, sumo, traci)")
    p.add_argument("--seed", type=int, default=0, help="run seed; episode seeds derive from it")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


def build_parser() -> argparse.ArgumentParser:
    from carp_bench import __version__

    parser = argparse.ArgumentParser(prog="carp-bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"carp-bench {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    ev = sub.add_parser("evaluate", help="score a policy and print CF / μ / σ")
    ev.add_argument("policy", help="policy name (see `carp-bench list`)")
    ev.add_argument("--hold-steps", type=int, nargs="+", default=[50],
                    help="hold length(s) δ in simulation steps (e.g. 50 70 100)")
    ev.add_argument("--episodes", type=int, default=20)
    ev.add_argument("--speed", type=float, default=None, help="osl: the constant advice [m/s]")
    ev.add_argument("--offset", type=float, default=None,
                    help="fix every driver's intentional offset [m/s] (default: sampled)")
    ev.add_argument("--reaction-time", type=float, default=None,
                    help="fix every driver's reaction time [s] (default: sampled)")
    ev.add_argument("--json", type=Path, default=None, help="write per-episode records here")
    _add_common(ev)

    sw = sub.add_parser("osl-sweep", help="find the best constant advice by sweep")
    sw.add_argument("--hold-steps", type=int, default=50)
    sw.add_argument("--episodes", type=int, default=10, help="episodes per speed")
    sw.add_argument("--speeds", type=_speeds, default=_speeds("4:14:0.25"),
                    help="START:STOP:STEP or a comma list [m/s]")
    sw.add_argument("--json", type=Path, default=None)
    sw.add_argument("--plot", type=Path, default=None, help="PNG of the curve (needs matplotlib)")
    _add_common(sw)

    sub.add_parser("list", help="registered scenarios and policies")

    for name, (configure, _) in SUBCOMMANDS.items():
        configure(sub.add_parser(name))
    return parser


def _fixed_traits(args, rng_seed: int, episodes: int):
    """Per-episode traits when the user fixed some trait values, else None (sampled)."""
    if args.offset is None and args.reaction_time is None:
        return None
    from carp_bench.behaviour.driver import DEFAULT_TRAITS, DriverTraits

    rng = np.random.default_rng(rng_seed)
    out = []
    for _ in range(episodes):
        sampled = DEFAULT_TRAITS.sample(rng)
        t = DriverTraits(
            reaction_time_s=args.reaction_time if args.reaction_time is not None
            else sampled.reaction_time_s,
            offset_mps=args.offset if args.offset is not None else sampled.offset_mps)
        out.append(DEFAULT_TRAITS.validate(t))
    return out


def _cmd_evaluate(args) -> int:
    from carp_bench.evaluation import evaluate
    from carp_bench.policies import make_policy
    from carp_bench.scenarios import get_scenario

    scenario = get_scenario(args.scenario)
    rows, results = [], []
    for hold in args.hold_steps:
        options = {"speed_mps": args.speed} if args.speed is not None else {}
        policy = make_policy(args.policy, scenario, hold, **options)
        traits = _fixed_traits(args, args.seed, args.episodes)
        res = evaluate(policy, scenario, hold, args.episodes, args.seed, traits=traits,
                       backend=args.backend, progress=not args.no_progress)
        rows.append(summary_row(args.policy, hold, res.summary))
        results.append(res.to_dict())
    print(f"{scenario.id}  backend={args.backend}  seed={args.seed}")
    print(format_table(rows, SUMMARY_COLUMNS))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = results[0] if len(results) == 1 else {"runs": results}
        if len(results) > 1:  # one flat list as well, so every record is easy to find
            payload["episodes"] = [e for r in results for e in r["episodes"]]
        args.json.write_text(json.dumps(payload, indent=1))
        print(f"wrote {args.json}")
    return 0


def _cmd_osl_sweep(args) -> int:
    from carp_bench.evaluation import osl_sweep

    curve = osl_sweep(args.scenario, args.hold_steps, args.speeds, args.episodes, args.seed,
                      backend=args.backend, progress=not args.no_progress)
    best = max(curve, key=lambda c: c["system_mean_speed_mps"])
    rows = [{"speed": f"{c['speed_mps']:.2f}",
             "sys": f"{c['system_mean_speed_mps']:.3f} ± {c['system_mean_speed_std']:.3f}",
             "cf": f"{c['cf']:.2f}", "mu": f"{c['mu']:.2f}", "sigma": f"{c['sigma']:.2f}",
             "best": "<- best" if c is best else ""} for c in curve]
    print(f"OSL sweep on {args.scenario}, δ={args.hold_steps}, {args.episodes} episodes per "
          "speed, offset-0 drivers")
    print(format_table(rows, [("speed", "advice [m/s]"), ("sys", "all-vehicle μ [m/s]"),
                              ("cf", "ego CF"), ("mu", "ego μ"), ("sigma", "ego σ"),
                              ("best", "")]))
    print(f"best constant advice: {best['speed_mps']:.2f} m/s "
          f"(all-vehicle mean speed {best['system_mean_speed_mps']:.3f} m/s)")
    if args.json:
        args.json.write_text(json.dumps({"curve": curve, "best_speed_mps": best["speed_mps"]},
                                        indent=1))
    if args.plot:
        from carp_bench.plots import plot_osl_curve

        plot_osl_curve(curve, best, args.plot, title=f"OSL sweep, {args.scenario}")
        print(f"wrote {args.plot}")
    return 0


def _cmd_list(args) -> int:
    from carp_bench.policies import policy_names
    from carp_bench.scenarios import get_scenario, scenario_ids

    print("scenarios:")
    for sid in scenario_ids():
        print(f"  {sid}: {get_scenario(sid).description}")
    print("policies: " + ", ".join(policy_names()))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    load_extensions()
    parser = build_parser()
    args = parser.parse_args(argv)
    handlers = {"evaluate": _cmd_evaluate, "osl-sweep": _cmd_osl_sweep, "list": _cmd_list}
    handlers.update({name: run for name, (_, run) in SUBCOMMANDS.items()})
    try:
        return handlers[args.command](args)
    except (ValueError, TypeError) as err:
        print(f"carp-bench: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    # Run the imported module's main, not this __main__ copy, so that the extension
    # modules register their subcommands where main() looks for them.
    from carp_bench.cli import main as _main

    sys.exit(_main())
