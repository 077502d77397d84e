"""Gymnasium's and PettingZoo's own checkers, with their default arguments, on every
registered scenario and every backend that runs here (the SUMO ones on each road's newest
version; short warm-ups, holds and horizons, so it stays fast: the API does not depend on
their lengths)."""

from __future__ import annotations

import os
import select
import shutil
import subprocess
import sys
import time
import types
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import (api_test, max_cycles_test, parallel_api_test, parallel_seed_test,
                             render_test, seed_test)
from pettingzoo.utils.conversions import parallel_to_aec

import carp_bench
from carp_bench.envs import carp_ring_v0
from carp_bench.envs.render import render_modes, ring_frame
from carp_bench.extras import MissingExtraError, install_hint, require_backend
from carp_bench.scenarios import get_scenario, scenario_ids
from carp_bench.world import backend_class, backend_names, scenario_backends
from needs import skip_without


def _sumo_found() -> bool:
    """Whether the TraCI backend finds its ``sumo`` executable the way it looks for it
    (the wheel's, not only one on ``$PATH``: a venv need not be activated)."""
    from carp_bench.world.sumo_world import sumo_binary

    try:
        sumo_binary("sumo")
    except (ImportError, FileNotFoundError):
        return False
    return True


def _missing(backend: str) -> str | None:
    """Why ``backend`` cannot run here (the package's own message for an extra not
    installed), or None."""
    try:
        require_backend(backend)
    except MissingExtraError as err:
        return str(err)
    if backend == "traci" and not _sumo_found():
        return f"backend='traci' needs the sumo executable: {install_hint('sumo')}"
    return None


#: Every registered backend; the checkers' cases of one that cannot run here skip,
#: saying why.
ALL_BACKENDS = tuple(backend_names())
MISSING = {b: _missing(b) for b in ALL_BACKENDS}
BACKENDS = [b for b in ALL_BACKENDS if MISSING[b] is None]
#: The SUMO backends (TraCI: a socket round trip to a SUMO process per call; libsumo: a
#: SUMO in the process).
SUMO_BACKENDS = ("traci", "sumo")


def _latest_versions() -> set[str]:
    """Each road's newest version (``carp/Ring-v1`` of ``carp/Ring-v0`` and ``-v1``)."""
    newest: dict[str, str] = {}
    for sid in scenario_ids():
        road, version = sid.rsplit("-v", 1)
        if road not in newest or int(version) > int(newest[road].rsplit("-v", 1)[1]):
            newest[road] = sid
    return set(newest.values())


# every scenario on every backend that can simulate its lanes (skipped, saying why, where
# the backend's extra is not installed), but on the SUMO backends each road once, at its
# newest version: a road's versions differ in how the drivers drive, not in its SUMO
# network, spaces or API, which the checkers test (the versions' SUMO episodes are held
# to the numpy world's in tests/test_sumo.py). The SUMO cases are marked slow: integration
# tests with a real SUMO, still run by the whole suite and CI.
LATEST = _latest_versions()
CASES = [pytest.param(s, b, id=f"{s}-{b}",
                      marks=([pytest.mark.slow] if b in SUMO_BACKENDS else [])
                      + ([pytest.mark.skip(reason=MISSING[b])] if MISSING[b] else []))
         for s in scenario_ids() for b in ALL_BACKENDS if b in scenario_backends(s)
         and (b not in SUMO_BACKENDS or s in LATEST)]


#: the hold length the checkers run with: episodes of three holds, as with δ = 50 and a
#: 150-step horizon, at a tenth of the simulated steps (TraCI pays a round trip a step)
HOLD = 5


def _short(scenario_id: str):
    """The scenario with a 2-step warm-up and a horizon of 3 holds of :data:`HOLD`."""
    return get_scenario(scenario_id).replace(warmup_steps=2, horizon_steps=3 * HOLD)


def _env_fn(make, backend: str, **kwargs):
    """``make(backend=backend, **kwargs, render_mode=...)`` for the PettingZoo tests that
    make envs one after another (``render_test`` calls it with each render mode, "human"
    first, as its docs show). With libsumo (one simulation per process) the env made
    before is closed first; the checkers here drop it unclosed."""

    def env_fn(render_mode=None, **more):
        if backend == "sumo":
            _close_live()
        env = make(render_mode=render_mode, backend=backend, **kwargs, **more)
        _LIVE.append(env)
        return env

    return env_fn


@pytest.fixture(scope="module")
def display():
    """A display for the "human" windows (sumo-gui, pygame): ``$DISPLAY`` if set, else a private Xvfb
    server for this module; None when neither can be had."""
    if os.environ.get("DISPLAY"):
        yield os.environ["DISPLAY"]
        return
    if not shutil.which("Xvfb"):
        yield None
        return
    # -displayfd: the server takes a free display number and writes it to the pipe, so
    # servers of concurrent runs (xdist workers) or a stale lock file cannot collide
    read_end, write_end = os.pipe()
    server = subprocess.Popen(["Xvfb", "-displayfd", str(write_end), "-nolisten", "tcp",
                               "-screen", "0", "1024x768x24"], pass_fds=(write_end,),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write_end)
    number = _read_display_number(read_end, timeout_s=10)
    if number is None:
        server.kill()
        server.wait(5)
        yield None
        return
    os.environ["DISPLAY"] = f":{number}"
    try:
        yield os.environ["DISPLAY"]
    finally:
        os.environ.pop("DISPLAY", None)
        pygame = sys.modules.get("pygame")
        if pygame is not None:  # a window left open would end this process with the server
            pygame.display.quit()
        server.terminate()
        server.wait(5)


def _read_display_number(fd: int, timeout_s: float) -> str | None:
    """The display number Xvfb writes to ``fd`` (a line) once it is ready; None if it
    exits or says nothing in ``timeout_s``. Closes ``fd``."""
    text, deadline = b"", time.monotonic() + timeout_s
    with os.fdopen(fd, "rb", buffering=0) as pipe:
        while not text.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([pipe], [], [], left)[0]:
                return None
            chunk = pipe.read(16)
            if not chunk:  # the server exited
                return None
            text += chunk
    return text.decode().strip() or None


def _needs_display(backend: str, display, monkeypatch) -> None:
    """A display for ``backend``'s "human" window: without one, the view's own pygame
    window (a backend with no GUI of its own) draws into memory (SDL's dummy driver, as
    a user may ask for), and a simulator's GUI (sumo-gui, highway's window) is skipped.
    That pygame window needs pygame (the 'human' extra)."""
    if not backend_class(backend).supports_gui:
        skip_without("human", modules=("pygame",))
    if display is not None:
        return
    if not backend_class(backend).supports_gui:
        monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
        return
    pytest.skip(f"backend={backend!r} shows its simulator's GUI in 'human' mode (sumo-gui "
                "or a pygame window), which needs a display (no $DISPLAY, and no Xvfb to "
                "start: apt-get install xvfb)")


_LIVE: list = []


def _close_live() -> None:
    while _LIVE:
        _LIVE.pop().close()


@pytest.fixture(autouse=True)
def _close_envs():
    yield
    _close_live()


#: libsumo runs one simulation per process, and some checkers keep two envs open at once
#: (check_env opens one per render mode beside the one it checks; the seed tests step two
#: side by side): on "sumo" those run on "traci" instead, the same SUMO world over TraCI.
def _skip_two_at_once(backend: str) -> None:
    if backend == "sumo":
        pytest.skip("libsumo runs one simulation per process and this checker keeps two "
                    "open; the same SUMO world is checked with backend='traci'")


def _one_env_checkers_ran_on_libsumo(backend: str) -> bool:
    """On "traci", the checkers of one env at a time already ran on "sumo" when libsumo is
    here: the same SUMO world and env code (tests/test_sumo.py holds the two backends to
    the same episodes), so TraCI runs only the checkers that keep two envs open."""
    return backend == "traci" and "sumo" in BACKENDS


@pytest.mark.parametrize("scenario_id,backend", CASES)
def test_gymnasium_check_env_with_default_arguments(scenario_id, backend, display, monkeypatch):
    _skip_two_at_once(backend)
    _needs_display(backend, display, monkeypatch)
    kw = dict(scenario=_short(scenario_id), hold_steps=HOLD, backend=backend)
    if get_scenario(scenario_id).num_advised > 1:  # a penetration task: not this view's
        with pytest.raises(ValueError, match=rf"^{scenario_id} is a task of \d+ advised "
                                             r"vehicles .* carp_bench.advisors_parallel_env"):
            gym.make(scenario_id, **kw)
        kw["num_advised"] = 1  # one advised vehicle on its road
    env = gym.make(scenario_id, **kw).unwrapped
    assert env.metadata["render_modes"] == render_modes(backend)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # not even a warning
        check_env(env)
    env.close()


@pytest.mark.parametrize("scenario_id,backend", CASES)
def test_pettingzoo_checkers(scenario_id, backend, display, monkeypatch):
    kw = dict(scenario=_short(scenario_id), hold_steps=HOLD)
    env, parallel = _env_fn(carp_bench.env, backend, **kw), _env_fn(carp_bench.parallel_env,
                                                                     backend, **kw)
    if not _one_env_checkers_ran_on_libsumo(backend):
        api_test(env(), num_cycles=60)
        parallel_api_test(parallel(), num_cycles=60)
        max_cycles_test(types.SimpleNamespace(env=env, parallel_env=parallel))
        _needs_display(backend, display, monkeypatch)
        render_test(env)
    _skip_two_at_once(backend)
    seed_test(env, num_cycles=20)
    parallel_seed_test(parallel)


def _advisors_aec(**kwargs):
    return parallel_to_aec(carp_bench.advisors_parallel_env(**kwargs))


@pytest.mark.parametrize("scenario_id,backend", CASES)
def test_pettingzoo_checkers_on_the_advisors_view(scenario_id, backend, display,
                                                  monkeypatch):
    kw = dict(scenario=_short(scenario_id), hold_steps=HOLD, num_advised=2)
    aec, parallel = (_env_fn(_advisors_aec, backend, **kw),
                     _env_fn(carp_bench.advisors_parallel_env, backend, **kw))
    if not _one_env_checkers_ran_on_libsumo(backend):
        api_test(aec(), num_cycles=10)
        parallel_api_test(parallel(), num_cycles=10)
        env = parallel(max_cycles=2)
        env.reset(seed=0)
        for cycle in (1, 2):
            _, _, term, trunc, infos = env.step({a: 8 for a in env.agents})
        assert all(trunc.values()) and not any(term.values()) and env.agents == []
        assert infos["advisor_0"]["metrics"]["steps"] == 2 * HOLD  # two holds
        env.close()
        _needs_display(backend, display, monkeypatch)
        render_test(aec)
    _skip_two_at_once(backend)
    seed_test(aec, num_cycles=5)
    parallel_seed_test(parallel)


def test_max_cycles_test_on_the_module_itself():
    max_cycles_test(carp_ring_v0)
    max_cycles_test(carp_bench)


def test_max_cycles_caps_the_parallel_episode_and_reports_metrics_so_far():
    env = carp_bench.parallel_env(scenario=_short("carp/Ring-v0"), hold_steps=HOLD,
                                  max_cycles=7)
    obs, _ = env.reset(seed=3)
    for t in range(7):
        actions = {d: env.simulated_driver(d)(obs[d]) for d in env.driver_agents}
        obs, _, term, trunc, infos = env.step({**actions, "advisor_0": 8})
    assert all(trunc.values()) and not any(term.values()) and env.agents == []
    assert infos["advisor_0"]["metrics"]["steps"] == 7
    env.reset(seed=3)  # a new episode has its full cap again
    assert env.agents and env._cycles == 0


@pytest.mark.parametrize("bad", [0, -1, 2.5, True, "4"])
def test_max_cycles_is_validated(bad):
    with pytest.raises(ValueError, match=r"max_cycles=.* is invalid; allowed: an int >= 1, or None \(no cap"):
        carp_bench.parallel_env(max_cycles=bad)
    with pytest.raises(ValueError, match=r"max_cycles=.* is invalid"):
        carp_bench.advisors_parallel_env(max_cycles=bad)


@pytest.mark.needs("human", modules=("pygame",))
def test_render_modes_are_per_instance_and_human_is_on_every_backend():
    for backend in BACKENDS:
        assert render_modes(backend) == ["rgb_array", "human"]
    assert carp_bench.parallel_env().metadata["render_modes"] == ["rgb_array", "human"]
    assert gym.make("carp/Ring-v0").unwrapped.metadata["render_modes"] == ["rgb_array", "human"]
    # made with "human" but never reset: no window opens (render_test makes one to read
    # its metadata only)
    env = carp_bench.parallel_env(render_mode="human")
    assert env._window is not None and not env._window.is_open
    with pytest.raises(ValueError, match=r"render_mode='ansi' is invalid for backend='numba'; "
                                         r"allowed: \[None, 'rgb_array', 'human'\]"):
        carp_bench.advisors_parallel_env(render_mode="ansi")


@pytest.mark.needs("human", modules=("pygame",))
def test_render_test_passes_as_pettingzoos_docs_call_it(display):
    """``render_test`` exactly as PettingZoo's docs show it, on the default env (the
    default backend): "human" opens a pygame window of the ring."""
    if display is None:
        pytest.skip("no display for the 'human' window (no $DISPLAY, and no Xvfb to start: "
                    "apt-get install xvfb)")
    render_test(lambda render_mode=None: carp_bench.env(render_mode=render_mode))


def test_rgb_array_is_the_ring_from_above_with_the_advised_vehicle_highlighted():
    env = gym.make("carp/Ring-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    core = env.unwrapped.core
    x = core.world.positions_m[0]
    ego = int(core.ego_idx[0, 0])
    # the advised vehicle: black at its place on the circle, radius 0.4 * 256 from the centre
    angle = 2 * np.pi * x[ego] / core.scenario.ring_length_m
    row, col = 127.5 - 102.4 * np.cos(angle), 127.5 + 102.4 * np.sin(angle)
    assert frame[int(round(row)), int(round(col))].tolist() == [0, 0, 0]
    assert (frame == [255, 200, 0]).all(axis=2).sum() > 0  # its yellow ring
    # every human vehicle is a coloured dot: the picture changes when they move
    env.step(8)
    assert not np.array_equal(env.render(), frame)
    vec = gym.make_vec("carp/Ring-v0", num_envs=2, render_mode="rgb_array")
    vec.reset(seed=0)
    frames = vec.render()
    assert len(frames) == 2 and all(f.shape == (256, 256, 3) for f in frames)


def test_ring_frame_validates_its_arguments():
    with pytest.raises(ValueError, match=r"size_px=8 is invalid; allowed: an int >= 32"):
        ring_frame([0.0], 100.0, size_px=8)
    with pytest.raises(ValueError, match=r"ring_length_m=0.0 is invalid"):
        ring_frame([0.0], 0.0)
    img = ring_frame(np.linspace(0, 90, 10), 100.0, advised=[3], size_px=64)
    assert img.shape == (64, 64, 3)
