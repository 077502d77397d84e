"""Regenerate the README's figures into benchmarks/figures/.

    python benchmarks/figures.py

* ``speed_time_idm.png`` / ``speed_time_osl.png``: speed-time diagrams of one episode
  (seed 0) with no advice and with constant advice (the OSL speed, offset-0 driver);
* ``osl_sweep.png``: the OSL sweep curve (10 episodes per speed);
* ``speed_time_<Scenario>.png`` for the roads of several lanes (no advice, seed 0) and
  ``roads.png``: each road from above at the end of its warm-up (the ``rgb_array`` frame);
* ``highway_render.png``: carp/RingTwoLane-v0 on ``backend="highway"`` drawn by
  highway-env's renderer (its ``rgb_array`` frame) after the warm-up and 6 holds (300
  steps) of constant OSL advice, the advised vehicle green, its speed and advice written on it.

* ``speed_time_<Road>-v1.png`` for each penetration task: one board episode (δ = 50,
  episode 0, re-simulated from its seed) without advice (``idm``) and under the board's
  best learned advisor (the learned result with the highest mean system score there),
  stacked on one time axis, so the waves with and without advice can be compared.

``python benchmarks/figures.py roads`` makes only the roads' kinds; ``python
benchmarks/figures.py tasks`` only the penetration tasks';
``python benchmarks/figures.py highway`` only the last (it needs carp-bench[highway]).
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


ROADS = ("carp/Ring-v0", "carp/RingTwoLane-v0", "carp/Merge-v0", "carp/Highway-v0")


def episode(advice_mps: float, seed: int = 0, scenario: str = "carp/Ring-v0") -> dict:
    env = RingAdvisorVectorEnv(num_envs=1, scenario=scenario, hold_steps=50, record=True,
                               advice_levels=None,
                               driver_traits=DriverTraits(reaction_time_s=2.0, offset_mps=0.0))
    env.reset(seed=[seed])
    done = False
    while not done:
        _, _, term, trunc, _ = env.advise(np.array([advice_mps]))
        done = bool(term[0] or trunc[0])
    return env.core.trajectory(0)


def roads() -> None:
    """A speed-time diagram of each road of several lanes, and all roads from above."""
    from PIL import Image

    from carp_bench.envs.core import RingCore

    OUT.mkdir(exist_ok=True)
    frames = []
    for sid in ROADS:
        sc = get_scenario(sid)
        if sc.num_lanes > 1:
            speed_time_diagram(episode(np.nan, scenario=sid),
                               OUT / f"speed_time_{sid.split('/')[1]}.png",
                               f"{sid}, no advice (idm): {sc.num_vehicles} vehicles, "
                               f"{sc.num_lanes} lanes")
        core = RingCore(sid)
        core.reset([0], [0])
        frames.append(core.frame(0))
    Image.fromarray(np.concatenate(frames, axis=1)).save(OUT / "roads.png", optimize=True)


def tasks(leaderboard_dir: Path = Path(__file__).parents[1] / "leaderboards",
          hold: int = 50, episode_index: int = 0) -> None:
    """Each penetration task's board episode without advice and under its best learned
    advisor (see the module docstring)."""
    import json

    from carp_bench.experiments.tasks import TASK_SCENARIOS
    from carp_bench.leaderboard.diagrams import resimulate
    from carp_bench.leaderboard.verdicts import is_learned
    from carp_bench.plots import speed_time_comparison
    from carp_bench.scoring.metrics import metric

    OUT.mkdir(exist_ok=True)
    for sid in TASK_SCENARIOS:
        board = leaderboard_dir / sid
        results = {p: json.loads(p.read_text()) for p in sorted(board.glob("*.json"))}
        learned = [(r["results"][str(hold)]["aggregates"]["system_cf"]["mean"], p)
                   for p, r in results.items() if is_learned(r) and str(hold) in r["results"]]
        best = max(learned)[1]
        panels = []
        for path in (board / "idm.json", best):
            record, fresh, trajectory, _ = resimulate(path, episode_index, hold)
            name = results[path]["submission"]["name"]
            assert fresh["system_mean_speed_mps"] == record["system_mean_speed_mps"], path
            panels.append((trajectory, f"{name}: system score {metric('system_cf').value(record):.2f} "
                                       f"(all vehicles: mean speed {record['system_mean_speed_mps']:.2f} "
                                       f"m/s, std {record['system_speed_std_mps']:.2f} m/s)"))
        speed_time_comparison(panels, OUT / f"speed_time_{sid.split('/')[1]}.png",
                              f"{sid}, board episode {episode_index}, δ = {hold}: no advice "
                              "against the best learned advisor on the board")


def highway_render(holds: int = 6, seed: int = 0) -> None:
    """highway-env's picture of carp/RingTwoLane-v0 on backend highway (seed ``seed``)
    after the warm-up and ``holds`` holds of 50 steps of 0.1 s of constant advice at
    the OSL speed, offset-0 driver."""
    from PIL import Image

    sid = "carp/RingTwoLane-v0"
    OUT.mkdir(exist_ok=True)
    env = RingAdvisorVectorEnv(num_envs=1, scenario=sid, hold_steps=50, advice_levels=None,
                               backend="highway", render_mode="rgb_array",
                               driver_traits=DriverTraits(reaction_time_s=2.0, offset_mps=0.0))
    env.reset(seed=[seed])
    for _ in range(holds):
        env.advise(np.array([get_scenario(sid).osl_speed_mps]))
    Image.fromarray(env.render()[0]).save(OUT / "highway_render.png", optimize=True)
    env.close()


def main() -> None:
    import argparse

    parser = argparse.ArgumentParser(description="Regenerate the README's figures into "
                                                 "benchmarks/figures/ (all of them by default).")
    parser.add_argument("only", nargs="?", choices=["highway", "tasks", "roads"],
                        help="make only these figures (see the module docstring)")
    only = parser.parse_args().only
    if only == "highway":
        highway_render()
        print(f"wrote figures to {OUT}")
        return
    if only == "tasks":
        tasks()
        print(f"wrote figures to {OUT}")
        return
    if only == "roads":
        roads()
        highway_render()
        print(f"wrote figures to {OUT}")
        return
    OUT.mkdir(exist_ok=True)
    osl = get_scenario("carp/Ring-v0").osl_speed_mps
    speed_time_diagram(episode(np.nan), OUT / "speed_time_idm.png",
                       "carp/Ring-v0, no advice (idm): stop-and-go waves")
    speed_time_diagram(episode(osl), OUT / "speed_time_osl.png",
                       f"carp/Ring-v0, constant advice {osl} m/s (osl), offset-0 driver")
    curve = osl_sweep("carp/Ring-v0", 50, list(np.arange(4.0, 14.01, 0.25)), 10)
    best = max(curve, key=lambda c: c["system_mean_speed_mps"])
    plot_osl_curve(curve, best, OUT / "osl_sweep.png", "OSL sweep, carp/Ring-v0")
    roads()
    highway_render()
    print(f"wrote figures to {OUT}")


if __name__ == "__main__":
    main()
