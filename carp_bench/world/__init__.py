"""Simulation backends behind one interface (:class:`RingSimulation`)."""

from __future__ import annotations

from carp_bench.scenarios import Scenario
from carp_bench.world.base import RingSimulation, SimulationError, ring_gaps
from carp_bench.world.numpy_world import NumpyRingWorld

__all__ = ["RingSimulation", "NumpyRingWorld", "make_world", "BACKENDS", "ring_gaps",
           "SimulationError"]

#: Backend name -> "module:Class"; imported lazily so optional backends cost nothing.
BACKENDS: dict[str, str] = {
    "numpy": "carp_bench.world.numpy_world:NumpyRingWorld",
    "sumo": "carp_bench.world.sumo_world:SumoRingWorld",
    "traci": "carp_bench.world.sumo_world:TraciRingWorld",
}


def make_world(backend: str, scenario: Scenario, batch_size: int = 1,
               **options) -> RingSimulation:
    """Instantiate the backend called ``backend`` for ``scenario`` (``options``, e.g.
    ``gui=True`` for SUMO, go to its constructor)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is unknown; allowed: {sorted(BACKENDS)}")
    import importlib

    module_name, class_name = BACKENDS[backend].split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls(scenario, batch_size, **options)
