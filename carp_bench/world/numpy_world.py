"""The embedded backend: the batch of rings as numpy arrays (one lane, or several)."""

from __future__ import annotations

import numpy as np

from carp_bench.scenarios import Scenario
from carp_bench.world.base import RingSimulation
from carp_bench.behaviour.lanes import (_mobil_lane_changes, _take_the_ramp,
                                    decision_period_steps, ramp_users)

__all__ = ["NumpyRingWorld"]


class NumpyRingWorld(RingSimulation):
    """Positions and speeds as ``(B, N)`` float64 arrays, updated in place.

    On several lanes the humans change lanes by MOBIL (:mod:`carp_bench.behaviour.lanes`):
    after each step's move, every human whose turn it is (once per
    ``lane_change.decision_interval_s``, staggered by vehicle index and counted from the
    ring's reset, so an episode never depends on the rest of its batch) may move to a
    neighbour lane at once; vehicles marked ``lane_keeping`` at reset never do. Ramp users
    (``scenario.ramp_share``) move into a merge lane where it begins.
    :attr:`lane_changes` counts each ring's changes since its reset.
    """

    name = "numpy"
    max_batch_size = None  # any number of rings in one set of arrays
    max_lanes = None
    supports_merge_lane = True
    supports_gui = False
    measures_emissions = False

    def __init__(self, scenario: Scenario, batch_size: int = 1) -> None:
        super().__init__(scenario, batch_size)
        shape = (self.batch_size, self.num_vehicles)
        self._x = np.zeros(shape)
        self._v = np.zeros(shape)
        if self.multilane:
            self._lane = np.zeros(shape, dtype=np.intp)
            self._keep = np.zeros(shape, dtype=bool)
            self._ramp = np.zeros(shape, dtype=bool)
            self._steps = np.zeros(self.batch_size, dtype=np.int64)
            self._period = decision_period_steps(scenario)
            self._turn = np.arange(self.num_vehicles) % self._period
            # whose turn it is at each step of the period: [s % period, i] for vehicle i
            # at step s, as (s + _turn[i]) % period == 0; and who may change lanes at all
            self._turns = (np.arange(self._period)[:, None] + self._turn) % self._period == 0
            self._free = np.ones(shape, dtype=bool)  # ~_keep
            self._all = np.ones(self.batch_size, dtype=bool)  # active: every ring
            #: Lane changes of each ring since its reset.
            self.lane_changes = np.zeros(self.batch_size, dtype=np.int64)

    def reset(self, rings, positions_m, speeds_mps, lanes=None, lane_keeping=None) -> None:
        rings = np.asarray(rings, dtype=np.intp)
        self._x[rings] = np.mod(positions_m, self.scenario.ring_length_m)
        self._v[rings] = speeds_mps
        if self.multilane:
            self._lane[rings] = 0 if lanes is None else lanes
            self._keep[rings] = False if lane_keeping is None else lane_keeping
            self._free[rings] = ~self._keep[rings]
            self._ramp[rings] = ramp_users(self.scenario, self._keep[rings])
            self._steps[rings] = 0
            self.lane_changes[rings] = 0
        self._state_changed()

    def step(self, next_speeds_mps, active=None) -> None:
        dt, length = self.scenario.step_s, self.scenario.ring_length_m
        before = self._x.copy() if self._ramp_on else None
        if active is None:
            self._v[...] = next_speeds_mps
            self._x += self._v * dt
            np.mod(self._x, length, out=self._x)
        else:
            self._v[active] = next_speeds_mps[active]
            self._x[active] = np.mod(self._x[active] + self._v[active] * dt, length)
        self._state_changed()
        if self.multilane:
            self._change_lanes(self._all if active is None
                               else np.asarray(active, dtype=bool), before)

    def kernel_arrays(self) -> dict[str, np.ndarray]:
        """The live state by name, for the compiled execution
        (:class:`~carp_bench.envs.kernel.WorldArrays`), which updates it in place and
        then calls :meth:`state_changed`: ``x``, ``v`` ``(B, N)`` float64; ``lane``,
        ``keep`` (lane keeping), ``ramp`` (ramp users) ``(B, N)``; ``lane_steps`` (steps
        since reset, which set whose turn it is to decide a lane change) and
        ``lane_changes`` ``(B,)``. On one lane the lane arrays are zeros nobody reads."""
        if not self.multilane:
            shape = (self.batch_size, self.num_vehicles)
            if self._one_lane is None:
                self._one_lane = {"lane": np.zeros(shape, dtype=np.intp),
                                  "keep": np.zeros(shape, dtype=bool),
                                  "ramp": np.zeros(shape, dtype=bool),
                                  "lane_steps": np.zeros(self.batch_size, dtype=np.int64),
                                  "lane_changes": np.zeros(self.batch_size, dtype=np.int64)}
            return {"x": self._x, "v": self._v, **self._one_lane}
        return {"x": self._x, "v": self._v, "lane": self._lane, "keep": self._keep,
                "ramp": self._ramp, "lane_steps": self._steps,
                "lane_changes": self.lane_changes}

    _one_lane: dict | None = None

    @property
    def _ramp_on(self) -> bool:
        return self.multilane and self.scenario.ramp_share > 0

    def _change_lanes(self, active: np.ndarray, before: np.ndarray | None) -> None:
        """The lane changes after the move of the rings ``active`` ``(B,)`` (their
        positions ``before`` it ``(B, N)`` [m], ``None`` without ramp users). MOBIL takes
        the leaders of the moved state from the cache, and the leaders of the lanes after
        each change (computed to check it) go into the cache for what comes next."""
        every = active is self._all  # (every ring moved: no masks)
        if before is not None:
            users = self._ramp if every else self._ramp & active[:, None]
            self._set_lanes(*_take_the_ramp(before, self._x, self._lane, users,
                                            self.scenario))
        if every:
            self._steps += 1
            deciders = self._turns[self._steps % self._period] & self._free
        else:
            self._steps[active] += 1
            deciders = (self._turns[self._steps % self._period] & active[:, None]
                        & self._free)
        if not deciders.any():
            return
        self._set_lanes(*_mobil_lane_changes(self._x, self._v, self._lane, deciders,
                                             self.scenario, self._in_lane(),
                                             self._lane_leaders()))

    def _set_lanes(self, new: np.ndarray, leaders) -> None:
        """Take the lanes ``new`` ``(B, N)``, counting each ring's changes; ``leaders``:
        their ``(in_lane, gaps)`` (:func:`~carp_bench.behaviour.lanes.lane_leaders`,
        :func:`~carp_bench.behaviour.lanes.lane_gaps`) at the current positions, or None.
        ``new`` may be ``self._lane`` itself (nothing changed)."""
        if new is self._lane:
            return
        changes = (new != self._lane).sum(axis=1)
        if changes.any():
            self.lane_changes += changes
            self._lane[...] = new
            self._state_changed()
            if leaders is not None:
                self._derived = {"in_lane": leaders[0], "lane_leaders": leaders[1]}
