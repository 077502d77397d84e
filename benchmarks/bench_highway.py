"""backend="highway" beside backend="numpy" and beside highway-env itself, in one run.

* ``ring``: steps/s of one ring (B = 1) of carp/RingTwoLane-v0 through ``RingCore.step``
  (IDM humans, one advised vehicle, the safety rule, scoring, and the world's move and
  lane changes), ``--steps`` steps after a reset (warm-up included in the reset, not in
  the timing), on each backend; best of ``--repeats``, timed alternately.
* ``highway-fast-v0``: highway-env's own env with its fast config
  (:func:`bench_peers.highway`, the same timing as there), steps/s.
* the ratios, and the estimated wall time of the scenario's leaderboard protocol on each
  backend: its episodes at each of its hold lengths, each ``warmup_steps +
  horizon_steps`` steps at the measured one-ring rate (the protocol runs rings in batches; numpy's batch
  is faster per ring than this, highway's is not, so numpy's figure is an upper bound).

Usage: python benchmarks/bench_highway.py [--steps 500] [--repeats 3] [--seconds 3]
Needs: carp-bench[highway].
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import carp_bench  # noqa: F401  (registers the Gymnasium ids)
from carp_bench.envs.core import RingCore
from carp_bench.scenarios import get_scenario

sys.path.insert(0, str(Path(__file__).parent))
from bench_peers import highway  # noqa: E402  (highway-fast-v0, timed as bench_peers does)

SCENARIO = get_scenario("carp/RingTwoLane-v0")


def ring_rate(backend: str, steps: int, seed: int = 0) -> float:
    """Steps/s of one ring after its reset (warm-up) on ``backend``."""
    core = RingCore(SCENARIO.replace(id="bench/TwoLane-v0", horizon_steps=steps + 1),
                    backend=backend)
    core.reset(np.arange(1), np.array([seed]))
    command = np.full((1, 1), 9.0)
    start = time.perf_counter()
    for _ in range(steps):
        core.step(command)
    rate = steps / (time.perf_counter() - start)
    core.close()
    return rate


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=3.0,
                        help="timing length of highway-fast-v0")
    args = parser.parse_args(argv)
    rates: dict[str, list[float]] = {"numpy": [], "highway": []}
    for _ in range(args.repeats):  # alternately, so load changes hit both sides alike
        for backend in rates:
            rates[backend].append(ring_rate(backend, args.steps))
    best = {b: max(r) for b, r in rates.items()}
    peer_rate, _ = highway(args.seconds)
    print(f"carp/RingTwoLane-v0, one ring ({SCENARIO.num_vehicles} vehicles, "
          f"{SCENARIO.num_lanes} lanes), {args.steps} steps after reset, best of "
          f"{args.repeats}:")
    for backend, rate in best.items():
        print(f"  backend={backend:8s} {rate:10.0f} steps/s")
    print(f"highway-env highway-fast-v0 (gymnasium.make, IDLE): {peer_rate:10.0f} env steps/s")
    print(f"ratios: numpy/highway {best['numpy'] / best['highway']:.1f}x, "
          f"highway/highway-fast-v0 {best['highway'] / peer_rate:.2f}x, "
          f"numpy/highway-fast-v0 {best['numpy'] / peer_rate:.1f}x")
    from carp_bench.leaderboard.protocol import get_protocol

    protocol = get_protocol(SCENARIO)
    episodes, holds = len(protocol.episodes), len(protocol.hold_steps)
    steps = episodes * holds * SCENARIO.total_steps
    print(f"its protocol ({episodes} episodes x {holds} hold length(s) x "
          f"{SCENARIO.total_steps} steps, one ring at a time):")
    for backend, rate in best.items():
        print(f"  backend={backend:8s} about {steps / rate / 60:7.1f} min")


if __name__ == "__main__":
    main()
