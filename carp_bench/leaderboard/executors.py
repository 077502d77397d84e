"""Where batches of episodes run: in this process, in local worker processes, or on Ray.

Every executor runs the same :class:`Task` s through the same :func:`run_task`, so the
records are the same whichever runs them; only the order in which tasks finish differs,
and the scorer sorts. A task names its submission either by path (local executors) or
carries its files (Ray, whose workers may be on other machines).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

from carp_bench.leaderboard.protocol import ProtocolEpisode
from carp_bench.scenarios import Scenario

__all__ = ["Task", "run_task", "EXECUTORS", "run_tasks", "default_workers"]

EXECUTORS = ("local", "serial", "ray")
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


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
_EXTENSIONS_LOADED = False


def _load_extensions() -> None:
    """Import the modules that register policies (baselines), as the CLI does."""
    global _EXTENSIONS_LOADED
    if not _EXTENSIONS_LOADED:
        from carp_bench.leaderboard.submission import _import_policy_modules

        _import_policy_modules()
        _EXTENSIONS_LOADED = True


def _materialise(task: Task) -> str:
    root = Path(tempfile.gettempdir()) / "carp-bench-submissions" / task.submission_hash
    if not (root / "manifest.json").exists():
        tmp = Path(tempfile.mkdtemp(prefix="sub-", dir=_mkdir(root.parent)))
        for rel, data in task.files:
            path = tmp / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        try:
            tmp.rename(root)
        except OSError:  # another worker got there first
            pass
    return str(root)


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def run_task(task: Task) -> dict:
    """Run one task: ``{"key", "policy" (its describe()), "records"}``."""
    from carp_bench.leaderboard.runner import run_episodes
    from carp_bench.leaderboard.submission import SubmissionError, load_submission

    _load_extensions()
    _know_scenario(task.scenario)
    root = task.submission_root if task.files is None else _materialise(task)
    sub_key = (root, task.submission_hash, task.trust_code)
    if sub_key not in _SUBMISSIONS:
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


def default_workers() -> int:
    return max(1, min(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                      else (os.cpu_count() or 1), 8))


def _worker_init() -> None:
    # One thread per worker (the workers already use every core). torch, if a policy
    # brings it, reads OMP_NUM_THREADS when it is imported.
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")


def run_tasks(tasks: Iterable[Task], executor: str = "local", workers: int | None = None,
              address: str | None = None) -> Iterator[dict]:
    """Run ``tasks``; yield each task's result as it finishes."""
    tasks = list(tasks)
    if executor not in EXECUTORS:
        raise ValueError(f"executor={executor!r} is invalid; allowed: {list(EXECUTORS)}")
    if not tasks:
        return
    if executor == "serial" or (executor == "local" and (workers == 1 or len(tasks) == 1)):
        for task in tasks:
            yield run_task(task)
    elif executor == "local":
        yield from _run_local(tasks, workers or default_workers())
    else:
        yield from _run_ray(tasks, workers, address)


def _run_local(tasks: list[Task], workers: int) -> Iterator[dict]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    saved = {v: os.environ.get(v) for v in _THREAD_VARS}
    for v in _THREAD_VARS:  # inherited by the spawned workers before numpy loads
        os.environ[v] = "1"
    try:
        with ProcessPoolExecutor(max_workers=min(workers, len(tasks)),
                                 mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init) as pool:
            pending = {pool.submit(run_task, t) for t in tasks}
            try:
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        yield fut.result()
            except BaseException:
                for fut in pending:
                    fut.cancel()
                raise
    finally:
        for v, value in saved.items():
            if value is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = value


def _bundle(task: Task) -> tuple[tuple[str, bytes], ...]:
    from carp_bench.leaderboard.submission import _files

    root = Path(task.submission_root)
    return tuple((p.relative_to(root).as_posix(), p.read_bytes()) for p in _files(root))


def _run_ray(tasks: list[Task], workers: int | None, address: str | None) -> Iterator[dict]:
    try:
        import ray
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ValueError("--executor ray needs Ray: pip install 'carp-bench[ray]'") from err
    from dataclasses import replace

    started = False
    if not ray.is_initialized():
        kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=workers or default_workers(),
                     runtime_env={"env_vars": {v: "1" for v in _THREAD_VARS}}, **kwargs)
        started = True
    try:
        bundle = _bundle(tasks[0])  # small: a manifest and a few weight or code files
        remote = ray.remote(num_cpus=1, max_retries=0)(run_task)
        pending = [remote.remote(replace(t, files=bundle)) for t in tasks]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    finally:
        if started:
            ray.shutdown()

