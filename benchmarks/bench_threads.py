"""The compiled hold (``backend="numba"``) on one thread and on several, by batch size.

For each B: ``RingCore.run_hold`` (50-step holds) and ``RingCore.reset`` (with its
900-step warm-up) timed with ``threads=1`` and ``threads=N`` alternately (best of
``--repeats``), and their ratio; this is what :data:`carp_bench.envs.kernel.MIN_THREADED_STEPS`
was chosen from. Results are the same to the bit on any thread count.

Usage: python benchmarks/bench_threads.py [--threads N] [--repeats R] [--min-steps S]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from carp_bench.envs import kernel
from carp_bench.envs.core import RingCore

sys.path.insert(0, str(Path(__file__).parent))
from bench_envs import _timed  # noqa: E402
from bench_peers import HOLD, paired, timing  # noqa: E402


def holds(B: int, threads: int, seconds: float) -> float:
    """Ring-steps/s of run_hold."""
    core = RingCore(timing(B), batch_size=B, backend="numba", threads=threads)
    core.reset(np.arange(B), np.arange(B))
    advice = np.full((B, 1), 8.0)
    elapsed, calls = _timed(lambda: core.run_hold(advice), seconds)
    return B * HOLD * calls / elapsed


def resets(B: int, threads: int, seconds: float) -> float:
    """Resets (ring episodes started, warm-up included) per second."""
    core = RingCore("carp/Ring-v0", batch_size=B, backend="numba", threads=threads)
    rings, seed = np.arange(B), [0]

    def one():
        seed[0] += B
        core.reset(rings, rings + seed[0])

    elapsed, calls = _timed(one, seconds)
    return B * calls / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=0.5)
    parser.add_argument("--min-steps", type=int, default=None,
                        help="MIN_THREADED_STEPS for this run (0: always split)")
    parser.add_argument("--batches", default="1,2,4,8,16,32,64,256,1024")
    args = parser.parse_args()
    if args.min_steps is not None:
        kernel.MIN_THREADED_STEPS = max(1, args.min_steps)
    n, s, R = args.threads, args.seconds, args.repeats
    holds(1, 1, 0.01)  # compile / load the kernel
    print(f"threads={n} vs 1, MIN_THREADED_STEPS={kernel.MIN_THREADED_STEPS}, best of {R}, "
          f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f}")
    print(f"{'B':>5} {'hold 1 thr':>14} {'hold n thr':>14} {'ratio':>6} "
          f"{'reset 1 thr':>12} {'reset n thr':>12} {'ratio':>6}   (ring-steps/s, resets/s)")
    for B in (int(b) for b in args.batches.split(",")):
        h1, hn = paired(lambda: holds(B, 1, s), lambda: holds(B, n, s), R)
        r1, rn = paired(lambda: resets(B, 1, s), lambda: resets(B, n, s), R)
        print(f"{B:>5} {h1:>14,.0f} {hn:>14,.0f} {hn / h1:>6.2f} {r1:>12,.1f} {rn:>12,.1f} "
              f"{rn / r1:>6.2f}", flush=True)
    time.sleep(0)


if __name__ == "__main__":
    main()
