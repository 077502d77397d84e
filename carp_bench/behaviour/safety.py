"""The safety rule of an advised vehicle: a command never causes a collision.

The vehicle moves toward the commanded speed within its acceleration and deceleration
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

from carp_bench.scenarios import Scenario

__all__ = ["safe_speed", "advised_next_speed", "HARD_MIN_GAP_M"]

#: Bumper gap the hard bound keeps even if the leader stopped instantly [m].
HARD_MIN_GAP_M = 0.1


def safe_speed(leader_speed_mps, gap_m, scenario: Scenario) -> np.ndarray:
    """The highest end-of-step speed the safety rule allows [m/s]."""
    b, tau = scenario.ego_max_decel_mps2, scenario.ego_safety_tau_s
    room = np.maximum(0.0, gap_m - scenario.ego_safety_margin_m)
    krauss = -b * tau + np.sqrt((b * tau) ** 2 + np.square(leader_speed_mps) + 2.0 * b * room)
    hard = (np.asarray(gap_m) - HARD_MIN_GAP_M) / scenario.step_s
    return np.maximum(0.0, np.minimum(krauss, hard))


def advised_next_speed(command_mps, speed_mps, leader_speed_mps, gap_m,
                       scenario: Scenario) -> np.ndarray:
    """End-of-step speed of an advised vehicle given the driver's command [m/s]."""
    dt = scenario.step_s
    lo = np.maximum(0.0, speed_mps - scenario.ego_max_decel_mps2 * dt)
    hi = speed_mps + scenario.ego_max_accel_mps2 * dt
    tracked = np.asarray(command_mps, dtype=float).clip(lo, hi)
    return np.minimum(tracked, safe_speed(leader_speed_mps, gap_m, scenario))
