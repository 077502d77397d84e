"""Behaviour models: IDM humans, the safety rule of advised vehicles, the simulated driver."""

from carp_bench.behaviour.driver import (
    OFFSETS_MPS,
    REACTION_TIMES_S,
    DriverTraits,
    SimulatedDriver,
    TraitDistribution,
)
from carp_bench.behaviour.idm import idm_acceleration, idm_next_speed
from carp_bench.behaviour.safety import safe_speed, advised_next_speed

__all__ = [
    "idm_acceleration",
    "idm_next_speed",
    "safe_speed",
    "advised_next_speed",
    "DriverTraits",
    "TraitDistribution",
    "SimulatedDriver",
    "REACTION_TIMES_S",
    "OFFSETS_MPS",
]
