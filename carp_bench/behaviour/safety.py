"""How an advised vehicle carries out its driver's command; a command never causes a
collision.

A scenario's :attr:`~carp_bench.scenarios.Scenario.advised_following` picks the rule.

Version 1, ``"idm"``: the advised vehicle is an IDM vehicle with the
humans' parameters and acceleration noise whose desired speed is the command (floored at
:data:`MIN_DESIRED_SPEED_MPS`, since IDM divides by it), so it keeps a human's headway
whatever it is told: ``v' = max(v + (a_IDM(v0 = command) + noise) dt, v - b dt, 0)``
(it brakes at most at ``b`` = ``ego_max_decel_mps2`` = 4.5 m/s^2, SUMO's passenger-car
limit, where IDM's free-road term would brake harder after a sudden drop of the command),
then never above the hard bound below. A command at or above the humans' desired speed
gives a human's car-following (the free-road term differs by ``(v / v0)^4``, about 1e-2 of
``a`` at the ring's speeds).

Version 0, ``"track"`` (the paper-fidelity rule). The vehicle moves toward the commanded speed within its acceleration and deceleration
limits, and never faster than the safe speed behind its leader:

* the Krauss safe speed (Krauss 1998; SUMO's default car-following model),
  ``v_safe = -b tau + sqrt((b tau)^2 + v_lead^2 + 2 b (gap - margin))``, from which it can
  still stop ``margin`` behind a leader that brakes at ``b`` (``b`` = 4.5 m/s^2, ``tau`` =
  0.5 s, ``margin`` = 1 m on ``carp/Ring-v0``; with SUMO's tau = 1 s and its 2.5 m minGap
  the rule would also hold back IDM humans in stop-and-go, which are never constrained
  with these values, so a driver who drives as a human moves exactly as one); and
* a hard bound ``(gap - 0.1 m) / dt`` that holds even if the leader stopped at once, so the
  gap can never close (the rule is collision-free by construction, whatever the leader does).

Safety overrides the deceleration limit (an emergency stop), as in SUMO.
"""

from __future__ import annotations

import numpy as np

from carp_bench.behaviour.idm import idm_acceleration
from carp_bench.scenarios import Scenario

__all__ = ["safe_speed", "advised_next_speed", "hard_bound", "HARD_MIN_GAP_M",
           "MIN_DESIRED_SPEED_MPS"]

#: Bumper gap the hard bound keeps even if the leader stopped instantly [m].
HARD_MIN_GAP_M = 0.1
#: Version 1: a command below this is this IDM desired speed [m/s] (a vehicle told to stop
#: creeps at under 0.1 m/s).
MIN_DESIRED_SPEED_MPS = 0.1


def hard_bound(gap_m, scenario: Scenario) -> np.ndarray:
    """``(gap - 0.1 m) / dt`` [m/s]: the speed that cannot close the gap in one step."""
    return (np.asarray(gap_m) - HARD_MIN_GAP_M) / scenario.step_s


def safe_speed(leader_speed_mps, gap_m, scenario: Scenario) -> np.ndarray:
    """The highest end-of-step speed the safety rule allows [m/s]."""
    b, tau = scenario.ego_max_decel_mps2, scenario.ego_safety_tau_s
    room = np.maximum(0.0, gap_m - scenario.ego_safety_margin_m)
    krauss = -b * tau + np.sqrt((b * tau) ** 2 + np.square(leader_speed_mps) + 2.0 * b * room)
    return np.maximum(0.0, np.minimum(krauss, hard_bound(gap_m, scenario)))


def advised_next_speed(command_mps, speed_mps, leader_speed_mps, gap_m,
                       scenario: Scenario, accel_noise_mps2=0.0) -> np.ndarray:
    """End-of-step speed of an advised vehicle given the driver's command [m/s], by the
    scenario's rule; ``accel_noise_mps2``: the vehicle's acceleration noise this step
    (the humans' draw at its place; version 1 only, version 0 has none)."""
    dt = scenario.step_s
    lo = np.maximum(0.0, speed_mps - scenario.ego_max_decel_mps2 * dt)
    if scenario.advised_following == "idm":
        v0 = np.maximum(np.asarray(command_mps, dtype=float), MIN_DESIRED_SPEED_MPS)
        accel = idm_acceleration(speed_mps, leader_speed_mps, gap_m, scenario.idm,
                                 desired_speed_mps=v0) + accel_noise_mps2
        moved = np.maximum(speed_mps + accel * dt, lo)
        return np.maximum(0.0, np.minimum(moved, hard_bound(gap_m, scenario)))
    hi = speed_mps + scenario.ego_max_accel_mps2 * dt
    tracked = np.asarray(command_mps, dtype=float).clip(lo, hi)
    return np.minimum(tracked, safe_speed(leader_speed_mps, gap_m, scenario))
