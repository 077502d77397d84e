"""A toy simulation backend for ``tests/test_extending.py`` (no tests here).

Adding a backend is this one module plus one line,
``register_backend("toy", "toy_backend:ToyRingWorld")``. The toy integrates the same
kinematics as the numpy backend, but one ring at a time and in its own arrays, declares
``max_batch_size = 1`` and a made-up emission model, and records how it is driven, so the
tests can see that code above the world honours its capabilities.
"""

from __future__ import annotations

import numpy as np

from carp_bench.world import RingSimulation

#: Made-up emission factors [mg per m driven].
FUEL_MG_PER_M = 50.0
CO2_MG_PER_M = 150.0


class ToyRingWorld(RingSimulation):
    """One ring per world; ``x' = mod(x + v' dt, L)`` ring by ring; fuel and CO2
    proportional to the distance each vehicle drives."""

    name = "toy"
    max_batch_size = 1
    supports_gui = False
    measures_emissions = True
    #: ``len(rings)`` of every ``reset`` of every toy world, in call order.
    resets: list[int] = []

    def __init__(self, scenario, batch_size: int = 1) -> None:
        super().__init__(scenario, batch_size)
        shape = (self.batch_size, self.num_vehicles)
        self._x = np.zeros(shape)
        self._v = np.zeros(shape)
        self._moved = np.zeros(shape)  # metres driven in the last step

    def reset(self, rings, positions_m, speeds_mps) -> None:
        rings = np.asarray(rings, dtype=np.intp)
        type(self).resets.append(len(rings))
        for r, b in enumerate(rings):
            self._x[b] = np.mod(positions_m[r], self.scenario.ring_length_m)
            self._v[b] = speeds_mps[r]
        self._state_changed()

    def step(self, next_speeds_mps, active=None) -> None:
        dt, length = self.scenario.step_s, self.scenario.ring_length_m
        for b in range(self.batch_size):
            if active is not None and not active[b]:
                self._moved[b] = 0.0
                continue
            self._v[b] = next_speeds_mps[b]
            self._moved[b] = self._v[b] * dt
            self._x[b] = np.mod(self._x[b] + self._moved[b], length)
        self._state_changed()

    def extra_metrics(self) -> dict[str, np.ndarray]:
        return {"fuel_mg": FUEL_MG_PER_M * self._moved, "co2_mg": CO2_MG_PER_M * self._moved}


class QuietToyRingWorld(ToyRingWorld):
    """The toy, declaring that it does not measure emissions (its extras are then plain
    extras: summed, but no fuel per km is derived)."""

    name = "toy-quiet"
    measures_emissions = False


class GuiToyRingWorld(ToyRingWorld):
    """The toy with a (pretend) GUI: takes ``gui=True`` and remembers it."""

    name = "toy-gui"
    supports_gui = True

    def __init__(self, scenario, batch_size: int = 1, *, gui: bool = False) -> None:
        super().__init__(scenario, batch_size)
        self.gui = bool(gui)


class WideToyRingWorld(ToyRingWorld):
    """The toy without a batch limit: any number of rings per world."""

    name = "toy-wide"
    max_batch_size = None
