"""Simulation backends behind one interface (:class:`RingSimulation`).

A backend is one module with a :class:`RingSimulation` subclass, which declares its
capabilities as class attributes (``max_batch_size``, ``supports_gui``,
``measures_emissions``; see :mod:`carp_bench.world.base`), plus one registry line::

    register_backend("mine", "my_package.my_world:MyRingWorld")

after which ``backend="mine"`` works in every env, ``evaluate`` and the leaderboard.
:func:`backend_class` gives the class (and so the capabilities) without building a world.
"""

from __future__ import annotations

import importlib
import re

from carp_bench.scenarios import Scenario
from carp_bench.world.base import RingSimulation, SimulationError, ring_gaps
from carp_bench.world.numpy_world import NumpyRingWorld

__all__ = ["RingSimulation", "NumpyRingWorld", "make_world", "BACKENDS", "DEFAULT_BACKEND", "ring_gaps",
           "SimulationError", "register_backend", "backend_class", "backend_names",
           "scenario_backends", "gui_backends"]

#: Backend name -> "module:Class"; imported lazily so optional backends cost nothing.
BACKENDS: dict[str, str] = {
    "numpy": "carp_bench.world.numpy_world:NumpyRingWorld",
    "sumo": "carp_bench.world.sumo_world:SumoRingWorld",
    "traci": "carp_bench.world.sumo_world:TraciRingWorld",
    "numba": "carp_bench.world.numba_world:NumbaRingWorld",
    "highway": "carp_bench.world.highway_world:HighwayRingWorld",
}


#: The backend every env, command and experiment uses unless told otherwise: the compiled
#: execution of the model (numba), on every road; ``"numpy"`` is the reference execution,
#: the same trajectories to the bit (``tests/test_conformance.py``).
DEFAULT_BACKEND = "numba"


def register_backend(name: str, target: str, *, overwrite: bool = False) -> None:
    """Make ``backend=name`` build the class at ``target`` (``"package.module:Class"``,
    imported on first use). ``ValueError`` for a malformed target or a name taken already
    (unless ``overwrite``)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"name={name!r} is invalid; allowed: a non-empty string")
    if not isinstance(target, str) or not re.fullmatch(r"[\w.]+:\w+", target):
        raise ValueError(f"target={target!r} is invalid; allowed: 'package.module:Class'")
    if name in BACKENDS and not overwrite:
        raise ValueError(f"backend {name!r} is already registered (as {BACKENDS[name]!r})")
    BACKENDS[name] = target


def backend_names() -> list[str]:
    """Names of the registered backends, sorted."""
    return sorted(BACKENDS)


def backend_class(backend: str) -> type[RingSimulation]:
    """The :class:`RingSimulation` subclass registered as ``backend``; read its
    capabilities from it (e.g. ``backend_class("sumo").max_batch_size == 1``).

    Imports the backend's module, not the simulator: SUMO need not be installed to ask
    what the ``sumo`` backend can do.
    """
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is unknown; allowed: {backend_names()}")
    module_name, class_name = BACKENDS[backend].split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    if not (isinstance(cls, type) and issubclass(cls, RingSimulation)):
        raise TypeError(f"backend {backend!r} is {BACKENDS[backend]!r}, which is not a "
                        "RingSimulation subclass")
    return cls


def make_world(backend: str, scenario: Scenario, batch_size: int = 1,
               **options) -> RingSimulation:
    """Instantiate the backend called ``backend`` for ``scenario`` (``options``, e.g.
    ``gui=True`` for a backend that ``supports_gui``, go to its constructor)."""
    cls = backend_class(backend)
    if not cls.simulates(scenario):
        raise ValueError(f"backend={backend!r} is invalid for scenario {scenario.id!r} "
                         f"(num_lanes={scenario.num_lanes}, merge lane "
                         f"{scenario.merge_lane_m}); allowed: {scenario_backends(scenario)}")
    if options.get("gui") and not cls.supports_gui:
        raise ValueError(f"gui=True needs a backend that supports a GUI; allowed: "
                         f"{gui_backends()}, got backend={backend!r}")
    return cls(scenario, batch_size, **options)


def scenario_backends(scenario: Scenario | str) -> list[str]:
    """Names of the registered backends (importable here) that can simulate
    ``scenario``'s road: its lanes and any merge lane."""
    from carp_bench.scenarios import get_scenario

    sc = get_scenario(scenario)
    return [name for name, cls in _importable_classes() if cls.simulates(sc)]


def _importable_classes():
    for name in backend_names():
        try:
            yield name, backend_class(name)
        except ImportError:  # an optional backend whose module cannot be imported here
            continue


def gui_backends() -> list[str]:
    """Names of the registered backends whose worlds can show a GUI."""
    return [name for name, cls in _importable_classes() if cls.supports_gui]
