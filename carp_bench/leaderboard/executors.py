"""Where batches of episodes run: in this process, in local worker processes, or on Ray.

Every executor runs the same :class:`Task` s through the same :func:`run_task`, so the
records are the same whichever runs them; only the order in which tasks finish differs,
and the scorer sorts. A task names its submission either by path (local executors) or
carries its files (Ray, whose workers may be on other machines).
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable, Iterator

from carp_bench.executors import EXECUTORS, default_workers, map_unordered
from carp_bench.leaderboard.protocol import ProtocolEpisode
from carp_bench.scenarios import Scenario

__all__ = ["Task", "run_task", "EXECUTORS", "run_tasks", "default_workers"]


@dataclass(frozen=True)
class Task:
    """One batch: ``episodes`` of ``scenario`` at ``hold_steps`` for one submission."""

    key: str
    submission_root: str
    submission_hash: str
    trust_code: bool
    scenario: Scenario
    hold_steps: int
    episodes: tuple[ProtocolEpisode, ...]
    budget_s: float
    backend: str
    #: The submission's files (relative path -> bytes), for workers that cannot see the
    #: submission directory; None: read it from ``submission_root``.
    files: tuple[tuple[str, bytes], ...] | None = None


_SUBMISSIONS: dict = {}
_POLICIES: dict = {}


def _materialise(task: Task, fresh: bool = False) -> str:
    """The task's submission files in a folder of this worker named by their hash (written
    once, shared by the worker's tasks); ``fresh`` writes it again first."""
    root = Path(tempfile.gettempdir()) / "carp-bench-submissions" / task.submission_hash
    if fresh:
        shutil.rmtree(root, ignore_errors=True)
    if not (root / "manifest.json").exists():
        tmp = Path(tempfile.mkdtemp(prefix="sub-", dir=_mkdir(root.parent)))
        for rel, data in task.files:
            path = tmp / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        try:
            tmp.rename(root)
        except OSError:  # another worker got there first: its copy serves, drop this one
            shutil.rmtree(tmp, ignore_errors=True)
    return str(root)


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def run_task(task: Task) -> dict:
    """Run one task: ``{"key", "policy" (its describe()), "records"}``."""
    from carp_bench.baselines import load_builtin_policies
    from carp_bench.leaderboard.runner import run_episodes
    from carp_bench.leaderboard.submission import SubmissionError, load_submission

    load_builtin_policies()  # a worker process knows the same policies as the CLI
    _know_scenario(task.scenario)
    root = task.submission_root if task.files is None else _materialise(task)
    sub_key = (root, task.submission_hash, task.trust_code)
    if sub_key not in _SUBMISSIONS:
        sub = load_submission(root, trust_code=task.trust_code)
        if sub.hash != task.submission_hash and task.files is not None:
            # a copy under this name from another run holds other files: write it again
            root = _materialise(task, fresh=True)
            sub = load_submission(root, trust_code=task.trust_code)
        if sub.hash != task.submission_hash:
            raise SubmissionError(f"submission {root} changed while it was being scored "
                                  f"(hash {sub.hash[:12]} != {task.submission_hash[:12]})")
        _SUBMISSIONS[sub_key] = sub
    sub = _SUBMISSIONS[sub_key]
    pol_key = sub_key + (task.hold_steps, task.scenario.id)
    if pol_key not in _POLICIES:
        _POLICIES[pol_key] = sub.make_policy(task.scenario, task.hold_steps)
    policy = _POLICIES[pol_key]
    records = run_episodes(policy, task.scenario, task.hold_steps, task.episodes, task.budget_s,
                           task.backend)
    try:
        describe = policy.describe() if callable(getattr(policy, "describe", None)) else {}
    except Exception as err:  # a policy's own bug must not stop the run
        describe = {"describe_error": f"{type(err).__name__}: {err}"}
    return {"key": task.key, "policy": describe, "records": records}


def _know_scenario(scenario: Scenario) -> None:
    """Register the task's scenario in this worker if it is not (a user's own scenario)."""
    from carp_bench.scenarios import get_scenario, register_scenario

    try:
        known = get_scenario(scenario.id)
    except ValueError:
        register_scenario(scenario)
        return
    if known != scenario:
        raise ValueError(f"scenario {scenario.id!r} differs between the scorer and this worker")


def run_tasks(tasks: Iterable[Task], executor: str = "local", workers: int | None = None,
              address: str | None = None) -> Iterator[dict]:
    """Run ``tasks`` (of one submission or several); yield each task's result as it
    finishes (see :func:`carp_bench.executors.map_unordered`). Ray tasks carry their
    submission's files, since Ray workers may be on other machines."""
    tasks = list(tasks)
    if executor == "ray" and tasks:
        bundles: dict[str, tuple] = {}  # small: a manifest and a few weight or code files
        for t in tasks:
            if t.submission_root not in bundles:
                bundles[t.submission_root] = _bundle(t)
        tasks = [replace(t, files=bundles[t.submission_root]) for t in tasks]
    yield from map_unordered(run_task, tasks, executor, workers, address)


def _bundle(task: Task) -> tuple[tuple[str, bytes], ...]:
    from carp_bench.leaderboard.submission import _files

    root = Path(task.submission_root)
    return tuple((p.relative_to(root).as_posix(), p.read_bytes()) for p in _files(root))
