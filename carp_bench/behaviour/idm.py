"""The Intelligent Driver Model (Treiber, Hennecke & Helbing, Phys. Rev. E 62, 2000).

    a = a_max * (1 - (v / v0)^delta - (s* / s)^2),
    s* = s0 + max(0, v T + v (v - v_lead) / (2 sqrt(a_max b)))

All functions are elementwise over arrays of any (broadcastable) shape.
"""

from __future__ import annotations

import math

import numpy as np

from carp_bench.scenarios import IDMParams

__all__ = ["idm_acceleration", "idm_next_speed"]

#: Gaps below this are treated as this, so the interaction term stays finite [m].
_MIN_GAP_FOR_IDM_M = 1e-3


def idm_acceleration(speed_mps, leader_speed_mps, gap_m, params: IDMParams,
                     desired_speed_mps=None) -> np.ndarray:
    """IDM acceleration [m/s^2] of a follower with speed ``speed_mps`` behind a leader;
    ``desired_speed_mps`` (an array or a number > 0) replaces ``params``' desired speed
    (version 1's advised vehicle: its driver's command)."""
    v = np.asarray(speed_mps, dtype=float)
    dv = v - leader_speed_mps
    desired_gap = params.min_gap_m + np.maximum(
        0.0,
        v * params.time_headway_s
        # math.sqrt of a float: the same correctly rounded root as np.sqrt, cheaper
        + v * dv / (2.0 * math.sqrt(params.max_accel_mps2 * params.comfort_decel_mps2)),
    )
    gap = np.maximum(gap_m, _MIN_GAP_FOR_IDM_M)
    ratio = v / (params.desired_speed_mps if desired_speed_mps is None else desired_speed_mps)
    if params.exponent == 4.0:  # the usual exponent: two multiplications, not a power
        ratio = ratio * ratio
        free = ratio * ratio
    else:
        free = ratio ** params.exponent
    interaction = desired_gap / gap
    return params.max_accel_mps2 * (1.0 - free - interaction * interaction)


def idm_next_speed(speed_mps, leader_speed_mps, gap_m, params: IDMParams, step_s: float,
                   accel_noise_mps2=0.0) -> np.ndarray:
    """End-of-step speed of a human: ``max(0, v + (a_IDM + noise) dt)`` [m/s]."""
    accel = idm_acceleration(speed_mps, leader_speed_mps, gap_m, params) + accel_noise_mps2
    return np.maximum(0.0, speed_mps + accel * step_s)
