import numpy as np
import pytest

import carp_bench
from carp_bench.envs.core import RingCore


@pytest.fixture(autouse=True, scope="session")
def builtin_policies():
    """Policies by name (``make_policy("rp", ...)``) need the built-ins registered, as the
    CLI and the worker processes do."""
    carp_bench.load_builtin_policies()


@pytest.fixture
def run_core():
    """Run one episode of a RingCore with constant advice and simulated drivers."""

    def run(seed=0, advice=8.0, steps=None, **kwargs):
        core = RingCore(**kwargs)
        core.reset([0], [seed])
        n = steps if steps is not None else core.scenario.horizon_steps
        for _ in range(n):
            commands = core.simulated_commands()
            core.set_advice(np.full((1, core.num_advised), advice), np.array([True]))
            core.step(commands)
            if core.done[0]:
                break
        return core

    return run
