"""Submitting to a board from Python: what ``carp-bench submit`` does, as functions.

:func:`submit` takes submission directories and built-in policy names, writes the
manifests the built-ins and trained folders need, loads and checks every submission
before any is scored, scores each under its protocol (:func:`carp_bench.leaderboard.score`)
and re-renders the board. The policy it applies, the CLI's as well:

* **Where results go.** A published protocol's result goes to
  ``<leaderboard_dir>/<board>/<name>.json`` (:func:`~carp_bench.leaderboard.scorer.result_path`);
  a reduced one's (``episodes``, ``hold_steps`` or ``step_budget_s`` given) to
  ``runs/leaderboard/<board>/<name>.json`` under the working directory, never onto the
  board; ``out`` overrides both (one submission only).
* **Skip.** With ``only_missing``, a submission whose result file holds the same
  submission hash and protocol hash is not scored again (:func:`up_to_date`).
* **Resume.** Batches already in the result's ``.partial.jsonl`` (an interrupted run of
  the same submission and protocol) are kept unless ``resume=False``.
* **Incomplete.** A result with failed episodes is written and reported
  (:attr:`SubmitOutcome.complete` false); :attr:`SubmitReport.status` is then 1, the
  CLI's exit status.
* **Refusals.** A name reserved for a built-in, or a board entry of another submission
  without ``replace``, raise :class:`~carp_bench.leaderboard.submission.SubmissionError`
  before anything is scored. Under ``builtin=["all"]``, a registered policy that cannot
  be made (a learned baseline without weights) or that another board's protocol refuses
  is skipped with a message instead.

Example::

    from carp_bench.leaderboard.board import submit
    report = submit(builtin=["osl"], episodes=2, hold_steps=[50], executor="serial")
    outcome = report.outcomes[0]
    print(outcome.out, outcome.result["results"]["50"]["aggregates"]["cf"]["mean"])

Messages (manifests written, skips, resumes) go to ``log`` (default :func:`print`;
``None`` for none); ``on_start``, ``on_chunk`` and ``on_outcome`` follow each
submission's scoring.
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from carp_bench.leaderboard.protocol import Protocol
from carp_bench.leaderboard.submission import Submission
from carp_bench.scenarios import DEFAULT_SCENARIO

__all__ = ["DEFAULT_LEADERBOARD_DIR", "TRIAL_DIR", "BoardJob", "SubmitOutcome", "SubmitReport",
           "builtin_submission_dir", "builtin_manifest", "trained_manifest", "up_to_date",
           "plan_submissions", "score_job", "submit"]

#: Where ``carp-bench submit`` writes published results by default.
DEFAULT_LEADERBOARD_DIR = Path("leaderboards")
#: Where results of reduced (trial) protocols go, under the working directory.
TRIAL_DIR = Path("runs") / "leaderboard"

Log = Callable[[str], None] | None


#: The manifest descriptions of the nulls (:data:`carp_bench.policies.NULL_POLICIES`),
#: the same on every board.
NULL_DESCRIPTIONS = {
    "idm": "Null: no advice, the ego drives as a human (IDM with noise).",
    "best-constant": "Null: constant advice at the scenario's best_constant_mps, the best "
                     "constant advice for the board's score (ego CF, mean over the board's "
                     "hold lengths), found by `carp-bench constant-sweep` on the scenario's "
                     "development protocol, not on the board's episodes.",
}


def _say(log: Log, text: str) -> None:
    if log is not None:
        log(text)


def builtin_submission_dir(root: str | Path, name: str, scenario_id: str) -> Path:
    """Where the built-in policy ``name``'s manifest for ``scenario_id`` lives:
    ``submissions/NAME`` for ``carp/Ring-v0`` (where they were first published; their
    results name that path), ``submissions/<scenario id>/NAME`` for every other."""
    base = Path(root) / "submissions"
    return base / name if scenario_id == "carp/Ring-v0" else base / scenario_id / name


def builtin_manifest(name: str, scenario_id: str, root: str | Path, log: Log = print
                     ) -> Path | None:
    """Write (or refresh) the manifest of the registered policy ``name`` for
    ``scenario_id`` (at :func:`builtin_submission_dir` under ``root``, the leaderboard
    folder); return its submission directory.

    ``hold_steps`` is refreshed to the hold lengths the policy can be made for now (a
    learned baseline may ship weights for some first), ``observe_traits`` to whether
    the policy observes the true traits (the board marks such a policy privileged), and
    ``observe_history`` to whether it observes the last hold's per-step states; other
    fields of an existing manifest are kept. None (and a message) if it can be made for
    none. Raises ``ValueError`` for a name no policy is registered under.
    """
    from carp_bench.baselines import LEARNED_BASELINES, SHARED_ADVISOR_NAME, shipped_for
    from carp_bench.leaderboard.protocol import board_hold_steps
    from carp_bench.leaderboard.submission import write_manifest
    from carp_bench.policies import make_policy, policy_names
    from carp_bench.scenarios import get_scenario

    if name not in policy_names():
        raise ValueError(f"policy={name!r} is unknown; allowed: {policy_names()}")
    sc = get_scenario(scenario_id)
    # a shipped learned baseline on a road it has no weights for: the weights it has of a
    # scenario of the road's version (carp/Ring-v1's on a version-1 road), else the first
    # scenario's, scored as a transfer
    folder = SHARED_ADVISOR_NAME if name == "shared" else name
    shipped = shipped_for(folder) if name in (*LEARNED_BASELINES, "shared") else []
    transfer = bool(shipped) and sc.id not in shipped
    version = sc.id.rsplit("-v", 1)[1]
    weights_of = (next((s for s in shipped if s.rsplit("-v", 1)[1] == version), shipped[0])
                  if transfer else None)
    options = {"weights_of": weights_of} if transfer else {}
    holds, reasons, privileged, history = [], [], False, False
    for h in board_hold_steps(sc.id):  # the board's (a penetration task's: δ = 50 only)
        try:
            policy = make_policy(name, sc, h, **options)
        except Exception as err:  # whatever the factory raises: the policy is not ready
            reasons.append(f"δ={h}: {type(err).__name__}: {err}")
            continue
        holds.append(h)
        privileged |= bool(getattr(policy, "observe_traits", False))
        history |= bool(getattr(policy, "observe_history", False))
    if not holds:
        _say(log, f"skipped {name}: " + "; ".join(reasons))
        return None
    sub = builtin_submission_dir(root, name, sc.id)
    path = sub / "manifest.json"
    fields = json.loads(path.read_text()) if path.exists() else dict(
        name=name, authors=["carp-bench developers"],
        contact="https://github.com/carp-bench/carp-bench/issues", scenario=sc.id,
        kind="builtin", policy={"name": name, **({"options": options} if options else {})},
        description=NULL_DESCRIPTIONS.get(name, f"The built-in policy {name!r}" + (
            f" with its {weights_of} weights (a transfer)." if transfer else ".")))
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
        _say(log, f"wrote {path} (hold_steps {holds}"
                  f"{', observes the true traits' if privileged else ''})")
    return sub


def trained_manifest(root: str | Path, log: Log = print) -> Path | None:
    """Give a folder of a trained baseline (``d<δ>/config.json``, as ``reproduce table1
    --from-scratch`` and ``train --out`` write) without a manifest one of kind
    ``trained``, named after the folder and its parent (e.g. ``scratch-rp``), for the hold
    lengths it holds and the scenario it was trained on. Returns the manifest written,
    or None where the folder has a manifest already or is no trained folder."""
    from carp_bench.leaderboard.submission import write_manifest

    root = Path(root)
    if (root / "manifest.json").exists() or not root.is_dir():
        return None
    holds = sorted(int(p.parent.name[1:]) for p in root.glob("d*/config.json")
                   if p.parent.name[1:].isdigit())
    if not holds:
        return None
    name = re.sub(r"[^A-Za-z0-9_.-]", "-", f"{root.resolve().parent.name}-{root.name}")[:64]
    config = json.loads((root / f"d{holds[0]}" / "config.json").read_text())
    path = write_manifest(root, name=name, authors=["carp-bench user"],
                          contact="https://github.com/carp-bench/carp-bench",
                          scenario=config.get("scenario", "carp/Ring-v0"),
                          hold_steps=holds, kind="trained",
                          policy={str(h): {"path": f"d{h}"} for h in holds},
                          description=f"Trained from scratch ({root.name}); edit this "
                                      "manifest's name, authors and contact before "
                                      "publishing it.")
    _say(log, f"wrote {root / 'manifest.json'} (kind trained, name {name!r}, hold_steps {holds})")
    return path


def up_to_date(out: str | Path, submission_hash: str, protocol_hash: str) -> bool:
    """Whether the result file ``out`` holds a result of this submission under this
    protocol (both by hash); False where it is missing or unreadable."""
    try:
        old = json.loads(Path(out).read_text())
    except (OSError, ValueError):
        return False
    return (old.get("submission", {}).get("hash") == submission_hash
            and old.get("protocol", {}).get("hash") == protocol_hash)


@dataclass(frozen=True)
class BoardJob:
    """One submission to score: under ``protocol``, into the result file ``out``.
    ``note`` says which board entry it replaces (``replace=True``), else None."""

    submission: Submission
    protocol: Protocol
    out: Path
    note: str | None = None

    @property
    def hold_steps(self) -> list[int]:
        """The protocol's hold lengths the submission covers (those scored)."""
        return [h for h in self.protocol.hold_steps if h in self.submission.hold_steps]


@dataclass(frozen=True)
class SubmitOutcome:
    """What became of one :class:`BoardJob`.

    ``skipped``: its result was up to date (``only_missing``), nothing was scored and
    ``result`` is None; else ``result`` is the result written to ``job.out``,
    ``seconds`` its wall time and ``resumed`` the batches taken from the partial file.
    """

    job: BoardJob
    result: dict | None
    seconds: float = 0.0
    resumed: int = 0
    skipped: bool = False

    @property
    def out(self) -> Path:
        return self.job.out

    @property
    def complete(self) -> bool:
        """Every episode ran (true for a skipped, up-to-date result)."""
        return self.skipped or bool(self.result and self.result.get("complete"))

    @property
    def failed(self) -> list[dict]:
        """The records of the episodes that failed."""
        return [r for r in (self.result or {}).get("episodes", []) if r["status"] != "ok"]

    @property
    def ranked(self) -> bool:
        """Whether the result is one the board ranks (a published protocol's)."""
        return self.job.protocol.is_published


@dataclass(frozen=True)
class SubmitReport:
    """What :func:`submit` did: one outcome per submission, in order, and the board's
    render summary (:func:`~carp_bench.leaderboard.render.render_board`; None when the
    board was not rendered)."""

    outcomes: tuple[SubmitOutcome, ...]
    board: dict | None = None

    @property
    def status(self) -> int:
        """0 when every result is complete, else 1 (``carp-bench submit``'s exit status)."""
        return 0 if all(o.complete for o in self.outcomes) else 1


def plan_submissions(paths: Sequence[str | Path] = (), builtin: Sequence[str] = (), *,
                     scenario: str = DEFAULT_SCENARIO, protocol: str | None = None,
                     leaderboard_dir: str | Path = DEFAULT_LEADERBOARD_DIR,
                     out: str | Path | None = None, episodes: int | None = None,
                     hold_steps: Sequence[int] | None = None,
                     step_budget_s: float | None = None, replace: bool = False,
                     trust_code: bool = False, log: Log = print) -> list[BoardJob]:
    """Every submission to score, loaded and checked, before any is scored (so a refusal
    never comes after a long run of the others).

    ``builtin`` names registered policies (their manifests are written for ``scenario``
    under ``leaderboard_dir/submissions``; ``"all"``: every registered policy that can
    be made, the others skipped); ``paths`` are submission directories (a trained folder
    without a manifest gets one, :func:`trained_manifest`). ``protocol`` is a protocol id
    of the submission's scenario (None: the scenario's own); ``episodes``, ``hold_steps``
    and ``step_budget_s`` reduce it (a trial run, not ranked). See the module docstring
    for where results go and what is refused.
    """
    from carp_bench.leaderboard.protocol import get_protocol
    from carp_bench.leaderboard.scorer import check_protocol, result_path
    from carp_bench.leaderboard.submission import SubmissionError, check_board_entry, load_submission
    from carp_bench.policies import policy_names

    root = Path(leaderboard_dir)
    names = [n for b in builtin for n in (policy_names() if b == "all" else [b])]
    optional = {n for n in names if "all" in builtin and n not in builtin}
    paths = [Path(p) for p in paths]
    if names:  # a protocol of another road, a reduction it refuses: before any manifest
        get_protocol(scenario, protocol).subset(episodes, hold_steps, step_budget_s)
    for n in dict.fromkeys(names):
        sub_dir = builtin_manifest(n, scenario, root, log)
        if sub_dir is not None:
            paths.append(sub_dir)
        elif n not in optional:
            raise ValueError(f"policy {n!r} cannot be made for any hold length of {scenario}")
    if not paths:
        raise ValueError("nothing to submit; give submission directories or --builtin NAME")
    if out is not None and len(paths) > 1:
        raise ValueError("--out takes one submission only")
    jobs = []
    for path in paths:
        trained_manifest(path, log)
        try:
            sub = load_submission(path, trust_code=trust_code)
            chosen = get_protocol(sub.scenario_id, protocol).subset(episodes, hold_steps,
                                                                    step_budget_s)
            check_protocol(sub, chosen)
        except SubmissionError as err:
            if path.name in optional:  # --builtin all: one for another board
                _say(log, f"skipped {path.name}: {err}")
                continue
            raise
        base = root if chosen.is_published else TRIAL_DIR
        target = Path(out) if out is not None else result_path(base, chosen.board, sub.name)
        note = check_board_entry(sub, target, replace=replace)
        jobs.append(BoardJob(sub, chosen, target, note))
    return jobs


def score_job(job: BoardJob, *, only_missing: bool = False, resume: bool = True,
              executor: str = "local", workers: int | None = None, address: str | None = None,
              on_start: Callable[[BoardJob], None] | None = None,
              on_chunk: Callable[[dict, int, int], None] | None = None,
              log: Log = print) -> SubmitOutcome:
    """Score one job into ``job.out`` (skipped where ``only_missing`` and it is
    :func:`up_to_date`; resumed from its partial file unless ``resume=False``).
    ``on_start(job)`` is called just before the scoring starts."""
    from carp_bench.leaderboard.scorer import plan, resumable, score

    sub, protocol, out = job.submission, job.protocol, job.out
    if only_missing and up_to_date(out, sub.hash, protocol.hash):
        _say(log, f"{sub.name}: {out} is up to date (same submission and protocol)")
        return SubmitOutcome(job, None, skipped=True)
    if job.note:
        _say(log, job.note)
    if on_start is not None:
        on_start(job)
    kept = resumable(sub, protocol, out) if resume else 0
    if kept:
        _say(log, f"resuming: {kept} of {len(plan(sub, protocol))} batches already scored "
                  f"in {out.name}.partial.jsonl")
    start = time.perf_counter()
    result = score(sub, protocol, executor=executor, workers=workers, address=address,
                   out=out, resume=resume, on_chunk=on_chunk)
    return SubmitOutcome(job, result, time.perf_counter() - start, kept)


def submit(paths: Sequence[str | Path] = (), builtin: Sequence[str] = (), *,
           scenario: str = DEFAULT_SCENARIO, protocol: str | None = None,
           leaderboard_dir: str | Path = DEFAULT_LEADERBOARD_DIR, out: str | Path | None = None,
           episodes: int | None = None, hold_steps: Sequence[int] | None = None,
           step_budget_s: float | None = None, replace: bool = False,
           only_missing: bool = False, resume: bool = True, render: bool = True,
           trust_code: bool = False, executor: str = "local", workers: int | None = None,
           address: str | None = None, log: Log = print,
           on_start: Callable[[BoardJob], None] | None = None,
           on_chunk: Callable[[dict, int, int], None] | None = None,
           on_outcome: Callable[[SubmitOutcome], None] | None = None) -> SubmitReport:
    """Score submissions and update the board: :func:`plan_submissions` (arguments as
    there), then :func:`score_job` for each (``executor``, ``workers``, ``address`` as in
    :func:`carp_bench.executors.map_unordered`), then, where a published result was
    written and ``render``, :func:`~carp_bench.leaderboard.render.render_board` of
    ``leaderboard_dir``.

    ``on_start(job)`` is called before a job is scored (not for a skipped one),
    ``on_chunk(chunk, done, total)`` as its batches finish, ``on_outcome(outcome)``
    after it. An interruption (``KeyboardInterrupt``) propagates, every finished batch
    kept in the partial file.
    """
    root = Path(leaderboard_dir)
    fresh_board = not root.is_dir()  # before the built-ins' manifests are written into it
    jobs = plan_submissions(paths, builtin, scenario=scenario, protocol=protocol,
                            leaderboard_dir=leaderboard_dir, out=out, episodes=episodes,
                            hold_steps=hold_steps, step_budget_s=step_budget_s,
                            replace=replace, trust_code=trust_code, log=log)
    if jobs and fresh_board:
        _say(log, f"note: {root.resolve()} does not exist and will be created: the current "
                  "directory is not a carp-bench checkout (no leaderboards/ here). Results go "
                  "to --leaderboard-dir (default ./leaderboards; trial runs with --episodes or "
                  "--hold-steps to ./runs/leaderboard).")
    outcomes = []
    for job in jobs:
        outcome = score_job(job, only_missing=only_missing, resume=resume, executor=executor,
                            workers=workers, address=address, on_start=on_start,
                            on_chunk=on_chunk, log=log)
        outcomes.append(outcome)
        if on_outcome is not None:
            on_outcome(outcome)
    board = None
    if render and any(o.ranked and not o.skipped for o in outcomes):
        from carp_bench.leaderboard.render import render_board

        board = render_board(root)
    return SubmitReport(tuple(outcomes), board)
