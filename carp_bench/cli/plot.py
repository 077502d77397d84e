"""``carp-bench plot FIGURE``: an episode of a leaderboard result (re-simulated from its
seed with the trajectory recorded), or the DTI latent spaces."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from carp_bench.cli.common import Command, output_file, positive_int
from carp_bench.leaderboard.diagrams import DIAGRAMS

__all__ = ["COMMANDS", "FIGURES"]

#: The episode diagrams of a result file (they need RESULT and --episode), and the DTI latents.
FIGURES = DIAGRAMS + ("dti-latents",)


def _configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("figure", choices=FIGURES)
    p.add_argument("result", type=Path, nargs="?", default=None,
                   help="speed-time, position-time: the result file")
    p.add_argument("--episode", type=int, default=None,
                   help="speed-time, position-time: protocol episode index")
    p.add_argument("--hold-steps", type=positive_int, default=None,
                   help="hold length δ (default: the result's first; dti-latents: 50)")
    p.add_argument("--out", type=output_file, default=None, help="PNG path")
    p.add_argument("--submission", type=Path, default=None,
                   help="the result's submission directory (default: the recorded path)")
    p.add_argument("--trust-code", action="store_true",
                   help="allow a Python entry-point submission (runs its code)")
    p.add_argument("--path", type=Path, nargs=2, default=None, metavar=("REACTION", "OFFSET"),
                   help="dti-latents: folders of the two DTI models (default: the shipped ones)")


def _run(args) -> int:
    from carp_bench.extras import require_extras

    require_extras("viz", for_what="carp-bench plot")
    if args.figure == "dti-latents":
        from carp_bench.baselines import baseline_dir, shipped_holds
        from carp_bench.training.dti import plot_latents

        given = [flag for flag, value in (("RESULT", args.result), ("--episode", args.episode),
                                          ("--submission", args.submission)) if value is not None]
        if given:
            raise ValueError(f"plot dti-latents takes no {', '.join(given)} (they are the "
                             f"episode diagrams'); allowed: --hold-steps, --path, --out")
        hold = args.hold_steps or 50
        folders = args.path or [baseline_dir(f"dti-{t}", hold) for t in ("reaction", "offset")]
        if args.path is None and not all(Path(f).is_dir() for f in folders):
            shipped = shipped_holds("dti-reaction")
            raise ValueError(f"--hold-steps {hold} has no shipped DTI models; allowed: "
                             f"--hold-steps in {shipped}, or --path REACTION OFFSET (folders "
                             "that carp-bench train dti wrote)")
        out = plot_latents(folders, hold, args.out or Path(f"dti-latents-d{hold}.png"))
        print(f"wrote {out}")
        return 0
    missing = [name for name, value in (("RESULT", args.result), ("--episode", args.episode))
               if value is None]
    if missing:
        raise ValueError(f"plot {args.figure} needs: {', '.join(missing)}")
    from carp_bench.leaderboard.diagrams import episode_diagram, records_agree
    from carp_bench.leaderboard.render import read_result

    result = read_result(args.result)
    hold = args.hold_steps or result["hold_steps"][0]
    out = args.out or Path(f"{result['submission']['name']}_{args.figure}_d{hold}_ep{args.episode}.png")
    png, record, fresh = episode_diagram(args.figure, args.result, args.episode, out, hold,
                                         args.submission, args.trust_code)
    if not records_agree(record, fresh):
        print(f"warning: the re-simulated episode differs from the record (recorded CF "
              f"{record.get('cf')}, now {fresh.get('cf')})", file=sys.stderr)
    print(f"wrote {png}")
    return 0


COMMANDS = (
    Command("plot", "draw a speed-time or position-time diagram of a result's episode, or "
                    "the DTI latents",
            "carp-bench plot speed-time leaderboards/carp/Ring-v0/osl.json --episode 3 "
            "--hold-steps 50\n"
            "carp-bench plot dti-latents --hold-steps 50 --out dti.png",
            _configure, _run),
)
