"""``carp-bench submit | leaderboard | verify | export-sb3``: the leaderboard's commands
(``carp-bench plot`` draws a result's episodes, see :mod:`carp_bench.cli.plot`)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from carp_bench.cli.common import (Command, add_executor, add_progress, add_scenario, format_table,
                                   positive_int)

__all__ = ["COMMANDS"]

_DEFAULT_DIR = Path("leaderboards")


def _add_executor(p: argparse.ArgumentParser) -> None:
    add_executor(p)
    p.add_argument("--trust-code", action="store_true",
                   help="allow Python entry-point submissions (runs their code)")


def _configure_submit(p: argparse.ArgumentParser) -> None:
    p.description = "Score submissions under their scenario's protocol and write the results."
    p.add_argument("paths", nargs="*", type=Path, help="submission directories")
    p.add_argument("--builtin", action="append", default=[], metavar="NAME",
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
    p.add_argument("--out", type=Path, default=None, help="result file (one submission only)")
    p.add_argument("--episodes", type=int, default=None,
                   help="score only the first N protocol episodes (a trial run, not ranked)")
    p.add_argument("--hold-steps", type=int, nargs="+", default=None,
                   help="score only these hold lengths (not ranked)")
    p.add_argument("--step-budget-s", type=float, default=None,
                   help="override the per-call time budget (not ranked)")
    p.add_argument("--replace", action="store_true",
                   help="replace a board entry of the same name that holds a different "
                        "submission (another hash or other authors); without it that is refused")
    p.add_argument("--no-resume", action="store_true", help="ignore a partial run and start over")
    p.add_argument("--no-render", action="store_true", help="do not re-render the board")
    add_progress(p)
    _add_executor(p)


def builtin_submission_dir(root: Path, name: str, scenario_id: str) -> Path:
    """Where the built-in policy ``name``'s manifest for ``scenario_id`` lives:
    ``submissions/NAME`` for ``carp/Ring-v0`` (where they were first published; their
    results name that path), ``submissions/<scenario id>/NAME`` for every other."""
    from carp_bench.leaderboard.render import FIRST_BOARD

    base = Path(root) / "submissions"
    return base / name if scenario_id == FIRST_BOARD else base / scenario_id / name


def _builtin_manifest(name: str, scenario_id: str, root: Path) -> Path | None:
    """Write (or refresh) the manifest of a registered policy for ``scenario_id`` (at
    :func:`builtin_submission_dir`).

    ``hold_steps`` is refreshed to the hold lengths the policy can be made for now (a
    learned baseline may ship weights for some first), ``observe_traits`` to whether
    the policy observes the true traits (the board marks such a policy privileged), and
    ``observe_history`` to whether it observes the last hold's per-step states; other
    fields of an existing manifest are kept. None (and a message) if it can be made for
    none.
    """
    import json

    from carp_bench.leaderboard.submission import write_manifest
    from carp_bench.policies import make_policy, policy_names
    from carp_bench.scenarios import get_scenario

    if name not in policy_names():
        raise ValueError(f"policy={name!r} is unknown; allowed: {policy_names()}")
    from carp_bench.baselines import LEARNED_BASELINES, SHIPPED_SCENARIO

    sc = get_scenario(scenario_id)
    # the shipped learned baselines off their ring: its weights, scored as a transfer
    transfer = sc.id != SHIPPED_SCENARIO and name in (*LEARNED_BASELINES, "shared")
    options = {"weights_of": SHIPPED_SCENARIO} if transfer else {}
    holds, reasons, privileged, history = [], [], False, False
    for h in sc.hold_steps_allowed:
        try:
            policy = make_policy(name, sc, h, **options)
        except Exception as err:  # whatever the factory raises: the policy is not ready
            reasons.append(f"δ={h}: {type(err).__name__}: {err}")
            continue
        holds.append(h)
        privileged |= bool(getattr(policy, "observe_traits", False))
        history |= bool(getattr(policy, "observe_history", False))
    if not holds:
        print(f"skipped {name}: " + "; ".join(reasons))
        return None
    sub = builtin_submission_dir(root, name, sc.id)
    path = sub / "manifest.json"
    fields = json.loads(path.read_text()) if path.exists() else dict(
        name=name, authors=["carp-bench developers"],
        contact="https://github.com/carp-bench/carp-bench/issues", scenario=sc.id,
        kind="builtin", policy={"name": name, **({"options": options} if options else {})},
        description=f"The built-in policy {name!r}" + (
            f" with its {SHIPPED_SCENARIO} weights (a transfer)." if transfer else "."))
    if (fields.get("hold_steps") != holds or not path.exists()
            or bool(fields.get("observe_traits", False)) != privileged
            or bool(fields.get("observe_history", False)) != history):
        fields["hold_steps"] = holds
        for flag, on in (("observe_traits", privileged), ("observe_history", history)):
            if on:
                fields[flag] = True
            else:
                fields.pop(flag, None)
        write_manifest(sub, **fields)
        print(f"wrote {path} (hold_steps {holds}{', observes the true traits' if privileged else ''})")
    return sub


def _trained_manifest(root: Path) -> None:
    """A folder of a trained baseline (``d<δ>/config.json``, as ``reproduce table1
    --from-scratch`` and ``train --out`` write) without a manifest gets one of kind
    ``trained``, named after the folder and its parent (e.g. ``scratch-rp``), for the hold
    lengths it holds and the scenario it was trained on."""
    import json
    import re

    from carp_bench.leaderboard.submission import write_manifest

    if (root / "manifest.json").exists() or not root.is_dir():
        return
    holds = sorted(int(p.parent.name[1:]) for p in root.glob("d*/config.json")
                   if p.parent.name[1:].isdigit())
    if not holds:
        return
    name = re.sub(r"[^A-Za-z0-9_.-]", "-", f"{root.resolve().parent.name}-{root.name}")[:64]
    config = json.loads((root / f"d{holds[0]}" / "config.json").read_text())
    write_manifest(root, name=name, authors=["carp-bench user"],
                   contact="https://github.com/carp-bench/carp-bench",
                   scenario=config.get("scenario", "carp/Ring-v0"),
                   hold_steps=holds, kind="trained",
                   policy={str(h): {"path": f"d{h}"} for h in holds},
                   description=f"Trained from scratch ({root.name}); edit this manifest's "
                               "name, authors and contact before publishing it.")
    print(f"wrote {root / 'manifest.json'} (kind trained, name {name!r}, hold_steps {holds})")


def _summary_lines(result: dict) -> list[str]:
    """The result's table: per hold length, the CLI's metrics (from the metrics table) and
    the IQM of CF with its confidence interval."""
    from carp_bench.scoring.metrics import metric

    names = ("cf", "mu", "sigma", "collided", "advice_jumps")
    rows = []
    for h in result["hold_steps"]:
        a = result["results"][str(h)]["aggregates"]
        row = {"h": str(h), "n": f"{a['episodes_ok']}/{a['episodes']}"}
        if "cf" in a:
            lo, hi = a["cf"]["iqm_ci"]
            row["iqm"] = f"{a['cf']['iqm']:.2f} [{lo:.2f}, {hi:.2f}]"
            row.update((n, metric(n).format(a.get(metric(n).aggregate_key))) for n in names)
        rows.append(row)
    columns = [("h", "δ"), ("cf", metric("cf").label), ("iqm", "IQM CF [95% CI]")]
    columns += [(n, metric(n).label) for n in names[1:]] + [("n", "episodes ok")]
    return [format_table(rows, columns)]


def _run_submit(args) -> int:
    from tqdm.auto import tqdm

    from carp_bench.extras import require_extras

    if not (args.no_render or args.episodes or args.hold_steps or args.step_budget_s):
        require_extras("viz", for_what="carp-bench submit (re-rendering the board's CF "
                                       "plots; --no-render skips them)")
    from carp_bench.leaderboard.protocol import get_protocol
    from carp_bench.leaderboard.render import render_board
    from carp_bench.leaderboard.scorer import check_protocol, plan, result_path, resumable, score
    from carp_bench.leaderboard.submission import load_submission

    from carp_bench.leaderboard.submission import SubmissionError, check_board_entry
    from carp_bench.policies import policy_names

    fresh_board = not args.leaderboard_dir.is_dir()
    names = [n for b in args.builtin for n in (policy_names() if b == "all" else [b])]
    optional = {n for n in names if "all" in args.builtin and n not in args.builtin}
    paths = list(args.paths)
    for n in dict.fromkeys(names):
        sub_dir = _builtin_manifest(n, args.scenario, args.leaderboard_dir)
        if sub_dir is not None:
            paths.append(sub_dir)
        elif n not in optional:
            raise ValueError(f"policy {n!r} cannot be made for any hold length of {args.scenario}")
    if not paths:
        raise ValueError("nothing to submit; give submission directories or --builtin NAME")
    if args.out is not None and len(paths) > 1:
        raise ValueError("--out takes one submission only")
    # Every submission is loaded and its name checked before any is scored, so a refusal
    # never comes after a long run of the others.
    jobs = []
    for path in paths:
        _trained_manifest(Path(path))
        try:
            sub = load_submission(path, trust_code=args.trust_code)
        except SubmissionError as err:
            if Path(path).name in optional:
                print(f"skipped {Path(path).name}: {err}")
                continue
            raise
        protocol = get_protocol(sub.scenario_id, args.protocol).subset(
            args.episodes, args.hold_steps, args.step_budget_s)
        try:
            check_protocol(sub, protocol)
        except SubmissionError as err:
            if Path(path).name in optional:  # --builtin all: one for another board
                print(f"skipped {Path(path).name}: {err}")
                continue
            raise
        base = args.leaderboard_dir if protocol.is_published else Path("runs") / "leaderboard"
        out = args.out or result_path(base, protocol.board, sub.name)
        note = check_board_entry(sub, out, replace=args.replace)
        jobs.append((sub, protocol, out, note))
    if jobs and fresh_board:
        print(f"note: {args.leaderboard_dir.resolve()} does not exist and will be created: the "
              "current directory is not a carp-bench checkout (no leaderboards/ here). Results "
              "go to --leaderboard-dir (default ./leaderboards; trial runs with --episodes "
              "or --hold-steps to ./runs/leaderboard).")
    status, rendered = 0, False
    for sub, protocol, out, note in jobs:
        if args.only_missing and _up_to_date(out, sub.hash, protocol.hash):
            print(f"{sub.name}: {out} is up to date (same submission and protocol)")
            continue
        if note:
            print(note)
        holds = [h for h in protocol.hold_steps if h in sub.hold_steps]
        print(f"scoring {sub.name!r} ({sub.kind}, sha256 {sub.hash[:12]}) on {protocol.full_id}: "
              f"{len(holds)} hold lengths x {len(protocol.episodes)} episodes, executor "
              f"{args.executor}", file=sys.stderr)
        if not args.no_resume and (kept := resumable(sub, protocol, out)):
            print(f"resuming: {kept} of {len(plan(sub, protocol))} batches already scored "
                  f"in {out.name}.partial.jsonl")
        bar = tqdm(total=None, unit="batch", disable=args.no_progress, file=sys.stderr, leave=False)

        def on_chunk(chunk, done, total):
            bar.total = total
            bar.n = done
            bar.refresh()

        start = time.perf_counter()
        try:
            result = score(sub, protocol, executor=args.executor, workers=args.workers,
                           address=args.address, out=out, resume=not args.no_resume,
                           on_chunk=on_chunk)
        finally:
            bar.close()
        seconds = time.perf_counter() - start
        n = len(result["episodes"])
        shown = str(out.resolve()) if fresh_board else _shown(out)  # outside a checkout: in full
        print(f"{sub.name}: {n} episodes in {seconds:.1f} s; wrote {shown}")
        print("\n".join(_summary_lines(result)))
        if not result["complete"]:
            failed = [r for r in result["episodes"] if r["status"] != "ok"]
            print(f"INCOMPLETE: {len(failed)} episode(s) failed, e.g. episode "
                  f"{failed[0]['episode']} (δ={failed[0]['hold_steps']}): {failed[0]['reason']}")
            status = 1
        if not protocol.is_published:
            print(f"(reduced protocol {protocol.full_id}: not ranked on the board)")
        elif not args.no_render:
            rendered = True
    if rendered:
        print(_board_summary(render_board(args.leaderboard_dir)))
    return status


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


def _up_to_date(out: Path, submission_hash: str, protocol_hash: str) -> bool:
    import json

    try:
        old = json.loads(out.read_text())
    except (OSError, ValueError):
        return False
    return (old.get("submission", {}).get("hash") == submission_hash
            and old.get("protocol", {}).get("hash") == protocol_hash)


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
                          on_report=lambda report: print(report, flush=True))
    failed = sum(not r.ok for r in reports)
    print(f"{len(reports)} result file(s) checked in {time.perf_counter() - start:.1f} s"
          + (f"; {failed} FAILED" if failed else ": all OK"))
    return 1 if failed else 0


def _configure_export(p: argparse.ArgumentParser) -> None:
    p.description = ("Export a Stable-Baselines3 model (your own: loading it unpickles it) "
                     "to a safe submission directory.")
    p.add_argument("model", type=Path, help="SB3 .zip")
    p.add_argument("out_dir", type=Path, help="the submission directory to write")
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


def _run_export(args) -> int:
    from carp_bench.extras import require_extras

    require_extras(*(("train", "leaderboard") if args.format == "onnx" else ("train",)),
                   for_what=f"carp-bench export-sb3 --format {args.format}")
    from carp_bench.leaderboard.export import export_sb3

    out = export_sb3(args.model, args.out_dir, name=args.name, authors=args.authors,
                     contact=args.contact, scenario=args.scenario, hold_steps=args.hold_steps,
                     fmt=args.format, algo=args.algo, observe_traits=args.observe_traits,
                     description=args.description)
    print(f"wrote {out / 'manifest.json'}; score it with `carp-bench submit {out}`")
    return 0


COMMANDS = (
    Command("submit", "score submissions under their scenario's protocol and write the results",
            "carp-bench submit path/to/my-submission\n"
            "carp-bench submit --builtin osl --builtin rp\n"
            "carp-bench submit my-sub --episodes 20 --hold-steps 50   # a trial run, not ranked\n"
            "carp-bench submit --builtin reaction-offset --protocol carp/Ring-v0/history-leaderboard",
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
