"""Where a one-ring view's time goes beside the world it wraps, in one run.

For the Gymnasium view on numba (one 50-step hold per step) and the PettingZoo view on
numpy (one 0.1 s step per step), on the timing ring of ``bench_peers.py``:

* ``world`` / ``view``: microseconds per call of the world's loop (``RingCore.run_hold``,
  or ``RingCore.step`` with the simulated drivers) and of the view's loop, timed
  alternately in CPU time (``time.thread_time``, so other processes count little), best
  of ``--rounds`` rounds of ``--calls`` calls;
* ``parts alone``: the view's own work per step timed alone, each part in a tight loop
  of its own (Gymnasium: decode, observation, info; PettingZoo: the action checks and
  decode, the observations, the infos);
* ``in place``: what the same fixed piece of plain Python and small-array work (a few
  dicts, a cast, a list, ~1 us alone) adds when it runs between the world's calls.

The last line is the point: work of this kind costs two to four times more between
the world's calls than in a loop of its own, which is why a view adds several times what
its parts take alone (README, "Performance").

Usage: python benchmarks/bench_view_overhead.py [--rounds 30] [--calls 400]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_peers import HOLD, TIMING, world_step_and_pettingzoo_calls  # noqa: E402

from carp_bench.envs.core import RingCore  # noqa: E402
from carp_bench.envs.gym_env import RingAdvisorEnv  # noqa: E402
from carp_bench.envs.spaces import check_action_dict, decode_driver_action  # noqa: E402


def per_call(fn, calls: int) -> float:
    """CPU microseconds per call of ``fn`` over ``calls`` calls."""
    start = time.thread_time()
    for _ in range(calls):
        fn()
    return (time.thread_time() - start) / calls * 1e6


def best(fns: dict, rounds: int, calls: int) -> dict:
    """The best per-call time of each of ``fns``, timed alternately."""
    times = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            times[name].append(per_call(fn, calls))
    return {name: min(t) for name, t in times.items()}


_A, _B = np.zeros(3), np.zeros((1, 5), np.float32)


def python_work():
    """A fixed piece of a view's kind of work: dicts, a cast, a list, an item."""
    d = {"a": 1, "b": 2.0, "c": {"x": 1.0, "y": 2.0, "z": 3.0}}
    return dict(d, k=True), dict(d), _A.astype(np.float32), _B[0], _A.tolist(), _B.item(0)


def gymnasium(rounds: int, calls: int) -> None:
    env = RingAdvisorEnv(TIMING, hold_steps=HOLD, backend="numba")
    env.reset(seed=0)
    core, advice = env.core, np.full((1, 1), 8.0)
    t = best({"world": lambda: core.run_hold(advice, None), "view": lambda: env.step(8)},
             rounds, calls)
    terms = core.run_hold(advice, None)
    parts = best({"decode": lambda: env.codec.decode(8), "observation": lambda: env._observe(0),
                  "info": lambda: env._info(0, terms, 8.0)}, rounds, calls * 10)
    report("Gymnasium view, numba (one hold per step)", t, parts)


def pettingzoo(rounds: int, calls: int) -> None:
    world, view, env = world_step_and_pettingzoo_calls()  # bench_peers' pair
    t = best({"world": world, "view": view}, rounds, calls)
    driver = env.simulated_driver("driver_0")
    obs = env._observations()
    actions = {"advisor_0": 8, "driver_0": driver(obs["driver_0"])}
    terms = env.core.last_terms

    def checks():
        check_action_dict(actions, env.possible_agents, env.agents, env._agent_set)
        env._commands[0, 0] = decode_driver_action(actions["driver_0"], env.scenario, "x")

    # (the observations include the drivers' observation, which the world's loop makes too)
    parts = best({"checks + decode": checks, "observations (with the drivers')": env._observations,
                  "infos": lambda: env._infos(terms)}, rounds, calls * 10)
    report("PettingZoo view, numpy (one step per step)", t, parts)


def in_place(rounds: int, calls: int) -> None:
    world = RingCore(TIMING)
    world.reset([0], [0])
    world.set_advice(np.full((1, 1), 8.0), np.ones(1, bool))

    def both():
        world.step(world.simulated_commands())
        python_work()

    t = best({"world": lambda: world.step(world.simulated_commands()), "world + work": both,
              "work alone": python_work}, rounds, calls)
    print("the same piece of work, alone and between the world's steps")
    print(f"  alone {t['work alone']:6.2f} us; between steps it adds "
          f"{t['world + work'] - t['world']:6.2f} us "
          f"({(t['world + work'] - t['world']) / t['work alone']:.1f}x)")


def report(title: str, t: dict, parts: dict) -> None:
    print(title)
    print(f"  world {t['world']:7.2f} us   view {t['view']:7.2f} us   "
          f"view adds {t['view'] - t['world']:6.2f} us   ratio {t['world'] / t['view']:.3f}")
    print("  parts alone: " + ", ".join(f"{k} {v:.2f} us" for k, v in parts.items())
          + f"  (sum {sum(parts.values()):.2f} us)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--calls", type=int, default=400)
    args = parser.parse_args()
    gymnasium(args.rounds, args.calls)
    pettingzoo(args.rounds, args.calls)
    in_place(args.rounds, args.calls)


if __name__ == "__main__":
    main()
