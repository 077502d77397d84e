"""``reaction-offset``: a no-trait rule that reads the history observation (SPEC section 10).

It scores only on a protocol that allows the history (``carp/Ring-v0/history-leaderboard``):
it declares :attr:`~carp_bench.policies.Advisor.observe_history`, so the harness appends
the ego's last hold of per-step states to each observation
(:mod:`carp_bench.envs.observations`).
"""

from __future__ import annotations

import numpy as np

from carp_bench.envs.observations import ADVISOR_OBS_DIM, HISTORY_STEP_DIM
from carp_bench.policies import Advisor
from carp_bench.scenarios import Scenario, get_scenario

__all__ = ["ReactionOffset"]


class ReactionOffset(Advisor):
    """Estimate the driver's reaction time and offset from the last hold's per-step speed
    response to the advice, and advise ``clip(v* - m_hat, 0, A_max)``.

    The simulated driver commands ``advice(t - sigma) + m + noise`` (SPEC section 4), and
    an ego with room ahead drives at its command. So at every step of the last hold where
    the ego drove freely (gap to the leader above ``free_gap_m`` and the leader not slower
    than the ego less ``tolerance_mps``), ``v_ego - advice(t - L)`` is a sample of ``m``
    when ``L`` is the driver's delay. For each candidate delay ``L`` (the reaction times
    2..6 s and one step of observation lag) the rule keeps the running count, sum and sum
    of squares of these samples over the episode; ``sigma_hat`` is the candidate whose
    samples vary least and ``m_hat`` their mean. The advice at ``t - L`` comes from the
    rule's own log of what it advised (NaN before its first advice: those samples are left
    out). Until ``min_samples`` free samples exist ``m_hat = 0``, so it starts at ``v*``,
    the scenario's OSL speed. No true traits are used.

    Constants (``free_gap_m = 12``, ``tolerance_mps = 0.5``, ``min_samples = 50``) were
    chosen from a grid (free_gap_m 8/12/16, tolerance_mps 0.5/2, min_samples 1/5/20/50)
    on 70 episodes of seed root 7 (``protocol.stratified_episodes(7, 70)``: the board's
    trait design, other seeds) at δ = 50, 70, 100, disjoint from the board's seed root
    20260 and from Table 1's run seed 0. There the rule scored mean CF 6.31 (adaptive-offset
    6.30, oracle-offset 6.61): its offset estimates settle within about 0.3 m/s of the
    true offset in ten holds, but with advice that barely changes the reaction time is not
    identifiable, and its estimate is often wrong (it does not change the advice).
    """

    name = "reaction-offset"
    observe_history = True
    #: the candidate reaction times [s] (SPEC section 4)
    REACTION_TIMES_S = (2.0, 3.0, 4.0, 5.0, 6.0)

    def __init__(self, scenario: Scenario, hold_steps: int, osl_speed_mps: float,
                 free_gap_m: float = 12.0, tolerance_mps: float = 0.5,
                 min_samples: int = 50) -> None:
        self.scenario = sc = get_scenario(scenario)
        self.hold_steps = int(hold_steps)
        self.osl_speed_mps = float(osl_speed_mps)
        self.free_gap_m, self.tolerance_mps = float(free_gap_m), float(tolerance_mps)
        self.min_samples = int(min_samples)
        # the driver acts on what it saw the step before: one step more than sigma / dt
        self.delays = np.array([int(round(r / sc.step_s)) + 1 for r in self.REACTION_TIMES_S])
        self.num_holds = -(-sc.horizon_steps // self.hold_steps)
        self.reset(0)

    def reset(self, num_envs: int) -> None:
        self._hold = 0
        self._log = np.full((num_envs, self.num_holds + 1), np.nan)  # advice given per hold
        self._sums = np.zeros((3, num_envs, len(self.delays)))  # count, sum, sum of squares
        self.offset_estimate_mps = np.zeros(num_envs)
        self.reaction_estimate_s = np.full(num_envs, np.nan)

    def _learn(self, history: np.ndarray) -> None:
        """Add the free steps of the hold just run (``history`` ``(B, steps, 4)``)."""
        sc, d = self.scenario, self.hold_steps
        v = history[:, :, 0] * sc.v_max_mps
        lead = history[:, :, 1] * sc.v_max_mps
        gap = history[:, :, 2] * sc.h_max_m
        free = (gap > self.free_gap_m) & (lead > v - self.tolerance_mps)  # (B, steps)
        step = (self._hold - 1) * d + np.arange(d)  # horizon step of each entry
        seen = step[None, :] - self.delays[:, None]  # (delays, steps): the step acted on
        holds = np.where(seen >= 0, seen // d, self.num_holds)  # num_holds: the NaN column
        advice = self._log[:, holds]  # (B, delays, steps)
        sample = v[:, None, :] - advice
        use = free[:, None, :] & np.isfinite(sample)
        sample = np.where(use, sample, 0.0)
        self._sums[0] += use.sum(axis=2)
        self._sums[1] += sample.sum(axis=2)
        self._sums[2] += (sample ** 2).sum(axis=2)

    def _estimate(self) -> None:
        n, s1, s2 = self._sums
        safe = np.maximum(n, 1)
        mean = s1 / safe
        var = np.where(n >= self.min_samples, s2 / safe - mean ** 2, np.inf)
        best = np.argmin(var, axis=1)
        rows = np.arange(len(best))
        ok = np.isfinite(var[rows, best])
        self.offset_estimate_mps = np.where(ok, mean[rows, best], 0.0)
        self.reaction_estimate_s = np.where(
            ok, np.asarray(self.REACTION_TIMES_S)[best], np.nan)

    def advise(self, observations):
        obs = np.asarray(observations, dtype=float)
        B = len(obs)
        if self._log.shape[0] != B:
            self.reset(B)
        start = obs.shape[1] - HISTORY_STEP_DIM * self.hold_steps
        if start < ADVISOR_OBS_DIM:
            raise ValueError(f"observations have {obs.shape[1]} entries; reaction-offset needs "
                             f"the history ({ADVISOR_OBS_DIM} + {HISTORY_STEP_DIM} x "
                             f"{self.hold_steps}): observe_history=True")
        if self._hold > 0:
            self._learn(obs[:, start:].reshape(B, self.hold_steps, HISTORY_STEP_DIM))
            self._estimate()
        advice = np.clip(self.osl_speed_mps - self.offset_estimate_mps, 0.0,
                         self.scenario.max_advice_mps)
        self._log[:, min(self._hold, self.num_holds - 1)] = advice
        self._hold += 1
        return advice

    def describe(self):
        return {"name": self.name, "osl_speed_mps": self.osl_speed_mps,
                "free_gap_m": self.free_gap_m, "tolerance_mps": self.tolerance_mps,
                "min_samples": self.min_samples}
