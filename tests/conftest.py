import os

import numpy as np
import pytest

import carp_bench
from carp_bench.envs.core import RingCore


def pytest_addoption(parser, pluginmanager):
    """Without pytest-xdist (not installed, or ``-p no:xdist``), the ``--numprocesses``
    and ``--dist`` that pyproject.toml's addopts pass are taken and ignored, so ``pytest``
    still runs, in this one process (the dev extra installs pytest-xdist)."""
    if pluginmanager.hasplugin("xdist"):
        return
    group = parser.getgroup("xdist", "pytest-xdist is not loaded: these are ignored")
    group.addoption("--numprocesses", dest="numprocesses", default=None,
                    help="ignored (no pytest-xdist): the tests run in this process")
    group.addoption("--dist", dest="dist", default="no",
                    help="ignored (no pytest-xdist)")


def pytest_configure(config):
    """Under pytest-xdist (here, before it starts its workers, which inherit the
    environment): BLAS and OpenMP (numpy, torch) in each worker get that worker's share of
    the cores, not every core each; threads that wait on a busy core spin, which cost the
    suite about a third more CPU time than it needed in one process. A value already set
    is kept."""
    workers = getattr(config.option, "numprocesses", None)
    if isinstance(workers, int) and workers > 1 and "PYTEST_XDIST_WORKER" not in os.environ:
        from carp_bench.executors import THREAD_VARS, default_workers

        for var in THREAD_VARS:
            os.environ.setdefault(var, str(max(1, default_workers() // workers)))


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


@pytest.fixture
def short_ring(monkeypatch):
    """``short_ring(base="carp/Ring-v0", warmup=100, horizon=300)``: the base scenario's ring,
    vehicles, drivers and OSL speed with a shorter warm-up and horizon, registered under a
    test id for this test only (for code that looks scenarios up by id, e.g. the CLI).
    For tests whose point is not a property of the full-length scenario."""
    import carp_bench.scenarios as scenarios

    def make(base="carp/Ring-v0", warmup=100, horizon=300):
        ring = scenarios.get_scenario(base)
        name = base.split("/")[-1].split("-")[0]  # "Ring22" for "carp/Ring22-v0"
        sc = ring.replace(id=f"test/Short{name}W{warmup}H{horizon}-v0",
                          warmup_steps=warmup, horizon_steps=horizon,
                          osl_speed_mps=ring.osl_speed_mps, description="tests only")
        monkeypatch.setitem(scenarios._REGISTRY, sc.id, sc)
        return sc

    return make


@pytest.fixture
def headless_human(monkeypatch):
    """``render_mode="human"`` without a screen: where no ``$DISPLAY`` is set, SDL draws
    the views' pygame window into its dummy driver (the window's code runs, nothing is
    shown). For checkers that make the env in every render mode it advertises
    (Gymnasium's ``check_env`` on an env with a spec), which would otherwise depend on a
    display some other test left behind."""
    import os

    if not os.environ.get("DISPLAY"):
        monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
