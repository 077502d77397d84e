"""Throughput of the numpy world and the env views, for B = 1, 64, 1024 rings.

Prints ring-steps/s (one ring advanced 0.1 s) and vehicle-steps/s, and the overhead of
each view as a ratio to the bare world measured in the same run:

* ``world``: RingCore with the simulated drivers, no env API (the reference);
* ``gymnasium``: RingAdvisorEnv (B = 1) / the registered vector env (B > 1), one call per
  hold of 50 steps;
* ``pettingzoo``: CarpRingParallelEnv, one call per simulation step, every driver
  action from the simulated-driver policy object; B > 1 means B env copies stepped in a
  Python loop (the PettingZoo env is one ring).
* ``episode``: one whole carp/Ring-v0 episode (900 warm-up + 3000 steps) through
  ``gymnasium.make("carp/Ring-v0")``, wall time.

Usage: python benchmarks/bench_envs.py [--quick]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import carp_bench
from carp_bench.envs.core import RingCore
from carp_bench.envs.gym_env import RingAdvisorEnv, RingAdvisorVectorEnv
from carp_bench.scenarios import get_scenario

# Timing needs no warm-up and a long horizon; the per-step work is the same.
TIMING = get_scenario("carp/Ring-v0").replace(id="bench/Ring-v0", warmup_steps=0,
                                               horizon_steps=1_000_000)
N = TIMING.num_vehicles


def _timed(fn, min_seconds: float) -> tuple[float, int]:
    """Call ``fn`` until ``min_seconds`` have passed; (seconds, calls)."""
    fn()  # warm caches
    start, calls = time.perf_counter(), 0
    while True:
        fn()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return elapsed, calls


def bench_world(B: int, seconds: float) -> float:
    core = RingCore(TIMING, batch_size=B)
    core.reset(np.arange(B), np.arange(B))
    core.set_advice(np.full((B, 1), 8.0), np.ones(B, bool))

    def one():
        core.step(core.simulated_commands())

    elapsed, calls = _timed(one, seconds)
    return B * calls / elapsed


def bench_gym(B: int, seconds: float) -> float:
    hold = 50
    if B == 1:
        env = RingAdvisorEnv(TIMING, hold_steps=hold)
        env.reset(seed=0)
        one = lambda: env.step(8)
    else:
        env = RingAdvisorVectorEnv(num_envs=B, scenario=TIMING, hold_steps=hold)
        env.reset(seed=0)
        actions = np.full(B, 8)
        one = lambda: env.step(actions)
    elapsed, calls = _timed(one, seconds)
    return B * hold * calls / elapsed


def bench_pettingzoo(B: int, seconds: float) -> float:
    envs = [carp_bench.parallel_env(TIMING, hold_steps=50) for _ in range(B)]
    obs = [e.reset(seed=i)[0] for i, e in enumerate(envs)]
    drivers = [e.simulated_driver("driver_0") for e in envs]

    def one():
        for i, e in enumerate(envs):
            o = obs[i]
            obs[i] = e.step({"advisor_0": 8, "driver_0": drivers[i](o["driver_0"])})[0]

    elapsed, calls = _timed(one, seconds)
    return B * calls / elapsed


def bench_episode(repeats: int) -> float:
    env = gym.make("carp/Ring-v0")
    times = []
    for seed in range(repeats):
        start = time.perf_counter()
        env.reset(seed=seed)
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(8)
            done = term or trunc
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter measurements")
    args = parser.parse_args()
    seconds = 0.5 if args.quick else 2.0
    print(f"{'view':<11} {'B':>5} {'ring-steps/s':>14} {'vehicle-steps/s':>16} {'vs world':>9}")
    for B in (1, 64, 1024):
        world = bench_world(B, seconds)
        rows = [("world", world), ("gymnasium", bench_gym(B, seconds)),
                ("pettingzoo", bench_pettingzoo(B, seconds if B < 1024 else 3 * seconds))]
        for name, rate in rows:
            print(f"{name:<11} {B:>5} {rate:>14,.0f} {rate * N:>16,.0f} {rate / world:>8.2f}x")
    median = bench_episode(3 if args.quick else 5)
    print(f"one full carp/Ring-v0 episode (3900 steps, gymnasium.make): {median:.3f} s (median)")


if __name__ == "__main__":
    main()
