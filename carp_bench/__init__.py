"""carp-bench: a benchmark for cooperative advisory driving on a ring road.

``carp_bench.parallel_env(...)`` gives the PettingZoo env (advisor and driver agents);
``gymnasium.make("carp/Ring-v0")`` (after ``import carp_bench``, or as
``"carp_bench:carp/Ring-v0"``) gives the advisor as a single Gymnasium agent;
``carp_bench.load_builtin_policies()`` registers the built-in policies by name for
:func:`carp_bench.policies.make_policy`.
"""

from __future__ import annotations

def _version() -> str:
    """The installed distribution's version (pyproject.toml's ``version``, the one
    source); ``"0+unknown"`` when carp-bench runs from a checkout pip has not installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("carp-bench")
    except PackageNotFoundError:
        return "0+unknown"


__version__ = _version()

from carp_bench.scenarios import (Scenario, get_scenario, on_register, register_scenario,
                                  scenario_ids)
from carp_bench.behaviour.driver import DriverTraits, TraitDistribution
from carp_bench.envs.carp_ring_v0 import advisors_parallel_env, env, parallel_env, raw_env
from carp_bench.baselines import load_builtin_policies

__all__ = [
    "__version__",
    "Scenario",
    "get_scenario",
    "register_scenario",
    "scenario_ids",
    "DriverTraits",
    "TraitDistribution",
    "env",
    "raw_env",
    "parallel_env",
    "advisors_parallel_env",
    "register_gym_envs",
    "load_builtin_policies",
]


def _register_gym_env(scenario_id: str) -> None:
    import gymnasium

    if scenario_id not in gymnasium.registry:
        gymnasium.register(
            id=scenario_id,
            entry_point="carp_bench.envs.gym_env:RingAdvisorEnv",
            vector_entry_point="carp_bench.envs.gym_env:RingAdvisorVectorEnv",
            kwargs={"scenario": scenario_id},
        )


def register_gym_envs() -> None:
    """Register a Gymnasium id for every registered scenario (idempotent). Scenarios
    registered after ``import carp_bench`` get theirs as they are registered."""
    for scenario_id in scenario_ids():
        _register_gym_env(scenario_id)


register_gym_envs()
on_register(lambda scenario: _register_gym_env(scenario.id))
