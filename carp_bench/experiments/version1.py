"""Version 0 against version 1: can the score be bought by advising a high speed?

On version 0 an advised vehicle follows its leader at a headway of about
0.56 s where the IDM humans keep 1.5 s, so advising the maximum speed beats no advice
without damping any wave; on version 1 the advised vehicle carries its command out with
the humans' own car-following, and constant advice at or above the humans' desired speed
is no advice.

:func:`buy_the_score` measures both claims on one scenario, over fresh episodes of its
development protocol (stream ``"search"``), paired with ``idm`` on the same episodes:

* the paired CF difference of constant advice at each given speed against ``idm``
  (mean and a 95 % normal interval over episodes);
* the median time headway (bumper gap / speed, over the horizon's steps at speeds above
  :data:`HEADWAY_MIN_SPEED_MPS`) of the advised vehicle under that advice and of the
  humans.

``carp-bench reproduce version1`` prints it for ``carp/Ring-v0`` and ``carp/Ring-v1``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from carp_bench.scenarios import get_scenario
from carp_bench.validation import paired_episodes
from carp_bench.world.base import ring_gaps

__all__ = ["HEADWAY_MIN_SPEED_MPS", "time_headways", "buy_the_score", "format_buy_the_score"]

#: Steps at or below this speed have no meaningful time headway and are left out [m/s].
HEADWAY_MIN_SPEED_MPS = 1.0


def time_headways(trajectory: dict, scenario) -> tuple[np.ndarray, np.ndarray]:
    """``(advised, humans)``: the time headways [s] of one recorded episode
    (:meth:`~carp_bench.envs.core.RingCore.trajectory`, one lane) over its horizon, at
    speeds above :data:`HEADWAY_MIN_SPEED_MPS`."""
    sc = get_scenario(scenario)
    if sc.num_lanes != 1:
        raise ValueError(f"scenario={sc.id!r} has {sc.num_lanes} lanes; allowed: a one-lane "
                         "ring (the leader is the next vehicle)")
    w = trajectory["warmup_steps"]
    x = trajectory["positions_m"][w + 1:].astype(float)
    v = trajectory["speeds_mps"][w + 1:].astype(float)
    gap = ring_gaps(x, sc.ring_length_m, sc.vehicle_length_m)
    moving = v > HEADWAY_MIN_SPEED_MPS
    advised = np.zeros(x.shape[1], bool)
    advised[trajectory["advised_vehicles"]] = True
    head = np.where(moving, gap / np.where(moving, v, 1.0), np.nan)
    return head[:, advised][moving[:, advised]], head[:, ~advised][moving[:, ~advised]]


def buy_the_score(scenario: str, speeds: Sequence[float] = (35.0,), hold_steps: int = 50,
                  episodes: int = 60, backend: str | None = None) -> dict:
    """Constant advice at each of ``speeds`` against ``idm`` on ``episodes`` development
    episodes of ``scenario`` (see the module docstring). Returns ``{"scenario", "episodes",
    "idm": {"cf", "headway_s"}, "humans_headway_s", "advice": {speed: {"cf", "diff",
    "ci", "headway_s"}}}``."""
    import carp_bench
    from carp_bench.development import development_episodes
    from carp_bench.policies import make_policy
    from carp_bench.runner import EpisodeSpec, run_episodes
    from carp_bench.world import DEFAULT_BACKEND

    carp_bench.load_builtin_policies()
    sc = get_scenario(scenario)
    paired_episodes(episodes, ": a paired difference needs two episodes or more for its "
                              "interval")
    seeds, traits = development_episodes(sc, episodes, "search")
    specs = [EpisodeSpec(index=i, seed=s, traits=t) for i, (s, t) in enumerate(zip(seeds, traits))]

    def run(policy):
        trajectories: list = []
        records = run_episodes(policy, sc, hold_steps, specs, backend=backend or DEFAULT_BACKEND,
                               trajectories=trajectories)
        cf = np.array([r["cf"] if r["status"] == "ok" else np.nan for r in records])
        heads = [time_headways(tr, sc) for tr in trajectories if tr is not None]
        return cf, np.concatenate([h[0] for h in heads]), np.concatenate([h[1] for h in heads])

    base_cf, base_head, humans = run(make_policy("idm", scenario=sc, hold_steps=hold_steps))
    out = {"scenario": sc.id, "episodes": episodes, "hold_steps": hold_steps,
           "idm": {"cf": float(np.mean(base_cf)), "headway_s": float(np.median(base_head))},
           "humans_headway_s": float(np.median(humans)), "advice": {}}
    for speed in speeds:
        cf, head, _ = run(make_policy("osl", scenario=sc, hold_steps=hold_steps,
                                      speed_mps=float(speed)))
        diff = cf - base_cf
        half = 1.96 * float(np.std(diff, ddof=1)) / np.sqrt(len(diff))
        out["advice"][float(speed)] = {"cf": float(np.mean(cf)), "diff": float(np.mean(diff)),
                                       "ci": (float(np.mean(diff)) - half, float(np.mean(diff)) + half),
                                       "headway_s": float(np.median(head))}
    return out


def format_buy_the_score(results: Sequence[dict]) -> str:
    """A text table of :func:`buy_the_score` results, one row per scenario and speed."""
    from carp_bench.tables import format_table

    columns = [("scenario", "scenario"), ("advice", "advice"), ("cf", "CF"),
               ("diff", "ΔCF vs idm"), ("ci", "95 % CI"), ("head", "advised headway [s]"),
               ("humans", "humans' headway [s]")]
    rows = []
    for r in results:
        humans = f"{r['humans_headway_s']:.2f}"
        rows.append({"scenario": r["scenario"], "advice": "idm (none)",
                     "cf": f"{r['idm']['cf']:.3f}", "head": f"{r['idm']['headway_s']:.2f}",
                     "humans": humans})
        for speed, a in r["advice"].items():
            rows.append({"scenario": r["scenario"], "advice": f"constant {speed:g} m/s",
                         "cf": f"{a['cf']:.3f}", "diff": f"{a['diff']:+.3f}",
                         "ci": f"[{a['ci'][0]:+.3f}, {a['ci'][1]:+.3f}]",
                         "head": f"{a['headway_s']:.2f}", "humans": humans})
    return format_table(rows, columns)
