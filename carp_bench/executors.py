"""Map a function over work items: serially, in local processes, or as Ray tasks.

Results come back as each item finishes (callers that need an order sort them); the same
function runs on the same items whichever executor runs it, so the results are equal.

* ``serial``: in this process;
* ``local`` (default): a pool of spawned processes, one per core (each runs one thread of
  BLAS/torch, since the pool already uses every core);
* ``ray``: Ray tasks on the cluster at ``address``, or on a local Ray instance started
  (and shut down) here; :func:`executor_session` keeps one Ray session for several calls.

Stopping. The ``local`` pool never outlives the generator: when the caller stops early
(Ctrl-C's ``KeyboardInterrupt``, an exception, ``close()``), and on ``SIGTERM`` (turned
into ``SystemExit(143)`` while the pool runs, where this is the main thread and SIGTERM
has its default action; both raised by the loop that waits for results: within
:data:`SIGNAL_POLL_S` while it waits, else when the caller asks for the next result),
every worker and what it started is terminated (``SIGTERM``, then ``SIGKILL`` after
:data:`STOP_GRACE_S`) instead of waiting for the running items; further SIGINT/SIGTERM
are ignored until that is done.
Each worker is its own process group (so a terminal's Ctrl-C reaches the parent only,
which then stops them) and exits by itself if its parent dies (checked every
:data:`ORPHAN_CHECK_S`), so even a parent killed with ``SIGKILL`` leaves no worker behind.
"""

from __future__ import annotations

import atexit
import contextlib
import gc
import os
import signal
import threading
import time
from typing import Callable, Iterable, Iterator, TypeVar

from carp_bench.validation import positive_int

__all__ = ["EXECUTORS", "map_unordered", "executor_session", "default_workers", "THREAD_VARS",
           "STOP_GRACE_S", "ORPHAN_CHECK_S", "freeze_for_exit"]

#: Seconds a stopped worker gets to exit after ``SIGTERM`` before ``SIGKILL``.
STOP_GRACE_S = 2.0
#: Seconds between the pool's looks at whether a SIGINT or SIGTERM came while it waited.
SIGNAL_POLL_S = 0.1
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


def freeze_for_exit() -> None:
    """For a process about to exit: collect the garbage once (its finalizers run), then
    freeze what is still alive (``gc.freeze``), so the interpreter's shutdown does not
    walk every object the process loaded (torch, numba, the scenarios) in its own
    collections. Python does not promise to finalize objects alive at exit, so nothing
    may depend on that. The ``carp-bench`` command calls it before it exits, a ``local``
    worker at its exit (the pool's shutdown waits for the workers), the test suite at the
    end of each test process."""
    gc.collect()
    gc.freeze()


def _worker_init(parent_pid: int | None = None) -> None:
    atexit.register(freeze_for_exit)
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
    workers = positive_int(workers, "workers", none_means="(the executor's choice)")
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
    before = set(mp.active_children())
    # around the clean-up too: a second signal cannot cut it short
    with _stop_signals_once() as stop_if_signalled:
        try:
            pool = ProcessPoolExecutor(max_workers=min(workers, len(items)),
                                       mp_context=mp.get_context("spawn"),
                                       initializer=_worker_init, initargs=(os.getpid(),))
            pending = {pool.submit(fn, item) for item in items}
            while pending:
                stop_if_signalled()
                done, pending = wait(pending, timeout=SIGNAL_POLL_S,
                                     return_when=FIRST_COMPLETED)
                for fut in done:
                    yield fut.result()
            finished = True
        finally:
            if pool is not None:
                shut = False
                try:
                    if finished:
                        pool.shutdown(wait=True)
                        shut = True
                finally:  # stopped early: an exception, a signal, close()
                    if not shut:
                        _stop(pool, [p for p in mp.active_children() if p not in before])
            for v, value in saved.items():
                if value is None:
                    os.environ.pop(v, None)
                else:
                    os.environ[v] = value


@contextlib.contextmanager
def _stop_signals_once():
    """While inside (on the main thread, for the signals left at their defaults): the first
    SIGINT or SIGTERM is recorded, and the yielded ``stop_if_signalled()`` raises it, as
    ``KeyboardInterrupt`` or ``SystemExit(143)``, so the ``finally`` blocks run and stop the
    workers; a signal no call raised is raised when the block ends without an exception
    (the run finished: it stops there). Any later SIGINT or SIGTERM is ignored until then
    (``timeout -s INT`` sends two at once: to the process, then to its group), so the
    clean-up is never cut short. Elsewhere nothing changes.

    The handler itself never raises. Python runs it in whatever the main thread runs at
    that moment: in a garbage-collection callback (a ``multiprocessing`` ``Finalize``
    during the pool's shutdown) the exception was printed as "Exception ignored" and lost,
    so the run went on to exit 0 with a traceback; while ``submit()`` spawned a worker
    (which reads its start data from the parent after ``fork_exec`` returns) the data was
    never written and the worker printed an ``EOFError`` traceback. Raised by the caller's
    own frame, it is neither."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return
    fired = []
    raised = []

    def _record(signum, frame):
        if not fired:
            fired.append(signum)

    def stop_if_signalled():
        if fired and not raised:
            raised.append(True)
            if fired[0] == signal.SIGINT:
                raise KeyboardInterrupt
            raise SystemExit(128 + fired[0])

    previous = {}
    for sig, default in ((signal.SIGINT, signal.default_int_handler),
                         (signal.SIGTERM, signal.SIG_DFL)):
        if signal.getsignal(sig) is default:
            previous[sig] = signal.signal(sig, _record)
    try:
        yield stop_if_signalled
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    stop_if_signalled()


def _stop(pool, children) -> None:
    """Terminate every worker of ``pool`` (and their process groups) without waiting for
    the items they run: the pool's processes and ``children`` (the processes started
    while it ran, which include a worker interrupted before the pool recorded it)."""
    # ProcessPoolExecutor has no public way to stop workers that are running an item
    # (shutdown waits for them), so its process table is read directly.
    procs = {p.pid: p for p in (getattr(pool, "_processes", None) or {}).values()}
    procs.update((p.pid, p) for p in children)
    manager = getattr(pool, "_executor_manager_thread", None)  # shutdown() forgets it
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs.values():
        _signal_worker(proc, signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE_S
    for proc in procs.values():
        proc.join(max(0.0, deadline - time.monotonic()))
    for proc in procs.values():
        if proc.is_alive():
            _signal_worker(proc, signal.SIGKILL)
            proc.join(1.0)
    _release_manager(manager)


def _release_manager(thread) -> None:
    """Wait (at most :data:`STOP_GRACE_S`) for the pool's manager thread to end, then take
    it off the table that ``concurrent.futures`` wakes and joins at interpreter exit.

    That exit hook writes to the thread's wake-up pipe without the lock the thread takes
    to close it, so a manager still closing down at exit could make the interpreter
    print an ``OSError: [Errno 9]`` traceback; one still waiting on gone workers would
    hang the exit."""
    if thread is None:
        return
    thread.join(STOP_GRACE_S)
    from concurrent.futures import process

    getattr(process, "_threads_wakeups", {}).pop(thread, None)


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


def _import_ray():
    try:
        import ray
    except ImportError as err:  # pragma: no cover - depends on the install
        from carp_bench.extras import install_hint

        raise ValueError(f"executor='ray' needs Ray: {install_hint('ray')}") from err
    return ray


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A ``ConnectionError`` at once when ``address`` is ``HOST:PORT`` (``ray://`` too) and
    nothing listens there: ``ray.init`` would retry its connection for a minute or more
    before it failed. Other forms (``"auto"``) are left to Ray."""
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as err:
        raise ConnectionError(f"nothing listens at {host}:{port}: {err}") from None


def _ray_init(workers: int | None, address: str | None) -> bool:
    """Connect to the cluster at ``address`` (or start a local Ray instance of ``workers``
    CPUs) unless Ray is initialized already; whether this call did."""
    ray = _import_ray()
    if ray.is_initialized():
        return False
    kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
    if address:
        try:
            _check_reachable(address)
            ray.init(address=address, **kwargs)
        except ConnectionError as err:
            raise ValueError(f"address={address!r}: no Ray cluster answered there "
                             f"({str(err)[:200]}); allowed: the address of a running cluster "
                             "(`ray start --head` prints it), or no address for a local Ray "
                             "instance") from None
    else:
        ray.init(num_cpus=workers or default_workers(),
                 runtime_env={"env_vars": {v: "1" for v in THREAD_VARS}}, **kwargs)
    return True


@contextlib.contextmanager
def executor_session(executor: str, workers: int | None = None, address: str | None = None):
    """Around several :func:`map_unordered` calls with the same arguments: with
    ``executor="ray"``, one Ray session (connected, or started, here and shut down at the
    end, unless Ray was initialized already) serves them all, so that its worker
    processes, and what they imported, serve every call; otherwise nothing. Each call
    alone would start and shut down its own."""
    started = executor == "ray" and _ray_init(workers, address)
    try:
        yield
    finally:
        if started:
            _import_ray().shutdown()


def _ray(fn, items, workers: int | None, address: str | None):
    ray = _import_ray()
    started = _ray_init(workers, address)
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
