"""Map a function over work items: serially, in local processes, or as Ray tasks.

Results come back as each item finishes (callers that need an order sort them); the same
function runs on the same items whichever executor runs it, so the results are equal.

* ``serial``: in this process;
* ``local`` (default): a pool of spawned processes, one per core (each runs one thread of
  BLAS/torch, since the pool already uses every core);
* ``ray``: Ray tasks on the cluster at ``address``, or on a local Ray instance started
  (and shut down) here.
"""

from __future__ import annotations

import os
from typing import Callable, Iterable, Iterator, TypeVar

__all__ = ["EXECUTORS", "map_unordered", "default_workers", "THREAD_VARS"]

EXECUTORS = ("local", "serial", "ray")
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

T = TypeVar("T")
R = TypeVar("R")


def default_workers() -> int:
    """The cores this process may use (at most 8)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(cores or 1, 8))


def _worker_init() -> None:
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")


def map_unordered(fn: Callable[[T], R], items: Iterable[T], executor: str = "local",
                  workers: int | None = None, address: str | None = None) -> Iterator[R]:
    """Yield ``fn(item)`` for every item, as each finishes.

    ``fn`` and the items must be picklable for ``local`` and ``ray`` (a module-level
    function and plain data).
    """
    items = list(items)
    if executor not in EXECUTORS:
        raise ValueError(f"executor={executor!r} is invalid; allowed: {list(EXECUTORS)}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise ValueError(f"workers={workers!r} is invalid; allowed: an int >= 1")
    if not items:
        return
    if executor == "serial" or (executor == "local" and (workers == 1 or len(items) == 1)):
        for item in items:
            yield fn(item)
    elif executor == "local":
        yield from _local(fn, items, workers or default_workers())
    else:
        yield from _ray(fn, items, workers, address)


def _local(fn, items, workers: int):
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    saved = {v: os.environ.get(v) for v in THREAD_VARS}
    for v in THREAD_VARS:  # inherited by the spawned workers before numpy loads
        os.environ[v] = "1"
    try:
        with ProcessPoolExecutor(max_workers=min(workers, len(items)),
                                 mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init) as pool:
            pending = {pool.submit(fn, item) for item in items}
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


def _ray(fn, items, workers: int | None, address: str | None):
    try:
        import ray
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ValueError("executor='ray' needs Ray: pip install 'carp-bench[ray]'") from err
    started = False
    if not ray.is_initialized():
        kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=workers or default_workers(),
                     runtime_env={"env_vars": {v: "1" for v in THREAD_VARS}}, **kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(fn)
        pending = [remote.remote(item) for item in items]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    finally:
        if started:
            ray.shutdown()
