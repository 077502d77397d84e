"""PettingZoo module shape for the ring: ``env``, ``raw_env``, ``parallel_env``.

``parallel_env(**kwargs)`` is the native :class:`CarpRingParallelEnv`; ``raw_env`` and
``env`` are its AEC conversion (PettingZoo's ``parallel_to_aec``, which adds order
enforcement). Arguments: see :class:`CarpRingParallelEnv`.
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec

from carp_bench.envs.advisors import CarpRingAdvisorsParallelEnv
from carp_bench.envs.parallel import CarpRingParallelEnv
from carp_bench.scenarios import DEFAULT_SCENARIO

__all__ = ["env", "raw_env", "parallel_env", "advisors_parallel_env"]


def parallel_env(scenario=DEFAULT_SCENARIO, **kwargs) -> CarpRingParallelEnv:
    return CarpRingParallelEnv(scenario=scenario, **kwargs)


def raw_env(scenario=DEFAULT_SCENARIO, **kwargs):
    return parallel_to_aec(parallel_env(scenario=scenario, **kwargs))


def env(scenario=DEFAULT_SCENARIO, **kwargs):
    return raw_env(scenario=scenario, **kwargs)


def advisors_parallel_env(scenario=DEFAULT_SCENARIO, **kwargs) -> CarpRingAdvisorsParallelEnv:
    """Advisors only (drivers simulated inside), one step per hold; see
    :class:`CarpRingAdvisorsParallelEnv`."""
    return CarpRingAdvisorsParallelEnv(scenario=scenario, **kwargs)
