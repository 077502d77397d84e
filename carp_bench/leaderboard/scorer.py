"""Score a submission under its scenario's protocol, write the result, verify one.

A result file (``leaderboards/<board>/<name>.json``; the board is the scenario id, or
``<scenario id>/<variant>`` for a further protocol of the scenario such as
``carp/Ring-v0/history``) holds: the protocol (id, version,
hash), the submission (manifest fields and hash), the package and dependency versions,
one record per episode and, per hold length, the aggregates of SPEC section 8
(:func:`carp_bench.scoring.stats.aggregate`). The aggregates are a pure function of
the records, so the same records always give byte-identical aggregates.

Resuming: while a run is going, every finished batch is appended (and fsync'ed) to
``<result>.partial.jsonl``; a run that finds one for the same protocol, submission and
settings skips the batches it holds. The partial file is removed once the result is
written.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from dataclasses import dataclass, field, replace
from importlib import metadata
from pathlib import Path
from typing import Callable, Iterator, Sequence

from carp_bench.leaderboard.executors import Task, run_tasks
from carp_bench.leaderboard.protocol import Protocol, board_of, get_protocol
from carp_bench.leaderboard.submission import Submission, SubmissionError, load_submission
from carp_bench.validation import positive_int

__all__ = ["score", "result_path", "dumps_result", "verify", "verify_many", "VerifyReport",
           "RESULT_FORMAT", "recompute_aggregates", "protocol_of_result", "environment",
           "check_protocol"]

RESULT_FORMAT = "carp-bench-result/1"
_DEPENDENCIES = ("numpy", "gymnasium", "pettingzoo", "onnx", "onnxruntime", "safetensors",
                 "torch", "stable-baselines3", "ray", "libsumo", "eclipse-sumo")


def environment() -> dict:
    """Package, Python, dependency versions and platform of this machine."""
    from carp_bench import __version__

    deps = {}
    for name in _DEPENDENCIES:
        try:
            deps[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    out = {"carp_bench": __version__, "python": platform.python_version(),
           "platform": f"{platform.system()}-{platform.machine()}", "dependencies": deps}
    commit = _git_commit()
    if commit:
        out["git_commit"] = commit
    return out


def _git_commit() -> str | None:
    """``HEAD`` of the package's checkout (``+dirty`` if carp_bench/ has changes), if any."""
    import subprocess

    here = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                              text=True, timeout=5)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "."], cwd=here,
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty else "")


def result_path(leaderboard_dir: str | Path, board: str, name: str) -> Path:
    """``<dir>/<board>/<name>.json`` (the board, :attr:`Protocol.board`, is the scenario id
    or ``<scenario id>/<variant>``; its ``/`` make sub-directories)."""
    return Path(leaderboard_dir) / board / f"{name}.json"


def check_protocol(sub: Submission, protocol: Protocol) -> None:
    """Refuse a submission the protocol does not allow: one that observes the history
    on a protocol without ``observe_history`` (SPEC section 10)."""
    if sub.observe_history and not protocol.observe_history:
        from carp_bench.leaderboard.protocol import board_protocols, scenario_protocols

        sc = protocol.scenario
        allowed = [pid for pid in scenario_protocols(sc) if get_protocol(sc, pid).observe_history]
        if allowed:
            where = f"protocol in {allowed} (carp-bench submit --protocol ID)"
        else:
            others = sorted(p.full_id for p in board_protocols().values() if p.observe_history)
            where = (f"no protocol of {sc.id} allows it (those that do: {others}, each with a "
                     "manifest for its own road)")
        raise SubmissionError(
            f"submission {sub.name!r} declares observe_history=true, which protocol "
            f"{protocol.full_id!r} does not allow (it shows the advisor the PC state at hold "
            f"boundaries only); allowed: {where}, or observe_history=false")


def _check_scorable(sub: Submission, protocol: Protocol) -> None:
    """Refuse, before any batch runs, a submission of another scenario than the
    protocol's, and an entry point whose code is not trusted."""
    if sub.scenario_id != protocol.scenario.id:
        raise SubmissionError(f"submission is for scenario {sub.scenario_id!r}, the protocol for "
                              f"{protocol.scenario.id!r}")
    if sub.kind == "entry_point" and not sub.trust_code:
        sub.make_policy(protocol.scenario, sub.hold_steps[0])  # raises with the explanation


def plan(sub: Submission, protocol: Protocol) -> list[Task]:
    """The protocol's batches for the hold lengths the submission covers."""
    check_protocol(sub, protocol)
    holds = [h for h in protocol.hold_steps if h in sub.hold_steps]
    if not holds:
        raise SubmissionError(f"submission hold_steps {list(sub.hold_steps)} share none with the "
                              f"protocol's {list(protocol.hold_steps)}")
    tasks = []
    eps = protocol.episodes
    for h in holds:
        for start in range(0, len(eps), protocol.batch_size):
            batch = eps[start:start + protocol.batch_size]
            tasks.append(Task(key=f"h{h}-e{start:04d}", submission_root=str(sub.root),
                              submission_hash=sub.hash, trust_code=sub.trust_code,
                              scenario=protocol.scenario, hold_steps=h, episodes=tuple(batch),
                              budget_s=protocol.step_time_budget_s, backend=protocol.backend))
    return tasks


def _header(sub: Submission, protocol: Protocol) -> dict:
    return {"partial": RESULT_FORMAT, "protocol_hash": protocol.hash, "submission_hash": sub.hash,
            "protocol": protocol.full_id}


def _load_partial(path: Path, header: dict) -> dict[str, dict]:
    if not path.exists():
        return {}
    done: dict[str, dict] = {}
    with open(path) as f:
        lines = f.read().splitlines()
    if not lines or json.loads(lines[0]) != header:
        return {}
    for line in lines[1:]:
        try:
            chunk = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by the interruption
            break
        if not isinstance(chunk, dict) or any(_cf_inconsistent(r) for r in chunk.get("records", ())):
            break  # not what a run wrote (edited?): this batch and the rest are scored again
        done[chunk["key"]] = chunk
    return done


def resumable(sub: Submission, protocol: Protocol, out: str | Path) -> int:
    """How many batches a run writing ``out`` would take from its partial file."""
    out = Path(out)
    return len(_load_partial(out.with_name(out.name + ".partial.jsonl"), _header(sub, protocol)))


def board_root(result_file: str | Path, scenario_id: str) -> Path:
    """The board a result file belongs to: ``<board>`` of ``<board>/<scenario>/<name>.json``
    (the scenario id's ``/`` makes sub-directories), else the file's own directory."""
    parent = Path(result_file).resolve().parent
    parts = scenario_id.split("/")
    if len(parent.parts) > len(parts) and list(parent.parts[-len(parts):]) == parts:
        return parent.parents[len(parts) - 1]
    return parent


def _portable_path(path: Path, base: Path | None = None) -> str:
    """``path`` relative to ``base`` (the board; default the working directory), with
    ``..`` where it lies outside; never absolute (a result names no one's home folder)."""
    base = (base or Path.cwd()).resolve()
    try:
        return Path(os.path.relpath(path.resolve(), base)).as_posix()
    except ValueError:  # another drive (Windows): the folder's name is all that is portable
        return path.resolve().name


def assemble(sub: Submission, protocol: Protocol, chunks: dict[str, dict],
             env: dict | None = None, result_file: str | Path | None = None) -> dict:
    """The result document from every batch's output. ``submission.path`` is the
    submission's folder relative to the board of ``result_file`` (:func:`board_root`;
    without one, to the working directory)."""
    holds = sorted({c["records"][0]["hold_steps"] for c in chunks.values()})
    records = sorted((r for c in chunks.values() for r in c["records"]),
                     key=lambda r: (r["hold_steps"], r["episode"]))
    per_hold = {}
    for h in holds:
        first = min((k for k, c in chunks.items() if c["records"][0]["hold_steps"] == h))
        per_hold[str(h)] = {
            "policy": chunks[first]["policy"],
            "aggregates": protocol.aggregate([r for r in records if r["hold_steps"] == h])}
    complete = all(v["aggregates"]["complete"] for v in per_hold.values())
    # a variant protocol's fields are written only for it, so that the scorer writes the
    # results of the scenario's own protocol as it did before variants existed
    variant = ({"board": protocol.board} if protocol.variant else {})
    return {
        "format": RESULT_FORMAT,
        "scenario": protocol.scenario.id,
        **variant,
        "protocol": {"id": protocol.id, "version": protocol.version, "full_id": protocol.full_id,
                     "hash": protocol.hash, "published": protocol.is_published,
                     "modified": list(protocol.modified), "backend": protocol.backend,
                     "step_time_budget_s": protocol.step_time_budget_s,
                     **({"observe_history": True} if protocol.observe_history else {})},
        "submission": {**sub.public_info(),
                       "path": _portable_path(sub.root, None if result_file is None else
                                              board_root(result_file, protocol.board)),
                       "hold_steps": list(sub.hold_steps),
                       "observe_traits": sub.observe_traits,
                       **({"observe_history": True} if sub.observe_history else {})},
        "environment": env if env is not None else environment(),
        "complete": complete,
        "failed_episodes": sum(1 for r in records if r["status"] != "ok"),
        "hold_steps": holds,
        "results": per_hold,
        "episodes": records,
    }


def dumps_result(result: dict) -> str:
    """Canonical text of a result: sorted keys, one line per episode record."""
    head = dict(result)
    episodes = head.pop("episodes")
    text = json.dumps({**head, "episodes": "@EPISODES@"}, indent=1, sort_keys=True,
                      allow_nan=False)
    lines = ",\n  ".join(json.dumps(e, sort_keys=True, allow_nan=False) for e in episodes)
    return text.replace('"@EPISODES@"', "[\n  " + lines + "\n ]") + "\n"


def dumps_aggregates(result: dict) -> str:
    """Canonical text of the aggregates alone (what must be byte-identical)."""
    return json.dumps({h: v["aggregates"] for h, v in result["results"].items()},
                      sort_keys=True, allow_nan=False)


def score(submission: Submission | str | Path, protocol: Protocol | None = None, *,
          executor: str = "local", workers: int | None = None, address: str | None = None,
          out: str | Path | None = None, resume: bool = True, trust_code: bool = False,
          stop_after: int | None = None,
          on_chunk: Callable[[dict, int, int], None] | None = None) -> dict:
    """Run the protocol for ``submission``; return the result (and write it to ``out``).

    ``stop_after`` stops after that many new batches (as an interruption would), leaving
    the partial file; ``on_chunk(chunk, done, total)`` is called as batches finish.
    Interrupted (``KeyboardInterrupt``, or ``SystemExit`` on SIGTERM with the ``local``
    executor), the workers are stopped, every finished batch stays in the partial file
    and the exception goes on to the caller; the next run resumes from the file.
    """
    sub = (submission if isinstance(submission, Submission)
           else load_submission(submission, trust_code=trust_code))
    protocol = protocol or get_protocol(sub.scenario_id)
    _check_scorable(sub, protocol)
    tasks = plan(sub, protocol)
    out = Path(out) if out is not None else None
    partial = out.with_name(out.name + ".partial.jsonl") if out is not None else None
    header = _header(sub, protocol)
    done: dict[str, dict] = {}
    if partial is not None:
        partial.parent.mkdir(parents=True, exist_ok=True)
        done = _load_partial(partial, header) if resume else {}
        fresh = partial.with_name(partial.name + ".tmp")
        with open(fresh, "w") as f:  # rewrite what survives, then append as we go
            f.write(json.dumps(header, sort_keys=True) + "\n")
            for chunk in done.values():
                f.write(json.dumps(chunk, sort_keys=True, allow_nan=False) + "\n")
            f.flush()
            os.fsync(f.fileno())
        fresh.replace(partial)  # atomic: an interruption here loses no finished batch
    todo = [t for t in tasks if t.key not in done]
    if stop_after is not None:
        todo = todo[:stop_after]
    handle = open(partial, "a") if partial is not None else None
    chunks = run_tasks(todo, executor=executor, workers=workers, address=address)
    try:  # closing the chunks on any exit stops the workers (Ctrl-C, SIGTERM, an error)
        for chunk in chunks:
            done[chunk["key"]] = chunk
            if handle is not None:
                handle.write(json.dumps(chunk, sort_keys=True, allow_nan=False) + "\n")
                handle.flush()
                os.fsync(handle.fileno())
            if on_chunk is not None:
                on_chunk(chunk, len(done), len(tasks))
    finally:
        chunks.close()
        if handle is not None:
            handle.close()
    if len(done) < len(tasks):
        return {"interrupted": True, "batches_done": len(done), "batches": len(tasks),
                "partial": str(partial) if partial else None}
    result = assemble(sub, protocol, {t.key: done[t.key] for t in tasks}, result_file=out)
    if out is not None:
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(dumps_result(result))
        tmp.replace(out)
        partial.unlink(missing_ok=True)
    return result


# ---------------------------------------------------------------------- verification
def protocol_of_result(result: dict) -> Protocol:
    """The protocol a result was scored under (the published one, reduced as recorded): the
    scenario's own, or the variant of the scenario that the result names."""
    from carp_bench.leaderboard.protocol import scenario_protocols

    pid = result["protocol"]["id"]
    base = get_protocol(result["scenario"],
                        pid if pid in scenario_protocols(result["scenario"]) else None)
    if base.id != pid or base.version != result["protocol"]["version"]:
        raise ValueError(f"result was scored under {result['protocol']['full_id']}; this package "
                         f"publishes {base.full_id}")
    kw: dict = {}
    for mark in result["protocol"].get("modified", []):
        key, _, value = mark.partition("=")
        if key == "episodes":
            kw["episodes"] = int(value)
        elif key == "hold_steps":
            kw["hold_steps"] = [int(v) for v in value.split(",")]
        elif key == "step_time_budget_s":
            kw["step_time_budget_s"] = float(value)
        else:
            raise ValueError(f"unknown protocol modification {mark!r}")
    return base.subset(**kw)


def recompute_aggregates(result: dict, protocol: Protocol) -> dict:
    """Aggregates per hold length recomputed from the result's own records."""
    return {str(h): protocol.aggregate([r for r in result["episodes"] if r["hold_steps"] == h])
            for h in result["hold_steps"]}


@dataclass
class VerifyReport:
    path: str
    checks: list[tuple[str, bool, str]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(passed for _, passed, _ in self.checks)

    def add(self, name: str, passed: bool, detail: str = "") -> None:
        """Record a check; ``detail`` is cut to 300 characters (it may quote the file)."""
        self.checks.append((name, bool(passed), _short(str(detail), 300)))

    def __str__(self) -> str:
        lines = [f"{self.path}: {'OK' if self.ok else 'FAILED'}"]
        lines += [f"  [{'ok' if p else 'FAIL'}] {n}" + (f": {d}" if d else "")
                  for n, p, d in self.checks]
        return "\n".join(lines)


def _numbers_differ(a, b, tol: float, path: str = "") -> list[tuple[str, float]]:
    """Paths where ``a`` and ``b`` differ (numbers by more than ``tol``, else any change)."""
    if isinstance(a, bool) or isinstance(b, bool) or isinstance(a, str) or a is None:
        return [] if a == b else [(path, float("inf"))]
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        d = abs(float(a) - float(b))
        return [] if d <= tol * max(1.0, abs(float(a))) else [(path, d)]
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return [(f"{path} keys", float("inf"))]
        return [x for k in sorted(a) for x in _numbers_differ(a[k], b[k], tol, f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [(f"{path} length", float("inf"))]
        return [x for i, (p, q) in enumerate(zip(a, b)) for x in _numbers_differ(p, q, tol, f"{path}[{i}]")]
    return [] if a == b else [(path, float("inf"))]


def _find_submission(result: dict, result_file: Path) -> Path:
    """The recorded submission folder: relative to the result's board, or (results of
    older versions) to the working directory or a folder above the result."""
    rel = Path(result["submission"]["path"])
    candidates = [board_root(result_file, board_of(result)) / rel, rel]
    candidates += [parent / rel for parent in result_file.resolve().parents]
    for c in candidates:
        if (c / "manifest.json").is_file():
            return c
    raise SubmissionError(f"submission {rel} of {result_file} not found; pass --submission PATH")


#: The backends ``verify(backend=...)`` may re-score on: the two executions of the model
#: (the numpy reference and the compiled one), which give the same trajectories.
RESCORE_BACKENDS = ("numpy", "numba")


def verify(path: str | Path, *, submission: str | Path | None = None, trust_code: bool = False,
           rescore: bool = True, executor: str = "local", workers: int | None = None,
           address: str | None = None, protocol: Protocol | None = None,
           tol: float = 1e-9, sample: int | None = None,
           episodes_per_batch: int | None = None,
           hold_steps: Sequence[int] | None = None,
           backend: str | None = None) -> VerifyReport:
    """Check a result file: format, protocol, submission hash, aggregates, and (with
    ``rescore``) that scoring the submission again gives the same records.

    ``sample=k`` re-scores only ``k`` batches per hold length (spread evenly over the
    protocol, always including the first): a spot check in a fraction of the time.
    ``episodes_per_batch=n`` re-scores only the first ``n`` episodes of each batch it
    re-scores (every batch, or the sampled ones with ``sample``), side by side as a batch
    of ``n`` rings, and compares them with their stored records: a quicker spot check,
    sound because an episode's record is decided by its seed, its traits and the policy
    alone, whatever batch it shares (each ring draws from its own episode seed). A policy
    whose advice depends on the other rings of its batch fails it. ``hold_steps`` re-scores
    only the batches of these hold lengths (each one of the result's). ``backend``
    re-scores on this execution of the model instead of the protocol's (one of
    :data:`RESCORE_BACKENDS`): ``"numba"`` re-scores a ``numpy`` board in a fraction of
    the time, with the same trajectories to the bit and sums over vehicles that may differ
    in their last bits (so the records agree to ``tol``, not necessarily to the bit).
    Numbers must agree to ``tol`` (relative); the report says whether they are
    bit-identical (expected on the same platform and versions, on the protocol's backend).
    """
    return verify_many([path], submission=submission, trust_code=trust_code, rescore=rescore,
                       executor=executor, workers=workers, address=address, protocol=protocol,
                       tol=tol, sample=sample, episodes_per_batch=episodes_per_batch,
                       hold_steps=hold_steps, backend=backend)[0]


def verify_many(paths: Sequence[str | Path], *, submission: str | Path | None = None,
                trust_code: bool = False, rescore: bool = True, executor: str = "local",
                workers: int | None = None, address: str | None = None,
                protocol: Protocol | None = None, tol: float = 1e-9, sample: int | None = None,
                episodes_per_batch: int | None = None, hold_steps: Sequence[int] | None = None,
                on_report: Callable[[VerifyReport], None] | None = None,
                backend: str | None = None) -> list[VerifyReport]:
    """:func:`verify` of each file of ``paths`` (the same arguments for every file), one
    report per file in order. The re-scoring of all the files runs as one set of tasks,
    so one pool of local workers (or one Ray session) serves every file, instead of one
    each that waits on its last batch before the next file starts. ``on_report(report)``
    is called with each report, in order, as soon as it and those before it are done."""
    positive_int(episodes_per_batch, "episodes_per_batch", none_means="for every episode")
    if backend is not None and backend not in RESCORE_BACKENDS:
        raise ValueError(f"backend={backend!r} cannot re-score a result; allowed: None (the "
                         f"protocol's) or one of {list(RESCORE_BACKENDS)}, the executions "
                         "of the model")
    checked = [_checked(Path(p), submission=submission, trust_code=trust_code, rescore=rescore,
                        protocol=protocol, sample=sample, episodes_per_batch=episodes_per_batch,
                        hold_steps=hold_steps, backend=backend)
               for p in paths]
    reports = [report for report, _ in checked]
    done = [rescoring is None for _, rescoring in checked]
    shown = 0

    def show() -> None:
        nonlocal shown
        while shown < len(reports) and done[shown]:
            if on_report is not None:
                on_report(reports[shown])
            shown += 1

    show()
    todo = {i: rescoring for i, (_, rescoring) in enumerate(checked) if rescoring is not None}
    for i, outcome in _run_rescorings(todo, executor, workers, address):
        try:
            if isinstance(outcome, Exception):
                raise outcome
            _compare(reports[i], todo[i], outcome, tol)
        except _MALFORMED as err:
            _malformed(reports[i], err)
        done[i] = True
        show()
    return reports


@dataclass
class _Rescoring:
    """What is left to check of a result whose other checks passed: its records, the
    tasks that re-score them, and the check's name in the report."""

    records: list[dict]
    tasks: list[Task]
    what: str
    every_record: bool  # compare all of ``records``, not only those re-scored


def _malformed(report: VerifyReport, err: Exception) -> None:
    # A field the structure check does not cover (e.g. an aggregate of the wrong type).
    report.add("result readable", False,
               f"malformed result: {type(err).__name__}: {_short(str(err), 200)}")


#: What reading a result the structure check passed may still raise: the result is malformed.
_MALFORMED = (KeyError, TypeError, ValueError, IndexError, AttributeError)


def _checked(path: Path, **kw) -> tuple[VerifyReport, _Rescoring | None]:
    """The report of every check of ``path`` but the re-scoring, and the re-scoring still
    to run (None: none, because ``rescore`` is off or a check failed)."""
    report = VerifyReport(str(path))
    try:
        text = path.read_text()
        result = json.loads(text)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        report.add("readable JSON", False, f"{type(err).__name__}: {_short(str(err), 200)}")
        return report, None
    if not isinstance(result, dict):
        report.add("format", False, f"a JSON {type(result).__name__}, not a result object")
        return report, None
    report.add("format", result.get("format") == RESULT_FORMAT,
               _short(result.get("format"), 60))
    if not report.ok:
        return report, None
    problems = result_structure_problems(result)
    report.add("result structure", not problems,
               "; ".join(problems[:5]) + (f" (and {len(problems) - 5} more)"
                                           if len(problems) > 5 else ""))
    if problems:
        return report, None
    try:
        return report, _verify_checks(result, text, path, report, **kw)
    except _MALFORMED as err:
        _malformed(report, err)
        return report, None


def _run_rescorings(todo: dict[int, _Rescoring], executor: str, workers: int | None,
                    address: str | None) -> Iterator[tuple[int, list[dict] | Exception]]:
    """``(i, chunks)`` of each re-scoring as its last task comes back, all tasks run
    together. Where that raises what a malformed result may raise, each re-scoring not
    yet done runs again on its own, so the error is its file's: ``(i, exception)``."""
    if not todo:
        return
    left = {i: len(r.tasks) for i, r in todo.items()}
    got: dict[int, list[dict]] = {i: [] for i in todo}
    tasks = [replace(t, key=f"{i}/{t.key}") for i, r in todo.items() for t in r.tasks]
    chunks = run_tasks(tasks, executor=executor, workers=workers, address=address)
    try:  # closing the chunks on any exit stops the workers (Ctrl-C, an error)
        for chunk in chunks:
            index, _, key = chunk["key"].partition("/")
            i = int(index)
            got[i].append({**chunk, "key": key})
            left[i] -= 1
            if left[i] == 0:
                del left[i]
                yield i, got[i]
        return
    except _MALFORMED as err:
        if len(todo) == 1:
            yield next(iter(todo)), err
            return
    finally:
        chunks.close()
    for i in list(left):
        yield i, _alone(todo[i], executor, workers, address)


def _alone(rescoring: _Rescoring, executor: str, workers: int | None,
           address: str | None) -> list[dict] | Exception:
    try:
        return list(run_tasks(rescoring.tasks, executor=executor, workers=workers,
                              address=address))
    except _MALFORMED as err:
        return err


def _short(value, limit: int) -> str:
    text = value if isinstance(value, str) else repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


#: The fields a result must hold for ``verify`` to check it: (path, type).
_RESULT_FIELDS = (("scenario", str), ("protocol", dict), ("protocol.id", str),
                  ("protocol.version", int), ("protocol.hash", str), ("protocol.full_id", str),
                  ("submission", dict), ("submission.name", str), ("submission.hash", str),
                  ("submission.path", str), ("hold_steps", list), ("results", dict),
                  ("episodes", list))
_RECORD_FIELDS = (("episode", int), ("seed", int), ("hold_steps", int), ("traits", dict),
                  ("status", str))


def result_structure_problems(result: dict) -> list[str]:
    """What a result lacks or holds with the wrong type, as short sentences (empty: it
    can be checked). Covers the fields :func:`verify` reads: the protocol and submission
    fields, ``hold_steps``, ``results`` with their ``aggregates``, and every episode
    record's ``episode``, ``seed``, ``hold_steps``, ``traits`` and ``status``."""
    problems = []

    def get(obj, dotted):
        for part in dotted.split("."):
            if not isinstance(obj, dict) or part not in obj:
                return _MISSING
            obj = obj[part]
        return obj

    for dotted, typ in _RESULT_FIELDS:
        value = get(result, dotted)
        if value is _MISSING:
            problems.append(f"missing {dotted!r}")
        elif not isinstance(value, typ) or isinstance(value, bool):
            problems.append(f"{dotted!r} is a {type(value).__name__}; allowed: {typ.__name__}")
    if problems:
        return problems
    if not all(isinstance(h, int) and not isinstance(h, bool) for h in result["hold_steps"]):
        problems.append("'hold_steps' holds non-integers")
    modified = result["protocol"].get("modified", [])
    if not isinstance(modified, list) or not all(isinstance(m, str) for m in modified):
        problems.append("'protocol.modified' is not a list of strings")
    for h in result["hold_steps"]:
        entry = result["results"].get(str(h))
        if not isinstance(entry, dict):
            problems.append(f"missing 'results.{h}'")
        elif not isinstance(entry.get("aggregates"), dict):
            problems.append(f"missing 'results.{h}.aggregates'")
    for i, r in enumerate(result["episodes"]):
        if not isinstance(r, dict):
            problems.append(f"'episodes[{i}]' is not an object")
            break
        bad = [k for k, typ in _RECORD_FIELDS
               if not isinstance(r.get(k), typ) or isinstance(r.get(k), bool)]
        if bad:
            problems.append(f"'episodes[{i}]' lacks or mistypes {bad}")
            break
    return problems


_MISSING = object()


def _verify_checks(result: dict, text: str, path: Path, report: VerifyReport, *, submission,
                   trust_code, rescore, protocol, sample,
                   episodes_per_batch, hold_steps=None, backend=None) -> _Rescoring | None:
    """The checks of :func:`verify` on a result whose structure is sound, but the
    re-scoring: that is returned (None where there is none to run)."""
    try:
        protocol = protocol or protocol_of_result(result)
    except ValueError as err:
        report.add("protocol known", False, str(err))
        return None
    report.add("protocol hash", protocol.hash == result["protocol"]["hash"],
               f"{protocol.full_id} {protocol.hash[:12]}")
    report.add("board is the protocol's", board_of(result) == protocol.board,
               f"{_short(board_of(result), 80)} vs {protocol.board}")
    expected_eps = len(protocol.episodes) * len(result["hold_steps"])
    report.add("one record per protocol episode", len(result["episodes"]) == expected_eps,
               f"{len(result['episodes'])} records, expected {expected_eps}")
    for r in result["episodes"]:
        ep = (protocol.episodes[r["episode"]] if 0 <= r["episode"] < len(protocol.episodes)
              else None)
        if ep is None or r["seed"] != ep.seed or _recorded_traits(r) != ep.traits_pairs:
            report.add("episode seeds and traits are the protocol's", False,
                       f"episode {r['episode']} at hold {r['hold_steps']}")
            break
    else:
        report.add("episode seeds and traits are the protocol's", True)
    recomputed = recompute_aggregates(result, protocol)
    recorded = {h: v["aggregates"] for h, v in result["results"].items()}
    diffs = _numbers_differ(recorded, recomputed, 0.0)
    report.add("aggregates match the records", not diffs,
               "bit-identical" if not diffs else f"{len(diffs)} differ, first {diffs[0][0]}")
    wrong = [r for r in result["episodes"] if _cf_inconsistent(r)]
    report.add("each record's CF is μ − log10(max(σ, 0.01))", not wrong,
               "" if not wrong else f"{len(wrong)} records are not, first episode "
                                    f"{wrong[0].get('episode')} at hold {wrong[0].get('hold_steps')}")
    report.add("canonical text", dumps_result(result) == text,
               "" if dumps_result(result) == text else "file was edited by hand or by another tool")
    try:
        sub_path = Path(submission) if submission else _find_submission(result, path)
        sub = load_submission(sub_path, trust_code=trust_code)
    except SubmissionError as err:
        report.add("submission found", False, _short(str(err), 300))
        return None
    report.add("submission hash", sub.hash == result["submission"]["hash"],
               f"{sub.hash[:12]} vs recorded {result['submission']['hash'][:12]}")
    if not rescore or not report.ok:
        return None
    _check_scorable(sub, protocol)
    every = plan(sub, protocol)
    on = ""
    if backend is not None and backend != protocol.backend:
        every = [replace(t, backend=backend) for t in every]
        on = f" on backend={backend}, not the protocol's {protocol.backend}"
    if sample is None and episodes_per_batch is None and hold_steps is None:
        return _Rescoring(result["episodes"], every, "re-scored records match" + on, True)
    tasks = every if sample is None else _sample_tasks(every, sample)
    parts = []
    if hold_steps is not None:
        wanted = {int(h) for h in hold_steps}
        if not wanted or not wanted <= {int(h) for h in result["hold_steps"]}:
            report.add("hold lengths to re-score are the result's", False,
                       f"hold_steps={sorted(wanted)}; allowed: one or more of "
                       f"{result['hold_steps']}")
            return None
        tasks = [t for t in tasks if t.hold_steps in wanted]
        parts.append(f"δ = {', '.join(str(h) for h in sorted(wanted))} only")
    parts.insert(0, f"{len(tasks)} of {len(every)} batches")
    if episodes_per_batch is not None:
        tasks = [replace(t, episodes=t.episodes[:episodes_per_batch]) for t in tasks]
        parts.append(f"the first {episodes_per_batch} episode(s) of each, "
                     f"{sum(len(t.episodes) for t in tasks)} in all")
    return _Rescoring(result["episodes"], tasks,
                      f"re-scored records match{on} ({'; '.join(parts)})", False)


def _cf_inconsistent(record) -> bool:
    """Whether an ok episode record's CF (or an advised vehicle's in it) is not
    ``μ − log10(max(σ, 0.01))`` of its own μ and σ, to the bit, as scoring writes it."""
    from carp_bench.scoring import congestion_factor

    try:
        if record["status"] != "ok":
            return False
        return any(congestion_factor(a["mu"], a["sigma"])[0] != a["cf"]
                   for a in (record, *(record.get("advised") or ())))
    except (KeyError, TypeError, ValueError, AttributeError):
        return True


def _recorded_traits(record: dict) -> list[tuple]:
    """Every advised driver's ``(reaction_time_s, offset_mps)`` in an episode record."""
    advised = record.get("advised") or [record]
    try:
        return [(a["traits"]["reaction_time_s"], a["traits"]["offset_mps"]) for a in advised]
    except (KeyError, TypeError):
        return []


def _compare(report: VerifyReport, rescoring: _Rescoring, chunks: list[dict], tol: float) -> None:
    """The re-scoring's check: its fresh records against the result's."""
    fresh_eps = sorted((r for c in chunks for r in c["records"]),
                       key=lambda r: (r["hold_steps"], r["episode"]))
    recorded_eps = rescoring.records
    if not rescoring.every_record:
        wanted = {(r["hold_steps"], r["episode"]) for r in fresh_eps}
        recorded_eps = [r for r in recorded_eps if (r["hold_steps"], r["episode"]) in wanted]
    diffs = _numbers_differ(recorded_eps, fresh_eps, tol)
    exact = not _numbers_differ(recorded_eps, fresh_eps, 0.0)
    report.add(rescoring.what, not diffs,
               ("bit-identical" if exact else f"equal within {tol:g} (not bit-identical)")
               if not diffs else f"{len(diffs)} differ, first {diffs[0][0]} by {diffs[0][1]:.3g}")


def _sample_tasks(tasks: list[Task], per_hold: int) -> list[Task]:
    """``per_hold`` batches of each hold length, evenly spread, the first included."""
    import numpy as np

    out = []
    for h in sorted({t.hold_steps for t in tasks}):
        mine = [t for t in tasks if t.hold_steps == h]
        k = max(1, min(per_hold, len(mine)))
        picks = sorted({int(i) for i in np.linspace(0, len(mine) - 1, k).round()})
        out += [mine[i] for i in picks]
    return out


def _stderr(msg: str) -> None:  # pragma: no cover - CLI helper
    print(msg, file=sys.stderr)
