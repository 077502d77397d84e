"""backend="highway" renders with highway-env's renderer: ``rgb_array`` is highway-env's
picture of ring 0 (the advised vehicle green, the advice in force written on it) and
``"human"`` shows it in a pygame window (here under ``SDL_VIDEODRIVER=dummy``)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import carp_bench  # noqa: F401  (registers the Gymnasium ids)
from carp_bench.envs.render import frame_shape, render_modes
from carp_bench.scenarios import get_scenario
from carp_bench.world import make_world

pytestmark = pytest.mark.needs("highway", "human", modules=("highway_env", "pygame"))

SHORT = get_scenario("carp/RingTwoLane-v0").replace(warmup_steps=100, horizon_steps=300)
GREY, WHITE = (100, 100, 100), (255, 255, 255)  # highway-env's ground and lane lines
ADVISED, HUMAN = (50, 200, 0), (100, 200, 255)  # highway-env's ego green and IDM blue
SCALE_PX_PER_M = 5.5  # highway-env's default scaling


def _count(frame: np.ndarray, colour) -> int:
    return int((frame == colour).all(axis=2).sum())


@pytest.fixture
def dummy_video(monkeypatch):
    """pygame's display driver that needs no display (set before the display starts)."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    yield
    import pygame

    pygame.display.quit()


def test_rgb_array_is_highway_envs_picture_of_the_road_and_the_advised_vehicle():
    env = gym.make("carp/RingTwoLane-v0", scenario=SHORT, backend="highway",
                   render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == frame_shape("highway") == (150, 600, 3) and frame.dtype == np.uint8
    assert _count(frame, GREY) > 0.5 * 150 * 600  # the road
    assert _count(frame, WHITE) > 600  # its edge lines, the lane line and the text
    assert _count(frame, HUMAN) > 1000  # humans around the advised vehicle
    green = np.argwhere((frame == ADVISED).all(axis=2))
    assert len(green) > 100
    # the view follows the advised vehicle: its middle (front bumper at x) is at the centre
    length_px = SHORT.vehicle_length_m * SCALE_PX_PER_M
    assert green[:, 1].mean() == pytest.approx(300 - length_px / 2, abs=3)
    assert _count(frame[:24], WHITE) > 50  # the text line
    env.step(env.action_space.sample())
    assert not np.array_equal(env.render(), frame)  # the traffic moved
    env.close()


def test_the_picture_shows_the_advice_in_force():
    env = gym.make("carp/RingTwoLane-v0", scenario=SHORT, backend="highway",
                   render_mode="rgb_array")
    env.reset(seed=0)
    core, world = env.unwrapped.core, env.unwrapped.core.world
    told = []
    draw = world.render_frame
    world.render_frame = lambda b, advised, advice: told.append(
        (b, np.array(advised), np.array(advice))) or draw(b, advised, advice)
    before = env.render()
    assert np.isnan(told[-1][2]).all()  # no advice yet: "advice none"
    env.step(env.action_space.sample())
    after = env.render()
    b, advised, advice = told[-1]
    assert b == 0 and np.array_equal(advised, core.ego_idx[0])
    assert np.array_equal(advice, core.advice[0]) and not np.isnan(advice).any()
    # the same state with another advice differs in the text line only
    other = draw(0, core.ego_idx[0], core.advice[0] + 1.0)
    assert not np.array_equal(other[:24], after[:24]) and np.array_equal(other[24:], after[24:])
    assert not np.array_equal(before, after)
    vec = gym.make_vec("carp/RingTwoLane-v0", num_envs=2, scenario=SHORT, backend="highway",
                       render_mode="rgb_array")
    vec.reset(seed=0)
    frames = vec.render()
    assert len(frames) == 2 and all(f.shape == (150, 600, 3) for f in frames)
    vec.close()
    env.close()


def test_vehicles_behind_the_wrap_are_drawn_behind_the_advised_vehicle():
    sc = get_scenario("carp/RingTwoLane-v0")
    world = make_world("highway", sc, 1)
    x = np.linspace(100.0, 500.0, sc.num_vehicles)  # out of sight, but for these two:
    x[0], x[1] = 2.0, sc.ring_length_m - 15.0  # the advised vehicle, and one just behind it
    lanes = np.arange(sc.num_vehicles) % 2
    lanes[1] = lanes[0]
    keep = np.zeros((1, sc.num_vehicles), dtype=bool)
    keep[0, 0] = True
    world.reset([0], x[None], np.zeros((1, sc.num_vehicles)), lanes=lanes[None],
                lane_keeping=keep)
    frame = world.render_frame(0, [0], [np.nan])
    blue = np.argwhere((frame == HUMAN).all(axis=2))
    # the only human within 55 m is 17 m behind (its front bumper 17 m behind the ego's)
    assert len(blue) > 50
    ego_front_px = 300
    assert blue[:, 1].mean() == pytest.approx(ego_front_px - (17 + sc.vehicle_length_m / 2)
                                              * SCALE_PX_PER_M, abs=3)
    with pytest.raises(ValueError, match=r"b=1 is invalid; allowed: an int in \[0, 1\)"):
        world.render_frame(1, [0], [np.nan])
    world.close()


def test_human_opens_a_pygame_window_that_shows_the_picture_and_close_closes_it(dummy_video):
    import pygame

    assert render_modes("highway") == ["rgb_array", "human"]
    env = gym.make("carp/RingTwoLane-v0", scenario=SHORT, backend="highway",
                   render_mode="human")
    core = env.unwrapped.core
    assert core.world.gui is True and pygame.display.get_init()
    window = pygame.display.get_surface()
    assert window is not None and window.get_size() == (600, 150)
    env.reset(seed=0)
    env.step(env.action_space.sample())  # one hold of 50 steps
    assert env.render() is None
    shown = pygame.surfarray.array3d(window).transpose(1, 0, 2)
    assert _count(shown, ADVISED) > 100  # redrawn after the steps, without render()
    np.testing.assert_array_equal(shown, core.frame(0))
    env.close()
    assert not pygame.display.get_init()


def test_bad_render_modes_still_name_the_allowed_ones():
    with pytest.raises(ValueError, match=r"render_mode='ansi' is invalid for "
                                         r"backend='highway'; allowed: \[None, 'rgb_array', "
                                         r"'human'\]"):
        gym.make("carp/RingTwoLane-v0", backend="highway", render_mode="ansi")
    with pytest.raises(ValueError, match=r"render_mode='ansi' is invalid"):
        carp_bench.parallel_env(scenario="carp/RingTwoLane-v0", backend="highway",
                                render_mode="ansi")
    # "human" is on every backend now: numpy's is the view's pygame window
    assert gym.make("carp/RingTwoLane-v0", render_mode="human").unwrapped._window is not None


def test_human_without_a_display_says_what_it_needs(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("SDL_VIDEODRIVER", "x11")
    with pytest.raises(RuntimeError, match=r"gui=True \(render_mode='human'\) opens a pygame "
                                           r"window, which needs a display"):
        gym.make("carp/RingTwoLane-v0", scenario=SHORT, backend="highway", render_mode="human")
