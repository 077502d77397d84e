"""``carp-bench submit | leaderboard | verify | export-sb3``: the leaderboard's commands
(``carp-bench plot`` draws a result's episodes, see :mod:`carp_bench.cli.plot`)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from carp_bench.cli.common import (Command, add_executor, add_progress, add_scenario, format_table,
                                   output_dir, output_file, positive_int)

__all__ = ["COMMANDS"]

_DEFAULT_DIR = Path("leaderboards")  # leaderboard.board.DEFAULT_LEADERBOARD_DIR, not imported here
_RESCORE_BACKENDS = ("numpy", "numba")  # leaderboard.scorer.RESCORE_BACKENDS, not imported here


def _add_executor(p: argparse.ArgumentParser) -> None:
    add_executor(p)
    p.add_argument("--trust-code", action="store_true",
                   help="allow Python entry-point submissions (runs their code)")


def _configure_submit(p: argparse.ArgumentParser) -> None:
    p.description = "Score submissions under their scenario's protocol and write the results."
    p.add_argument("paths", nargs="*", type=Path, help="submission directories")
    p.add_argument("--builtin", action="append", feeds="policy", default=[], metavar="NAME",
                   help="score the registered policy NAME (writes its manifest under "
                        "LEADERBOARD_DIR/submissions/NAME for carp/Ring-v0, "
                        "LEADERBOARD_DIR/submissions/SCENARIO/NAME for another, if "
                        "missing); 'all': every registered policy that loads (learned "
                        "baselines without weights are skipped)")
    p.add_argument("--only-missing", action="store_true",
                   help="skip submissions whose result exists for the same submission and "
                        "protocol hashes")
    add_scenario(p, help="scenario of --builtin manifests")
    p.add_argument("--protocol", default=None, metavar="ID",
                   help="score under this protocol of the submission's scenario (default: "
                        "the scenario's own, e.g. carp/Ring-v0/leaderboard; "
                        "carp/Ring-v0/history-leaderboard allows observe_history); its "
                        "results go to its own board")
    p.add_argument("--leaderboard-dir", type=Path, default=_DEFAULT_DIR,
                   help="the board's folder: result files, README.md, plots")
    p.add_argument("--out", type=output_file, default=None, help="result file (one submission only)")
    p.add_argument("--episodes", type=int, default=None,
                   help="score only the first N protocol episodes (a trial run, not ranked)")
    p.add_argument("--hold-steps", type=int, nargs="+", default=None,
                   help="score only these hold lengths (not ranked)")
    p.add_argument("--step-budget-s", type=float, feeds="step_time_budget_s", default=None,
                   help="override the per-call time budget (not ranked)")
    p.add_argument("--replace", action="store_true",
                   help="replace a board entry of the same name that holds a different "
                        "submission (another hash or other authors); without it that is refused")
    p.add_argument("--no-resume", action="store_true", help="ignore a partial run and start over")
    p.add_argument("--no-render", action="store_true", help="do not re-render the board")
    add_progress(p)
    _add_executor(p)


def _summary_lines(result: dict) -> list[str]:
    """The result's table: per hold length, the board's score (CF, or the system score of a
    penetration task, :func:`~carp_bench.leaderboard.protocol.board_score`) with the IQM
    and its confidence interval, then the CLI's metrics (from the metrics table)."""
    from carp_bench.leaderboard.protocol import board_of, board_score
    from carp_bench.scoring.metrics import metric

    score = board_score(board_of(result))
    names = ((score, "mu", "sigma", "collided", "advice_jumps") if score == "cf" else
             (score, "advised_cf", "system_mean_speed_mps", "collided", "advice_jumps"))
    rows = []
    for h in result["hold_steps"]:
        a = result["results"][str(h)]["aggregates"]
        row = {"h": str(h), "n": f"{a['episodes_ok']}/{a['episodes']}"}
        if score in a:
            lo, hi = a[score]["iqm_ci"]
            row["iqm"] = f"{a[score]['iqm']:.2f} [{lo:.2f}, {hi:.2f}]"
            row.update((n, metric(n).format(a.get(metric(n).aggregate_key))) for n in names)
        rows.append(row)
    label = "CF" if score == "cf" else metric(score).label
    columns = [("h", "δ"), (score, metric(score).label), ("iqm", f"IQM {label} [95% CI]")]
    columns += [(n, metric(n).label) for n in names[1:]] + [("n", "episodes ok")]
    return [format_table(rows, columns)]


def _run_submit(args) -> int:
    from tqdm.auto import tqdm

    from carp_bench.extras import require_extras

    if not (args.no_render or args.episodes or args.hold_steps or args.step_budget_s):
        require_extras("viz", for_what="carp-bench submit (re-rendering the board's CF "
                                       "plots; --no-render skips them)")
    from carp_bench.leaderboard.board import submit

    fresh_board = not args.leaderboard_dir.is_dir()
    bar = None

    def on_start(job):
        nonlocal bar
        print(f"scoring {job.submission.name!r} ({job.submission.kind}, sha256 "
              f"{job.submission.hash[:12]}) on {job.protocol.full_id}: {len(job.hold_steps)} "
              f"hold lengths x {len(job.protocol.episodes)} episodes, executor {args.executor}",
              file=sys.stderr)
        bar = tqdm(total=None, unit="batch", disable=args.no_progress, file=sys.stderr,
                   leave=False)

    def on_chunk(chunk, done, total):
        bar.total = total
        bar.n = done
        bar.refresh()

    def on_outcome(outcome):
        if outcome.skipped:
            return
        bar.close()
        result, out = outcome.result, outcome.out
        shown = str(out.resolve()) if fresh_board else _shown(out)  # outside a checkout: in full
        print(f"{outcome.job.submission.name}: {len(result['episodes'])} episodes in "
              f"{outcome.seconds:.1f} s; wrote {shown}")
        print("\n".join(_summary_lines(result)))
        if not outcome.complete:
            failed = outcome.failed
            print(f"INCOMPLETE: {len(failed)} episode(s) failed, e.g. episode "
                  f"{failed[0]['episode']} (δ={failed[0]['hold_steps']}): {failed[0]['reason']}")
        if not outcome.ranked:
            print(f"(reduced protocol {outcome.job.protocol.full_id}: not ranked on the board)")

    try:
        report = submit(args.paths, args.builtin, scenario=args.scenario, protocol=args.protocol,
                        leaderboard_dir=args.leaderboard_dir, out=args.out,
                        episodes=args.episodes, hold_steps=args.hold_steps,
                        step_budget_s=args.step_budget_s, replace=args.replace,
                        only_missing=args.only_missing, resume=not args.no_resume,
                        render=not args.no_render, trust_code=args.trust_code,
                        executor=args.executor, workers=args.workers, address=args.address,
                        on_start=on_start, on_chunk=on_chunk, on_outcome=on_outcome)
    finally:
        if bar is not None:
            bar.close()
    if report.board is not None:
        print(_board_summary(report.board))
    return report.status


def _shown(path: Path) -> str:
    """A path as printed: relative inside the working directory, else absolute."""
    try:
        return path.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return str(path.resolve())


def _board_summary(summary: dict) -> str:
    """A few lines: what was ranked, what was skipped, the paths written."""
    lines = []
    for sc, holds in summary["ranked"].items():
        lines.append(f"{sc}: " + ", ".join(f"δ={h}: {n} ranked" for h, n in holds.items()))
    lines.append(f"{summary['results']} result file(s) rendered")
    for path, why in summary["skipped"]:
        lines.append(f"skipped {path} (cannot be rendered: {why})")
    lines += [f"wrote {_shown(p)}" for p in [summary["readme"], *summary["plots"]]]
    return "\n".join(lines)


def _configure_leaderboard(p: argparse.ArgumentParser) -> None:
    p.description = "Render LEADERBOARD_DIR/README.md and the CF plots from the result files."
    p.add_argument("--leaderboard-dir", type=Path, default=_DEFAULT_DIR,
                   help="the board's folder: result files, README.md, plots")
    p.add_argument("--no-plot", action="store_true",
                   help="do not draw the CF plots (links the ones already there)")


def _run_leaderboard(args) -> int:
    from carp_bench.extras import require_extras
    from carp_bench.leaderboard.render import render_board

    if not args.no_plot:
        require_extras("viz", for_what="carp-bench leaderboard (its CF plots; --no-plot "
                                       "skips them)")
    print(_board_summary(render_board(args.leaderboard_dir, plot=not args.no_plot)))
    return 0


def _configure_verify(p: argparse.ArgumentParser) -> None:
    p.description = ("Check result files: protocol, submission hash, aggregates, and that "
                     "re-scoring gives the same numbers (the re-scoring of all the files runs "
                     "in one set of workers).")
    p.add_argument("files", nargs="*", type=Path,
                   help="result files (default: every one under --leaderboard-dir)")
    p.add_argument("--leaderboard-dir", type=Path, default=_DEFAULT_DIR,
                   help="the board's folder: result files, README.md, plots")
    p.add_argument("--submission", type=Path, default=None,
                   help="the submission directory (default: the path recorded in the result)")
    p.add_argument("--no-rescore", action="store_true", help="skip re-running the protocol")
    p.add_argument("--sample", type=positive_int, default=None, metavar="K",
                   help="re-score only K batches per hold length (a quick spot check)")
    p.add_argument("--episodes-per-batch", type=positive_int, default=None, metavar="N",
                   help="re-score only the first N episodes of each re-scored batch (every "
                        "batch, or the --sample ones) and compare them with their stored "
                        "records (a quicker spot check; an episode's record does not depend "
                        "on the batch it shares). Default: every episode")
    p.add_argument("--hold-steps", type=positive_int, nargs="+", default=None, metavar="δ",
                   help="re-score only the batches of these hold lengths (each one of every "
                        "file's). Default: all of a file's")
    p.add_argument("--backend", choices=_RESCORE_BACKENDS, default=None,
                   help="re-score on this execution of the model instead of the protocol's "
                        "(numba: a numpy board in a fraction of the time; the records then "
                        "agree to a relative 1e-9, not necessarily to the bit)")
    _add_executor(p)


def _run_verify(args) -> int:
    from carp_bench.leaderboard.render import load_results
    from carp_bench.leaderboard.scorer import verify_many

    files = args.files or [args.leaderboard_dir / r["_path"] for r in load_results(args.leaderboard_dir)]
    if not files:
        raise ValueError(f"no result files under {args.leaderboard_dir}")
    start = time.perf_counter()
    # one set of re-scoring tasks for all the files: the workers start once
    reports = verify_many(files, submission=args.submission, trust_code=args.trust_code,
                          rescore=not args.no_rescore, executor=args.executor,
                          workers=args.workers, address=args.address, sample=args.sample,
                          episodes_per_batch=args.episodes_per_batch,
                          hold_steps=args.hold_steps, backend=args.backend,
                          on_report=lambda report: print(report, flush=True))
    failed = sum(not r.ok for r in reports)
    print(f"{len(reports)} result file(s) checked in {time.perf_counter() - start:.1f} s"
          + (f"; {failed} FAILED" if failed else ": all OK"))
    return 1 if failed else 0


def _configure_export(p: argparse.ArgumentParser) -> None:
    p.description = ("Export a Stable-Baselines3 model (your own: loading it unpickles it) "
                     "to a safe submission directory.")
    p.add_argument("model", type=Path, feeds="model_path", help="SB3 .zip")
    p.add_argument("out_dir", type=output_dir, help="the submission directory to write")
    p.add_argument("--format", choices=("onnx", "safetensors"), default="onnx",
                   help="the policy file's format")
    p.add_argument("--name", required=True, help="the submission's name on the board")
    p.add_argument("--authors", nargs="+", required=True, help="one or more names")
    p.add_argument("--contact", required=True, help="an e-mail address or an http(s) URL")
    add_scenario(p)
    p.add_argument("--hold-steps", type=int, nargs="+", default=None,
                   help="hold lengths the exported policy is scored at (default: the "
                        "scenario's protocol's, e.g. 50 70 100)")
    p.add_argument("--algo", default=None, help="PPO, A2C, DQN, TRPO (default: try each)")
    p.add_argument("--observe-traits", action="store_true",
                   help="the model observes the true driver traits (privileged)")
    p.add_argument("--description", default="", help="one line about the method")
    p.add_argument("--overwrite", action="store_true",
                   help="write into OUT_DIR even if it already holds a submission")


def _run_export(args) -> int:
    from carp_bench.extras import require_extras

    require_extras(*(("train", "leaderboard") if args.format == "onnx" else ("train",)),
                   for_what=f"carp-bench export-sb3 --format {args.format}")
    from carp_bench.leaderboard.export import export_sb3

    out = export_sb3(args.model, args.out_dir, name=args.name, authors=args.authors,
                     contact=args.contact, scenario=args.scenario, hold_steps=args.hold_steps,
                     fmt=args.format, algo=args.algo, observe_traits=args.observe_traits,
                     description=args.description, overwrite=args.overwrite)
    print(f"wrote {out / 'manifest.json'}; score it with `carp-bench submit {out}`")
    return 0


COMMANDS = (
    Command("submit", "score submissions under their scenario's protocol and write the results",
            "carp-bench submit path/to/my-submission\n"
            "carp-bench submit --builtin osl --builtin rp\n"
            "carp-bench submit my-sub --episodes 20 --hold-steps 50   # a trial run, not ranked\n"
            "carp-bench submit --builtin reaction-offset --scenario carp/Ring-v0 \\\n"
            "    --protocol carp/Ring-v0/history-leaderboard",
            _configure_submit, _run_submit),
    Command("leaderboard", "render leaderboards/README.md and the CF plots from the results",
            "carp-bench leaderboard --leaderboard-dir leaderboards",
            _configure_leaderboard, _run_leaderboard),
    Command("verify", "check result files and re-score them",
            "carp-bench verify leaderboards/carp/Ring-v0/osl.json\n"
            "carp-bench verify --sample 2          # every result, a spot check of 2 batches\n"
            "carp-bench verify --sample 1 --episodes-per-batch 2   # 2 episodes of 1 batch per δ",
            _configure_verify, _run_verify),
    Command("export-sb3", "export a Stable-Baselines3 model to a safe submission directory",
            'carp-bench export-sb3 model.zip my-sub --name mine --authors "A. B." '
            "--contact a@b.c",
            _configure_export, _run_export),
)
