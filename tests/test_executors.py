"""The local process pool: results, and what stopping it early leaves behind."""

from __future__ import annotations

import time
from concurrent.futures import process

import pytest

from carp_bench.executors import map_unordered


def _square_slowly(x: int) -> int:
    time.sleep(0.05 if x == 0 else 5.0)
    return x * x


def _square(x: int) -> int:
    return x * x


@pytest.mark.slow  # worker processes (whole suite, CI)
def test_local_and_serial_give_the_same_results():
    items = list(range(7))
    assert (sorted(map_unordered(_square, items, "local", workers=2))
            == sorted(map_unordered(_square, items, "serial")) == [x * x for x in items])


@pytest.mark.slow  # worker processes (whole suite, CI)
def test_stopping_early_leaves_no_worker_and_no_manager_for_the_exit_hook():
    """Closing the generator mid-run stops the workers at once (not after their 5 s
    items) and ends the pool's manager thread, so interpreter exit neither waits on it
    nor races it for its wake-up pipe (which printed an ``OSError`` traceback)."""
    import multiprocessing as mp

    before = set(mp.active_children())
    results = map_unordered(_square_slowly, [0, 1, 2], "local", workers=2)
    assert next(results) == 0
    start = time.monotonic()
    results.close()
    assert time.monotonic() - start < 4.0
    assert [p for p in mp.active_children() if p not in before and p.is_alive()] == []
    assert [t for t in process._threads_wakeups if t.is_alive()] == []


def test_bad_executor_and_workers_name_the_parameter():
    with pytest.raises(ValueError, match="executor='threads' is invalid"):
        list(map_unordered(_square, [1], "threads"))
    with pytest.raises(ValueError, match="workers=0 is invalid"):
        list(map_unordered(_square, [1], "local", workers=0))


@pytest.mark.slow  # a fresh interpreter (whole suite, CI)
def test_a_local_worker_freezes_what_is_alive_when_it_exits():
    """A ``local`` worker's exit functions end with ``freeze_for_exit`` (the pool's
    shutdown waits for its workers' exits), run here in a throwaway process."""
    import subprocess
    import sys

    probe = ("import atexit, gc\n"
             "from carp_bench import executors\n"
             "executors._worker_init(None)\n"
             "before = gc.get_freeze_count()\n"
             "atexit._run_exitfuncs()\n"
             "print(before == 0, gc.get_freeze_count() > 0)\n")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["True", "True"], done.stdout


def test_a_ray_address_where_no_cluster_answers_names_the_parameter():
    """``address`` of a cluster that is not there is a ``ValueError`` naming ``address``
    (Ray's own ``ConnectionError`` said neither which argument nor what to pass)."""
    pytest.importorskip("ray", reason="the ray extra is not installed")
    with pytest.raises(ValueError, match=r"address='127\.0\.0\.1:1': no Ray cluster answered "
                                         r"there .*allowed: the address of a running cluster"):
        list(map_unordered(_square, [1], "ray", address="127.0.0.1:1"))


def test_a_signal_is_recorded_by_the_handler_and_raised_by_the_caller_once():
    """The handler never raises (raised inside a garbage-collection callback during the
    pool's shutdown, the exception was printed as ignored and lost): the first SIGTERM is
    raised by ``stop_if_signalled()``, or when the block ends; a second one is ignored;
    outside the block SIGTERM's own handler is back. (SIGTERM, not SIGINT: a shell without
    job control starts its background jobs with SIGINT ignored, and the block leaves an
    ignored signal alone.)"""
    import os
    import signal
    import threading

    from carp_bench.executors import _stop_signals_once

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signals reach the main thread only, and this test runs elsewhere")
    # the block takes SIGTERM over only at its default action; another test in this
    # worker (Ray's init) may have left a handler of its own: put back at the end
    earlier = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    reached = []
    try:
        with pytest.raises(SystemExit) as stopped:
            with _stop_signals_once() as stop_if_signalled:
                stop_if_signalled()  # nothing yet
                os.kill(os.getpid(), signal.SIGTERM)
                os.kill(os.getpid(), signal.SIGTERM)  # a second one: ignored
                time.sleep(0.01)  # the handler has run by now, and raised nothing
                reached.append("after the signals")
                stop_if_signalled()
                reached.append("not reached")
        assert reached == ["after the signals"] and stopped.value.code == 143
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
        # a signal that no call raised is raised as the block ends
        with pytest.raises(SystemExit):
            with _stop_signals_once():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.01)
                reached.append("the block's end")
        assert reached[-1] == "the block's end"
    finally:
        signal.signal(signal.SIGTERM, earlier)
