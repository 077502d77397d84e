"""The multi-lane numpy world's lane changes, now and as they were, in one run.

For each multi-lane road (carp/RingTwoLane-v0, carp/Merge-v0, carp/Highway-v0), with its
leaderboard protocol's batch of rings (25) and the simulated drivers:

* ``mobil``: milliseconds per call of :func:`carp_bench.behaviour.lanes.mobil_lane_changes`
  beside the whole-ring scan it replaced (``tests/mobil_reference.py``), on the same
  recorded states (the calls of ``--states`` steps after ``--settle`` steps from
  reset), each implementation timed over all of them, alternately, best of
  ``--repeats``; both must return the same lanes. Also the new one given the leaders
  the world has cached (as the numpy world calls it; the old one computed them).
* ``episode``: seconds of one whole episode of the batch (the scenario's warm-up and
  horizon, ``--horizon`` to shorten it) through ``RingCore.step`` on the numpy world,
  beside the same on the world of the reference (its step, the scan, the leaders
  computed again after the move), alternately, best of ``--repeats``; both must end in
  the same state to the bit.

Ratios are old / new, measured in this run. The leaderboard re-scores
(``carp-bench verify``) run the same worlds under a policy.

Usage: python benchmarks/bench_lanes.py [--repeats 2] [--states 200] [--horizon H] [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import carp_bench  # noqa: F401  (registers the scenarios)
from carp_bench.envs.core import RingCore
from carp_bench.leaderboard.protocol import get_protocol
from carp_bench.scenarios import get_scenario
from carp_bench.world import numpy_world
from carp_bench.behaviour.lanes import mobil_lane_changes

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from mobil_reference import (ReferenceNumpyRingWorld,  # noqa: E402  (the old step)
                             reference_mobil_lane_changes)

ROADS = ("carp/RingTwoLane-v0", "carp/Merge-v0", "carp/Highway-v0")


def recorded_calls(scenario, batch_size: int, settle: int, states: int) -> list[tuple]:
    """The arguments ``(x, v, lanes, deciders, in_lane, gaps)`` of the numpy world's
    MOBIL calls in ``states`` steps after ``settle`` steps from reset (seeds ``0 ..
    batch_size - 1``); ``in_lane`` and ``gaps`` are what the world's cache gave it."""
    sc = scenario.replace(id="bench/Lanes-v0", warmup_steps=0,
                          horizon_steps=settle + states + 1)
    core = RingCore(sc, batch_size=batch_size)
    core.reset(np.arange(batch_size), np.arange(batch_size))
    for _ in range(settle):
        core.step(core.simulated_commands())
    calls = []

    def record(x, v, lanes, deciders, scenario, in_lane, gaps):
        calls.append((x.copy(), v.copy(), lanes.copy(), deciders.copy(), in_lane, gaps))
        return fast(x, v, lanes, deciders, scenario, in_lane, gaps)

    fast = numpy_world._mobil_lane_changes
    numpy_world._mobil_lane_changes = record
    try:
        for _ in range(states):
            core.step(core.simulated_commands())
    finally:
        numpy_world._mobil_lane_changes = fast
    return calls


def time_mobil(scenario, calls, repeats: int) -> dict[str, float]:
    """Best milliseconds per call over ``calls`` of the old step (``old``), the new one
    (``new``) and the new one given the leaders from the world's cache (``cached``)."""
    def cached(x, v, lanes, deciders, scenario, in_lane, gaps):
        return mobil_lane_changes(x, v, lanes, deciders, scenario, in_lane, gaps)

    steps = {"old": reference_mobil_lane_changes, "new": mobil_lane_changes, "cached": cached}
    for args in calls:  # the same decisions, or the timing compares nothing
        want = reference_mobil_lane_changes(*args[:4], scenario)
        np.testing.assert_array_equal(mobil_lane_changes(*args[:4], scenario), want)
        np.testing.assert_array_equal(cached(*args[:4], scenario, *args[4:]), want)
    best = dict.fromkeys(steps, np.inf)
    for _ in range(repeats):
        for name, fn in steps.items():
            start = time.perf_counter()
            for args in calls:
                if name == "cached":
                    fn(*args[:4], scenario, *args[4:])
                else:
                    fn(*args[:4], scenario)
            best[name] = min(best[name], 1e3 * (time.perf_counter() - start) / len(calls))
    return best


def run_episode(scenario, batch_size: int, reference: bool) -> tuple[float, tuple]:
    """Seconds of one episode of ``batch_size`` rings (seeds ``0 ..``), and its end state."""
    world = ReferenceNumpyRingWorld(scenario, batch_size) if reference else None
    core = RingCore(scenario, batch_size=batch_size, world=world)
    start = time.perf_counter()
    core.reset(np.arange(batch_size), np.arange(batch_size))
    for _ in range(scenario.horizon_steps):
        core.step(core.simulated_commands())
    seconds = time.perf_counter() - start
    w = core.world
    return seconds, (w.positions_m.copy(), w.speeds_mps.copy(), w.lanes.copy(),
                     w.lane_changes.copy())


def time_episode(scenario, batch_size: int, repeats: int) -> dict[str, float]:
    """Best seconds of one episode on each world; the end states must be equal."""
    best, ends = {"old": np.inf, "new": np.inf}, {}
    for _ in range(repeats):
        for name in best:
            seconds, ends[name] = run_episode(scenario, batch_size, name == "old")
            best[name] = min(best[name], seconds)
    for a, b in zip(ends["old"], ends["new"]):
        np.testing.assert_array_equal(a, b)
    return best


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--settle", type=int, default=600,
                        help="steps from reset before the recorded MOBIL states")
    parser.add_argument("--states", type=int, default=200)
    parser.add_argument("--horizon", type=int, default=None,
                        help="horizon steps of the timed episode (default: the scenario's)")
    parser.add_argument("--quick", action="store_true",
                        help="--settle 300 --states 50 --horizon 300 --repeats 1")
    args = parser.parse_args(argv)
    if args.quick:
        args.settle, args.states, args.horizon, args.repeats = 300, 50, 300, 1
    for road in ROADS:
        sc = get_scenario(road)
        batch = get_protocol(sc).batch_size
        calls = recorded_calls(sc, batch, args.settle, args.states)
        mobil = time_mobil(sc, calls, args.repeats)
        episode_sc = sc if args.horizon is None else sc.replace(
            id="bench/Episode-v0", horizon_steps=args.horizon)
        steps = episode_sc.warmup_steps + episode_sc.horizon_steps
        episode = time_episode(episode_sc, batch, args.repeats)
        print(f"{road}: {batch} rings x {sc.num_vehicles} vehicles, {sc.num_lanes} lanes")
        print(f"  mobil_lane_changes: old {mobil['old']:7.3f} ms/call, new "
              f"{mobil['new']:7.3f} ms/call, {mobil['old'] / mobil['new']:5.1f}x; with the "
              f"world's cached leaders {mobil['cached']:7.3f} ms/call, "
              f"{mobil['old'] / mobil['cached']:5.1f}x ({len(calls)} recorded calls, best of "
              f"{args.repeats})")
        print(f"  episode ({steps} steps): old {episode['old']:7.2f} s "
              f"({1e3 * episode['old'] / steps:.2f} ms/step), new {episode['new']:7.2f} s "
              f"({1e3 * episode['new'] / steps:.2f} ms/step), "
              f"{episode['old'] / episode['new']:5.1f}x, same end state")


if __name__ == "__main__":
    main()
