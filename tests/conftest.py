import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import carp_bench
from carp_bench.envs.core import RingCore
from carp_bench.executors import freeze_for_exit
from needs import skip_without


def pytest_addoption(parser, pluginmanager):
    """Without pytest-xdist (not installed, or ``-p no:xdist``), the ``--numprocesses``,
    ``--dist`` and ``--no-loadscope-reorder`` that pyproject.toml's addopts pass are taken
    and ignored, so ``pytest`` still runs, in this one process (the dev extra installs
    pytest-xdist)."""
    if pluginmanager.hasplugin("xdist"):
        return
    group = parser.getgroup("xdist", "pytest-xdist is not loaded: these are ignored")
    group.addoption("--numprocesses", dest="numprocesses", default=None,
                    help="ignored (no pytest-xdist): the tests run in this process")
    group.addoption("--dist", dest="dist", default="no",
                    help="ignored (no pytest-xdist)")
    group.addoption("--no-loadscope-reorder", dest="loadscopereorder", action="store_false",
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


def pytest_runtest_setup(item):
    """A test marked ``needs(extra, ...)`` (itself, its class or its module; with
    ``modules=(...)``, only those of the extras' modules) skips where a module of those
    extras cannot be found, naming the missing modules and the ``pip
    install`` that adds them (``tests/needs.py``)."""
    _STARTED.clear()
    for mark in item.iter_markers(name="needs"):
        skip_without(*mark.args, **mark.kwargs)


# ---------------------------------------------------------------- the fast suite's rule
#: What a test of the fast suite (``-m "not slow"``) may not start, as the ``slow``
#: marker's rule says (pyproject.toml): a real SUMO (libsumo, or a SUMO program: ``sumo``,
#: ``sumo-gui``, ``netconvert``) or a fresh interpreter (Python, ``carp-bench``). What
#: the test and its fixtures' setup started, by name; a test not marked slow that started
#: any fails, saying so.
_STARTED: list[str] = []
_SUMO_PROGRAMS = ("sumo", "sumo-gui", "netconvert")
_popen_init = subprocess.Popen.__init__


def _watched_popen_init(self, args, *rest, **kwargs):
    first = args if isinstance(args, (str, bytes, os.PathLike)) else (args[0] if args else "")
    name = Path(os.fsdecode(first).split(" ")[0]).name
    if name in _SUMO_PROGRAMS:
        _STARTED.append(f"a real SUMO ({name})")
    elif name == Path(sys.executable).name or name.startswith("python") or name == "carp-bench":
        _STARTED.append(f"a fresh interpreter ({name})")
    _popen_init(self, args, *rest, **kwargs)


def _watch_sumo_world():
    """``SumoRingWorld._open``, which starts every libsumo and TraCI simulation, noted too
    (the module imports SUMO only when a world starts one)."""
    from carp_bench.world.sumo_world import SumoRingWorld

    opened = SumoRingWorld._open

    def _open(self, b, options):
        _STARTED.append("a real SUMO (SumoRingWorld)")
        return opened(self, b, options)

    _open.__wrapped__ = opened
    SumoRingWorld._open = _open


subprocess.Popen.__init__ = _watched_popen_init
_watch_sumo_world()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    result = yield
    if _STARTED and item.get_closest_marker("slow") is None:
        started = ", ".join(sorted(set(_STARTED)))
        raise AssertionError(f"{item.nodeid} started {started} but is not marked slow: the "
                             "fast suite (-m 'not slow') starts no SUMO and no fresh "
                             "interpreter; mark it @pytest.mark.slow (pyproject.toml's rule)")
    return result


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """The session's last step in each test process (the xdist workers and the one that
    reports): :func:`carp_bench.executors.freeze_for_exit`, so the interpreter's shutdown
    does not walk every object the tests left loaded (torch, numba, SUMO, the parsed
    boards): from the last test's end to the run's exit took 2.9-3.2 s of the fast suite,
    1.1 s with this."""
    freeze_for_exit()


#: The xdist groups that take longest (a minute or more of one worker, together), by name
#: or name prefix, longest first: ``ray`` (the Ray tests, one cluster at a time),
#: ``tiny-scratch`` (the session's tiny run from scratch and its users),
#: ``committed-rescore-`` (a share of the committed results' re-scoring each), ``docs``
#: (the site's one build and the tests that read it).
LONG_GROUPS = ("ray", "tiny-scratch", "committed-rescore-", "docs")


def _group_rank(item) -> int:
    """Where ``item`` goes in the order of :func:`pytest_collection_modifyitems`."""
    marker = item.get_closest_marker("xdist_group")
    if marker is not None:
        name = str(marker.args[0] if marker.args else marker.kwargs.get("name", ""))
        for rank, prefix in enumerate(LONG_GROUPS):
            if name.startswith(prefix):
                return rank
    return len(LONG_GROUPS) + (item.get_closest_marker("slow") is None)


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config, items):
    """In an xdist worker: the tests of :data:`LONG_GROUPS` first (in that order), then
    the other slow tests, then the rest, each part in collection order. Under
    ``--dist=loadgroup`` with ``--no-loadscope-reorder`` (pyproject.toml's addopts) the
    workers take the work units (a group, or one test outside any) in this order, as each
    runs low: the long ones start first, and the short ones fill in at the end, so that
    neither worker is left with a long test while the other has nothing to do. (Every
    worker collects, and sorts, the same way.)"""
    if "PYTEST_XDIST_WORKER" in os.environ:
        items.sort(key=_group_rank)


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


@pytest.fixture(scope="session", autouse=True)
def _sb3_logs_in_the_sessions_temp(tmp_path_factory):
    """stable-baselines3's default logger makes a folder at every ``learn``, in
    ``$SB3_LOGDIR`` or else the system's temp directory (where nothing removes it): the
    tests that train SB3 models themselves, and the subprocesses they start, make theirs
    in this session's temp directory (pytest keeps the last few)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("SB3_LOGDIR", str(tmp_path_factory.mktemp("sb3-logs")))
        yield


@pytest.fixture(scope="session")
def tiny_scratch(tmp_path_factory, pytestconfig):
    """The session's one tiny run from scratch on carp/Ring-v1 at δ = 100, interrupted
    and resumed, and what it saw and left (:func:`scratch_run.tiny_scratch_run`): trained
    once and shared by the modules that check such a run, across xdist workers too. Read
    its folder; copy it before writing. Its users skip without the 'train' extra."""
    from scratch_run import tiny_scratch_run

    skip_without("train")

    return tiny_scratch_run(tmp_path_factory, pytestconfig)
