"""Run a function in a forked child process and take what it puts on a queue (the tests
that check that a forked copy of a pool or of a prefetching env does not hang)."""

from __future__ import annotations

import multiprocessing as mp


def run_forked(target, *args, timeout: float = 60.0):
    """``(value, exitcode)``: ``target(*args, queue)`` run in a forked child, the value
    it put on ``queue``; a child still alive after ``timeout`` s is killed."""
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=target, args=(*args, queue), daemon=True)
    child.start()
    try:
        value = queue.get(timeout=timeout)
        child.join(timeout=timeout)
    finally:
        if child.is_alive():
            child.kill()
    return value, child.exitcode
