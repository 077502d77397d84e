"""``render_mode="human"`` on a backend without a GUI of its own: the view's pygame window
of the ring (with its speed-colour legend), drawn by the view after reset and each step;
and the legend of the ``rgb_array`` picture."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import carp_bench
from carp_bench.envs import render
from carp_bench.envs.render import RingWindow, ring_frame
from carp_bench.scenarios import get_scenario
from test_ecosystem_checkers import display  # noqa: F401  (the module's Xvfb fixture)

pygame = pytest.importorskip("pygame", reason="the 'human' window needs pygame (human extra)")

SHORT = get_scenario("carp/Ring-v0").replace(warmup_steps=5, horizon_steps=30)


@pytest.fixture
def screen(display, monkeypatch):  # noqa: F811
    if display is None:
        pytest.skip("no display for the 'human' window (no $DISPLAY, and no Xvfb to start: "
                    "apt-get install xvfb)")
    # a headless test before this one in the process may have chosen SDL's dummy driver
    # (carp_bench.human.view.open_window sets it): this one draws onto the display
    pygame.display.quit()
    monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    yield display
    pygame.display.quit()  # before the module's Xvfb stops: X would end the process


def _window_pixels() -> np.ndarray:
    """What the window shows, one pixel per frame pixel ``(H, W, 3)``."""
    surface = pygame.display.get_surface()
    scale = 3
    return pygame.surfarray.array3d(surface).swapaxes(0, 1)[::scale, ::scale]


class _Counting:
    """Counts a window's draws, passing each on to the real window."""

    def __init__(self, window: RingWindow) -> None:
        self.window, self.draws = window, 0

    def show(self, frame):
        self.draws += 1
        self.window.show(frame)

    def close(self):
        self.window.close()


@pytest.mark.slow  # a real window on a virtual display: integration tests (whole suite, CI)
@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("view", ["gym", "vector", "parallel", "advisors"])
def test_the_view_draws_the_ring_after_reset_and_each_step(screen, backend, view):
    make = {"gym": lambda: gym.make("carp/Ring-v0", scenario=SHORT, hold_steps=5,
                                    backend=backend, render_mode="human").unwrapped,
            "vector": lambda: gym.make_vec("carp/Ring-v0", num_envs=2, scenario=SHORT,
                                           hold_steps=5, backend=backend,
                                           render_mode="human"),
            "parallel": lambda: carp_bench.parallel_env(scenario=SHORT, hold_steps=5,
                                                        backend=backend, render_mode="human"),
            "advisors": lambda: carp_bench.advisors_parallel_env(
                scenario=SHORT, hold_steps=5, backend=backend, render_mode="human")}[view]
    env = make()
    try:
        _check_draws(env, view)
    finally:
        env.close()
    assert not pygame.display.get_init()


def _check_draws(env, view: str) -> None:
    core = env.core
    env._window = counter = _Counting(env._window)
    obs, _ = env.reset(seed=3)
    assert counter.draws == 1
    assert pygame.display.get_surface().get_size() == (768, 768)
    assert pygame.display.get_caption()[0] == "carp-bench carp/Ring-v0"
    assert np.array_equal(_window_pixels(), core.frame(0))
    steps = 0
    for _ in range(3):
        if view in ("gym", "vector"):
            env.step(env.action_space.sample())
        elif view == "advisors":
            env.step({a: 8 for a in env.agents})
        else:  # drivers every step, advisors when advice is due
            actions = {d: env.simulated_driver(d)(obs[d]) for d in env.driver_agents}
            obs = env.step({**actions, "advisor_0": 8})[0]
        steps += 1
        # one draw per step of the view (a hold on the advisor views: not one per
        # simulation step), of the ring as it is now
        assert counter.draws == 1 + steps
        assert np.array_equal(_window_pixels(), core.frame(0))
    assert env.render() is None
    assert counter.draws == 2 + steps  # render() redraws
    env.close()
    assert not counter.window.is_open


@pytest.mark.slow  # a fresh interpreter without a display (whole suite, CI)
def test_without_a_display_the_window_says_how_to_get_one(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY",
                                                            "SDL_VIDEODRIVER")}
    env["XDG_RUNTIME_DIR"] = str(tmp_path)
    code = ("import carp_bench\n"
            "env = carp_bench.parallel_env(render_mode='human')\n"
            "try:\n    env.reset(seed=0)\n"
            "except RuntimeError as err:\n    print(err)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=60)
    assert "render_mode='human' could not open a window" in done.stdout, done
    assert "xvfb-run" in done.stdout and "SDL_VIDEODRIVER=dummy" in done.stdout
    # asked for explicitly, SDL's dummy driver draws into memory
    done = subprocess.run([sys.executable, "-c", code.replace("print(err)", "raise")],
                          capture_output=True, text=True, timeout=60,
                          env={**env, "SDL_VIDEODRIVER": "dummy"})
    assert done.returncode == 0, done.stderr


# ---------------------------------------------------------------------- the legend
def test_the_rgb_array_picture_has_a_speed_colour_legend():
    positions = np.linspace(0, 200, 10)
    plain = ring_frame(positions, 260.0, [0], np.full(10, 5.0), 35.0, legend=False)
    frame = ring_frame(positions, 260.0, [0], np.full(10, 5.0), 35.0)
    centre = slice(80, 176)
    assert (plain[centre, centre] == 255).all()  # the ring's inside is empty without it
    changed = (frame != plain).any(axis=2)
    assert changed[centre, centre].sum() > 500 and not changed[:60].any()  # all inside
    # the colour bar runs from the standstill colour to the speed-limit colour, in the
    # same colours as the dots
    colours = {tuple(c) for c in frame[centre, centre].reshape(-1, 3)}
    assert tuple(render._SLOW.astype(np.uint8)) in colours
    assert tuple(render._FAST.astype(np.uint8)) in colours
    assert render._TEXT in colours and render._HIGHLIGHT in colours
    # the speed limit written at the bar's end follows max_speed_mps
    other = ring_frame(positions, 260.0, [0], np.full(10, 5.0), 20.0)
    assert not np.array_equal(other, frame)
    # small pictures have no room for it
    assert np.array_equal(ring_frame(positions, 260.0, size_px=64),
                          ring_frame(positions, 260.0, size_px=64, legend=False))


def test_every_character_of_the_legend_has_a_glyph():
    for glyph in render._GLYPHS.values():
        assert len(glyph) == 7 and all(len(row) == 5 and set(row) <= {".", "#"}
                                       for row in glyph)
    for speed in (35.0, 8.5, 120.0, 1e5):
        assert set(f"{speed:.3g}") <= set(render._GLYPHS)
    assert set("speed [m/s]advised") <= set(render._GLYPHS)
