"""The compiled hold (``backend="numba"``) on one thread and on several, by batch size.

For each B: ``RingCore.run_hold`` (50-step holds) and ``RingCore.reset`` (with its
warm-up) timed with ``threads=1`` and ``threads=N`` alternately (best of ``--repeats``),
and their ratio, on ``--scenario`` (default carp/Ring-v0) with ``--advised`` advised
vehicles a ring; this is what :data:`carp_bench.envs.kernel.MIN_THREADED_WORK` was chosen
from. Results are the same to the bit on any thread count.

Usage: python benchmarks/bench_threads.py [--threads N] [--repeats R] [--min-work W]
       [--scenario ID] [--advised K] [--batches 1,2,...]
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
from carp_bench.scenarios import get_scenario

sys.path.insert(0, str(Path(__file__).parent))
from bench_envs import _timed  # noqa: E402
from bench_peers import HOLD, RING, paired, timing  # noqa: E402

RING_ID = RING.id


def _scenario(scenario: str, B: int):
    """carp/Ring-v0: bench_peers' timing ring (no warm-up); another road as it is (its
    warm-up, so that the holds run in its waves) with a horizon long enough for the
    timing."""
    if scenario == RING_ID:
        return timing(B)
    return get_scenario(scenario).replace(id="bench/Threads-v0",
                                          horizon_steps=max(20_000, 4_000_000 // B))


def holds(B: int, threads: int, seconds: float, scenario: str = RING_ID, k: int = 1) -> float:
    """Ring-steps/s of run_hold."""
    core = RingCore(_scenario(scenario, B), batch_size=B, num_advised=k, backend="numba",
                    threads=threads)
    core.reset(np.arange(B), np.arange(B))
    advice = np.full((B, k), 8.0)
    elapsed, calls = _timed(lambda: core.run_hold(advice), seconds)
    return B * HOLD * calls / elapsed


def resets(B: int, threads: int, seconds: float, scenario: str = RING_ID, k: int = 1) -> float:
    """Resets (ring episodes started, warm-up included) per second."""
    core = RingCore(scenario, batch_size=B, num_advised=k, backend="numba", threads=threads)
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
    parser.add_argument("--min-work", type=int, default=None,
                        help="MIN_THREADED_WORK (vehicle-steps a thread) for this run "
                             "(0: always split)")
    parser.add_argument("--scenario", default=RING_ID)
    parser.add_argument("--advised", type=int, default=1, help="advised vehicles a ring")
    parser.add_argument("--batches", default="1,2,4,8,16,32,64,256,1024")
    args = parser.parse_args()
    if args.min_work is not None:
        kernel.MIN_THREADED_WORK = max(1, args.min_work)
    n, s, R, sc, k = args.threads, args.seconds, args.repeats, args.scenario, args.advised
    holds(1, 1, 0.01, sc, k)  # compile / load the kernel
    N = get_scenario(sc).num_vehicles
    print(f"{sc} ({N} vehicles, {k} advised a ring): threads={n} vs 1, MIN_THREADED_WORK="
          f"{kernel.MIN_THREADED_WORK:,} vehicle-steps a thread, best of {R}, "
          f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f}")
    print(f"{'B':>5} {'veh-steps/thr':>13} {'hold 1 thr':>14} {'hold n thr':>14} {'ratio':>6} "
          f"{'reset 1 thr':>12} {'reset n thr':>12} {'ratio':>6}   (ring-steps/s, resets/s)")
    for B in (int(b) for b in args.batches.split(",")):
        h1, hn = paired(lambda: holds(B, 1, s, sc, k), lambda: holds(B, n, s, sc, k), R)
        r1, rn = paired(lambda: resets(B, 1, s, sc, k), lambda: resets(B, n, s, sc, k), R)
        print(f"{B:>5} {B * HOLD * N // n:>13,} {h1:>14,.0f} {hn:>14,.0f} {hn / h1:>6.2f} "
              f"{r1:>12,.1f} {rn:>12,.1f} {rn / r1:>6.2f}", flush=True)
    time.sleep(0)


if __name__ == "__main__":
    main()
