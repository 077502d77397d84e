"""The layout of the advisor's and the driver's observations (SPEC section 3).

Every view builds its observations here, from the state the world reports at the advised
vehicles (arrays of any leading shape, usually ``(B, k)``: rings x advised vehicles):

* advisor, :func:`advisor_observation` - the PC state, ``ADVISOR_OBS_DIM = 3`` entries:
  ``(v_ego / v_max, v_leader / v_max, h_leader / h_max)``, speeds in m/s, ``h_leader``
  the bumper-to-bumper gap in m, each clipped to ``[0, 1]``;
* advisor with traits (TA-RP), :func:`with_traits` - the PC state plus
  ``TRAIT_OBS_DIM = 2`` entries ``(reaction_time / 6 s, (offset + 7.5 m/s) / 15 m/s)``,
  clipped to ``[0, 1]``;
* advisor with history (SPEC section 10; off in the paper's protocol),
  :func:`with_history` - the above followed by the ego's last ``hold_steps`` simulation
  steps, ``HISTORY_STEP_DIM = 4`` entries per step, oldest first:
  ``(v_ego / v_max, v_leader / v_max, h_leader / h_max, advice_in_force / v_max)``, each
  the state right after that step and the advice in force during it (0 where none was),
  clipped to ``[0, 1]``; steps before the horizon began (the first hold) are all 0;
* driver, :func:`driver_observation` - the PC state plus ``advice / v_max`` (0 without
  advice) and ``advice_active`` (0/1): ``DRIVER_OBS_DIM = 5`` entries, the layout that
  :class:`~carp_bench.behaviour.driver.SimulatedDriver` reads.

The advisor's layout is prefix-stable: the PC state is always entries 0-2, the traits
(when observed) 3-4, the history last. A policy that reads only the leading entries it
needs (every built-in does: ``obs[:, :3]``, ``obs[:, 3:5]``) therefore accepts the longer
observation unchanged; :func:`advisor_obs_dim` gives the length.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from carp_bench.behaviour.driver import DRIVER_OBS_DIM, DriverTraits
from carp_bench.scenarios import Scenario

__all__ = ["ADVISOR_OBS_DIM", "TRAIT_OBS_DIM", "HISTORY_STEP_DIM", "DRIVER_OBS_DIM",
           "advisor_observation", "trait_features", "with_traits", "history_step",
           "with_history", "advisor_obs_dim", "driver_observation"]

ADVISOR_OBS_DIM = 3
TRAIT_OBS_DIM = 2
HISTORY_STEP_DIM = 4


def advisor_obs_dim(observe_traits: bool = False, history_steps: int = 0) -> int:
    """Length of the advisor observation: ``3 (+2 traits) + 4 * history_steps``."""
    return ADVISOR_OBS_DIM + (TRAIT_OBS_DIM if observe_traits else 0) \
        + HISTORY_STEP_DIM * int(history_steps)


def advisor_observation(speeds_mps: np.ndarray, leader_speeds_mps: np.ndarray,
                        gaps_m: np.ndarray, scenario: Scenario) -> np.ndarray:
    """The PC state ``(..., 3)`` (float64) of vehicles with these speeds [m/s], leader
    speeds [m/s] and gaps to the leader [m], each of shape ``(...)``."""
    obs = np.empty(np.shape(speeds_mps) + (ADVISOR_OBS_DIM,))
    obs[..., 0] = speeds_mps
    obs[..., 1] = leader_speeds_mps
    obs[..., :2] *= 1.0 / scenario.v_max_mps
    obs[..., 2] = gaps_m * (1.0 / scenario.h_max_m)
    return obs.clip(0.0, 1.0, out=obs)  # np.clip's ufunc, without its wrappers


def trait_features(traits: Sequence[Sequence[DriverTraits]]) -> np.ndarray:
    """Normalised traits ``(B, k, 2)`` of ``traits[b][j]``, clipped to ``[0, 1]``."""
    features = np.array([[t.normalised() for t in ring] for ring in traits])
    return np.clip(features, 0.0, 1.0)


def with_traits(advisor_obs: np.ndarray, traits: Sequence[Sequence[DriverTraits]]) -> np.ndarray:
    """The TA-RP observation ``(B, k, 5)``: ``advisor_obs`` ``(B, k, 3)`` and
    :func:`trait_features`."""
    return np.concatenate([advisor_obs, trait_features(traits)], axis=-1)


def history_step(advisor_obs: np.ndarray, advice_mps: np.ndarray,
                 scenario: Scenario) -> np.ndarray:
    """One step of the history ``(..., 4)``: the PC state ``advisor_obs`` ``(..., 3)`` after
    the step and the advice in force during it ``(...)`` [m/s] as ``advice / v_max``,
    clipped to ``[0, 1]`` (NaN, no advice: 0)."""
    out = np.empty(np.shape(advice_mps) + (HISTORY_STEP_DIM,))
    out[..., :ADVISOR_OBS_DIM] = advisor_obs
    advice = np.where(np.isnan(advice_mps), 0.0, advice_mps) * (1.0 / scenario.v_max_mps)
    out[..., 3] = np.clip(advice, 0.0, 1.0)
    return out


def with_history(advisor_obs: np.ndarray, history: np.ndarray) -> np.ndarray:
    """``advisor_obs`` ``(B, k, d)`` followed by ``history`` ``(B, k, steps, 4)`` (oldest
    step first), flattened: ``(B, k, d + 4 * steps)``."""
    B, k = advisor_obs.shape[:2]
    return np.concatenate([advisor_obs, history.reshape(B, k, -1)], axis=-1)


def driver_observation(advisor_obs: np.ndarray, advice_mps: np.ndarray,
                       scenario: Scenario, dtype=np.float64) -> np.ndarray:
    """The driver's observation ``(..., 5)``: ``advisor_obs`` ``(..., 3)``, the advice in
    force ``(...)`` [m/s] (NaN: none yet) as ``advice / v_max`` clipped to ``[0, 1]``
    (0 without advice), and whether advice is in force (0/1). Computed in float64 and
    stored as ``dtype`` (float32: the same numbers as casting the float64 result)."""
    active = ~np.isnan(advice_mps)
    obs = np.empty(np.shape(advice_mps) + (DRIVER_OBS_DIM,), dtype=dtype)
    obs[..., :ADVISOR_OBS_DIM] = advisor_obs
    obs[..., 3] = (np.where(active, advice_mps, 0.0) / scenario.v_max_mps).clip(0, 1)
    obs[..., 4] = active
    return obs
