"""Steps/s of one ring on the numpy, libsumo (``sumo``) and TraCI (``traci``) backends.

Measured in the same run, on the same scenario (``carp/Ring-v0`` unless ``--scenario``),
each with its ratio to numpy:

* ``world``: ``world.step`` alone with given speeds (the cost of the backend itself);
* ``core``: ``RingCore.step`` with IDM humans and the simulated driver (what an env
  step costs, per simulation step);
* ``episode`` (with ``--episode``): one whole episode (reset + 900 warm-up + 3000
  steps) through RingCore, wall time.

The TraCI backend sends one ``setSpeed`` round trip per vehicle whose speed changed, so
it is the slowest; libsumo makes the same calls in-process.

Usage: python benchmarks/bench_sumo.py [--quick] [--episode] [--scenario ID]
Needs the SUMO wheels: pip install 'carp-bench[sumo]'.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from carp_bench.envs.core import RingCore
from carp_bench.scenarios import get_scenario
from carp_bench.world import make_world

sys.path.insert(0, str(Path(__file__).parent))
from bench_envs import _timed  # noqa: E402  (the same timing loop for every benchmark)

BACKENDS = ("numpy", "sumo", "traci")


def bench_world(backend: str, scenario, seconds: float) -> float:
    """Bare world steps/s: evenly spaced, every speed changes every step (5 or 5.1 m/s)."""
    world = make_world(backend, scenario, 1)
    try:
        N, L = scenario.num_vehicles, scenario.ring_length_m
        world.reset([0], (np.arange(N) * L / N)[None], np.full((1, N), 5.0))
        speeds = [np.full((1, N), 5.0), np.full((1, N), 5.1)]
        turn = [0]

        def one():
            turn[0] ^= 1
            world.step(speeds[turn[0]])
            world.gaps_m  # what every caller reads next

        elapsed, calls = _timed(one, seconds)
    finally:
        world.close()
    return calls / elapsed


def bench_core(backend: str, scenario, seconds: float) -> float:
    """RingCore steps/s with IDM humans and the simulated driver, after the warm-up."""
    timing = scenario.replace(id="bench/SumoTiming-v0", horizon_steps=10_000_000)
    core = RingCore(timing, backend=backend)
    try:
        core.reset([0], [0])
        core.set_advice(np.full((1, 1), 8.0), np.ones(1, bool))

        def one():
            core.step(core.simulated_commands())

        elapsed, calls = _timed(one, seconds)
    finally:
        core.close()
    return calls / elapsed


def bench_episode(backend: str, scenario) -> float:
    """Wall time [s] of one episode: reset (with warm-up) and the whole horizon."""
    core = RingCore(scenario, backend=backend)
    try:
        start = time.perf_counter()
        core.reset([0], [0])
        while not core.done[0]:
            commands = core.simulated_commands()
            core.set_advice(np.full((1, 1), 8.0), ~core.done)
            core.step(commands)
        return time.perf_counter() - start
    finally:
        core.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter measurements")
    parser.add_argument("--episode", action="store_true", help="also time a whole episode")
    parser.add_argument("--scenario", default="carp/Ring-v0", help="scenario id")
    args = parser.parse_args()
    scenario = get_scenario(args.scenario)
    seconds = 0.5 if args.quick else 2.0
    print(f"{scenario.id}: {scenario.num_vehicles} vehicles, {scenario.ring_length_m} m, "
          f"one ring")
    print(f"{'measure':<8} {'backend':<7} {'steps/s':>10} {'vs numpy':>9}")
    for name, bench in (("world", bench_world), ("core", bench_core)):
        rates = {b: bench(b, scenario, seconds) for b in BACKENDS}
        for b in BACKENDS:
            print(f"{name:<8} {b:<7} {rates[b]:>10,.0f} {rates[b] / rates['numpy']:>8.3f}x")
    if args.episode:
        times = {b: bench_episode(b, scenario) for b in BACKENDS}
        for b in BACKENDS:
            print(f"{'episode':<8} {b:<7} {times[b]:>9.2f}s  ({times[b] / times['numpy']:.2f}x "
                  f"the numpy time)")


if __name__ == "__main__":
    main()
