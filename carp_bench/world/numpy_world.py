"""The embedded backend: the batch of rings as numpy arrays."""

from __future__ import annotations

import numpy as np

from carp_bench.scenarios import Scenario
from carp_bench.world.base import RingSimulation

__all__ = ["NumpyRingWorld"]


class NumpyRingWorld(RingSimulation):
    """Positions and speeds as ``(B, N)`` float64 arrays, updated in place."""

    name = "numpy"
    max_batch_size = None  # any number of rings in one set of arrays
    supports_gui = False
    measures_emissions = False

    def __init__(self, scenario: Scenario, batch_size: int = 1) -> None:
        super().__init__(scenario, batch_size)
        shape = (self.batch_size, self.num_vehicles)
        self._x = np.zeros(shape)
        self._v = np.zeros(shape)

    def reset(self, rings, positions_m, speeds_mps) -> None:
        rings = np.asarray(rings, dtype=np.intp)
        self._x[rings] = np.mod(positions_m, self.scenario.ring_length_m)
        self._v[rings] = speeds_mps
        self._state_changed()

    def step(self, next_speeds_mps, active=None) -> None:
        dt, length = self.scenario.step_s, self.scenario.ring_length_m
        if active is None:
            self._v[...] = next_speeds_mps
            self._x += self._v * dt
            np.mod(self._x, length, out=self._x)
        else:
            self._v[active] = next_speeds_mps[active]
            self._x[active] = np.mod(self._x[active] + self._v[active] * dt, length)
        self._state_changed()

