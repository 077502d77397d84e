"""Regenerate the README's figures into benchmarks/figures/.

    python benchmarks/figures.py

* ``speed_time_idm.png`` / ``speed_time_osl.png``: speed-time diagrams of one episode
  (seed 0) with no advice and with constant advice (the OSL speed, offset-0 driver);
* ``osl_sweep.png``: the OSL sweep curve (10 episodes per speed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from carp_bench.behaviour.driver import DriverTraits
from carp_bench.envs.gym_env import RingAdvisorVectorEnv
from carp_bench.evaluation import osl_sweep
from carp_bench.plots import plot_osl_curve, speed_time_diagram
from carp_bench.scenarios import get_scenario

OUT = Path(__file__).parent / "figures"


def episode(advice_mps: float, seed: int = 0) -> dict:
    env = RingAdvisorVectorEnv(num_envs=1, hold_steps=50, record=True, advice_levels=None,
                               driver_traits=DriverTraits(reaction_time_s=2.0, offset_mps=0.0))
    env.reset(seed=[seed])
    done = False
    while not done:
        _, _, term, trunc, _ = env.advise(np.array([advice_mps]))
        done = bool(term[0] or trunc[0])
    return env.core.trajectory(0)


def main() -> None:
    OUT.mkdir(exist_ok=True)
    osl = get_scenario("carp/Ring-v0").osl_speed_mps
    speed_time_diagram(episode(np.nan), OUT / "speed_time_idm.png",
                       "carp/Ring-v0, no advice (idm): stop-and-go waves")
    speed_time_diagram(episode(osl), OUT / "speed_time_osl.png",
                       f"carp/Ring-v0, constant advice {osl} m/s (osl), offset-0 driver")
    curve = osl_sweep("carp/Ring-v0", 50, list(np.arange(4.0, 14.01, 0.25)), 10, 0)
    best = max(curve, key=lambda c: c["system_mean_speed_mps"])
    plot_osl_curve(curve, best, OUT / "osl_sweep.png", "OSL sweep, carp/Ring-v0")
    print(f"wrote figures to {OUT}")


if __name__ == "__main__":
    main()
