"""Map a function over work items: serially, in local processes, or as Ray tasks.

Results come back as each item finishes (callers that need an order sort them); the same
function runs on the same items whichever executor runs it, so the results are equal.

* ``serial``: in this process;
* ``local`` (default): a pool of spawned processes, one per core (each runs one thread of
  BLAS/torch, since the pool already uses every core);
* ``ray``: Ray tasks on the cluster at ``address``, or on a local Ray instance started
  (and shut down) here.

Stopping. The ``local`` pool never outlives the generator: when the caller stops early
(Ctrl-C's ``KeyboardInterrupt``, an exception, ``close()``), and on ``SIGTERM`` (turned
into ``SystemExit(143)`` while the pool runs, where this is the main thread and SIGTERM
has its default action), every worker and what it started is terminated (``SIGTERM``,
then ``SIGKILL`` after :data:`STOP_GRACE_S`) instead of waiting for the running items.
Each worker is its own process group (so a terminal's Ctrl-C reaches the parent only,
which then stops them) and exits by itself if its parent dies (checked every
:data:`ORPHAN_CHECK_S`), so even a parent killed with ``SIGKILL`` leaves no worker behind.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from typing import Callable, Iterable, Iterator, TypeVar

__all__ = ["EXECUTORS", "map_unordered", "default_workers", "THREAD_VARS", "STOP_GRACE_S",
           "ORPHAN_CHECK_S"]

#: Seconds a stopped worker gets to exit after ``SIGTERM`` before ``SIGKILL``.
STOP_GRACE_S = 2.0
#: Seconds between a worker's checks that its parent is still alive.
ORPHAN_CHECK_S = 0.5

EXECUTORS = ("local", "serial", "ray")
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

T = TypeVar("T")
R = TypeVar("R")


def default_workers() -> int:
    """The cores this process may use (at most 8)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(cores or 1, 8))


def _worker_init(parent_pid: int | None = None) -> None:
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when a worker stops
    with contextlib.suppress(OSError):
        os.setpgid(0, 0)  # its own group: stopping it stops what it started (e.g. SUMO)
    if parent_pid is not None:
        threading.Thread(target=_exit_when_orphaned, args=(parent_pid,), daemon=True,
                         name="carp-bench-orphan-check").start()


def _exit_when_orphaned(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(ORPHAN_CHECK_S)
    with contextlib.suppress(OSError):
        os.killpg(0, signal.SIGTERM)  # this worker's group: it and what it started
    os._exit(1)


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
    pool = None
    finished = False
    try:
        with _sigterm_exits():
            pool = ProcessPoolExecutor(max_workers=min(workers, len(items)),
                                       mp_context=mp.get_context("spawn"),
                                       initializer=_worker_init, initargs=(os.getpid(),))
            pending = {pool.submit(fn, item) for item in items}
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    yield fut.result()
            finished = True
    finally:
        if pool is not None:
            if finished:
                pool.shutdown(wait=True)
            else:
                _stop(pool)
        for v, value in saved.items():
            if value is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = value


@contextlib.contextmanager
def _sigterm_exits():
    """While inside, SIGTERM raises ``SystemExit(143)`` (so ``finally`` blocks run and the
    workers are stopped), where this is the main thread and SIGTERM has its default
    action; elsewhere nothing changes."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL):
        yield
        return

    def _exit(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _exit)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _stop(pool) -> None:
    """Terminate every worker of ``pool`` and their process groups, without waiting for
    the items they run; SIGINT and SIGTERM wait until this is done (a few seconds)."""
    masked = (hasattr(signal, "pthread_sigmask")
              and threading.current_thread() is threading.main_thread())
    if masked:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        # ProcessPoolExecutor has no public way to stop workers that are running an item
        # (shutdown waits for them), so its process table is read directly.
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            _signal_worker(proc, signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for proc in procs:
            proc.join(max(0.0, deadline - time.monotonic()))
        for proc in procs:
            if proc.is_alive():
                _signal_worker(proc, signal.SIGKILL)
                proc.join(1.0)
    finally:
        if masked:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _signal_worker(proc, sig: int) -> None:
    """Send ``sig`` to the worker's process group (it and what it started), or to the
    worker alone before it made its group."""
    pid = proc.pid
    if pid is None:
        return
    try:
        if os.getpgid(pid) == pid:
            os.killpg(pid, sig)
            return
    except OSError:
        pass
    with contextlib.suppress(OSError):
        os.kill(pid, sig)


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
