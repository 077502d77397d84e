"""The drive window: the ring from above, the road ahead of the ego, and the speedometer.

:func:`open_window` opens the pygame window (or a headless surface with ``headless``);
:class:`DriveView` draws one :class:`DriveFrame` per simulation step. Drawing is separate
from the simulation: a frame is plain data (positions, speeds, the advice shown).
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass

import numpy as np

from carp_bench.human.fonts import font
from carp_bench.human.speedometer import Speedometer
from carp_bench.scenarios import Scenario

__all__ = ["DriveFrame", "DriveView", "open_window", "NoDisplayError", "display_problem",
           "WINDOW_SIZE"]

WINDOW_SIZE = (960, 640)
_BG = (12, 14, 18)
_ROAD = (55, 58, 64)
_MARK = (170, 170, 170)
_TEXT = (225, 225, 225)
_EGO = (255, 140, 0)


class NoDisplayError(ValueError):
    """There is no display to open a window on."""


def display_problem() -> str | None:
    """Why no window can be opened here, or None if one can (as far as we can tell)."""
    driver = os.environ.get("SDL_VIDEODRIVER", "")
    if driver in ("dummy", "offscreen"):
        return None
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        return "DISPLAY and WAYLAND_DISPLAY are unset (no X server or Wayland compositor)"
    return None


def open_window(headless: bool, size: tuple[int, int] = WINDOW_SIZE,
                title: str = "carp-bench drive"):
    """The window's surface; with ``headless`` an off-screen one (SDL's dummy driver).

    Raises :class:`NoDisplayError` naming ``--headless`` when there is no display.
    """
    if headless:
        os.environ["SDL_VIDEODRIVER"] = "dummy"
    else:
        problem = display_problem()
        if problem:
            raise NoDisplayError(
                f"no display: {problem}. Run in a desktop session or under Xvfb "
                "(xvfb-run carp-bench drive ...), or pass --headless to run without a window "
                "(allowed with --input scripted)")
    import pygame

    try:
        pygame.display.init()
        pygame.font.init()
        surface = pygame.display.set_mode(size)
    except pygame.error as err:
        raise NoDisplayError(f"no display: pygame could not open a window ({err}); pass "
                             "--headless to run without one (allowed with --input scripted)") from None
    pygame.display.set_caption(title)
    return surface


@dataclass
class DriveFrame:
    """Everything one frame shows."""

    positions_m: np.ndarray  # (N,) front-bumper positions along the ring
    speeds_mps: np.ndarray  # (N,)
    ego_index: int
    advice_mps: float | None  # None: no advice shown (warm-up)
    phase: str  # "warm-up", "advice" or "practice"
    time_left_s: float
    message: str = ""


def _speed_colour(v: float, v_top: float = 12.0) -> tuple[int, int, int]:
    """Dark red when stopped to light blue at ``v_top`` m/s and above."""
    f = min(max(v / v_top, 0.0), 1.0)
    return (int(200 - 120 * f), int(40 + 150 * f), int(40 + 200 * f))


class DriveView:
    """Draws :class:`DriveFrame` s on a surface of :data:`WINDOW_SIZE`."""

    RING_CENTER = (170, 230)
    RING_RADIUS = 130
    AHEAD_RECT = (340, 70, 600, 150)  # x, y, w, h of the road-ahead panel
    BACK_M, AHEAD_M = 20.0, 100.0

    def __init__(self, scenario: Scenario, units: str = "mph",
                 band_halfwidth_mps: float = 1.0) -> None:
        self.scenario = scenario
        self.speedometer = Speedometer(center_px=(640, 445), radius_px=180,
                                       max_speed_mps=scenario.max_advice_mps,
                                       band_halfwidth_mps=band_halfwidth_mps, units=units)

    def _font(self, size: int):
        return font(size, self.__dict__.setdefault("_fonts", {}))

    def _text(self, surface, text: str, pos, size: int = 26, colour=_TEXT) -> None:
        surface.blit(self._font(size).render(text, True, colour), pos)

    def draw(self, surface, frame: DriveFrame) -> None:
        import pygame

        surface.fill(_BG)
        sc = self.scenario
        x = np.asarray(frame.positions_m, dtype=float)
        v = np.asarray(frame.speeds_mps, dtype=float)
        ego = int(frame.ego_index)
        # --- the ring from above
        cx, cy = self.RING_CENTER
        R = self.RING_RADIUS
        pygame.draw.circle(surface, _ROAD, (cx, cy), R + 9)
        pygame.draw.circle(surface, _BG, (cx, cy), R - 9)
        theta = 2 * math.pi * x / sc.ring_length_m
        for i in range(len(x)):
            if i == ego:
                continue
            p = (int(cx + R * math.cos(theta[i])), int(cy - R * math.sin(theta[i])))
            pygame.draw.circle(surface, _speed_colour(v[i]), p, 5)
        p = (int(cx + R * math.cos(theta[ego])), int(cy - R * math.sin(theta[ego])))
        pygame.draw.circle(surface, (255, 255, 255), p, 9)
        pygame.draw.circle(surface, _EGO, p, 7)
        self._text(surface, "the ring (you: orange)", (cx - 100, cy + R + 22), 24)
        # --- the road ahead, to scale
        ax, ay, aw, ah = self.AHEAD_RECT
        scale = aw / (self.BACK_M + self.AHEAD_M)
        lane = pygame.Rect(ax, ay + ah // 2 - 30, aw, 60)
        pygame.draw.rect(surface, _ROAD, lane)
        L = sc.ring_length_m
        first = math.ceil((x[ego] - self.BACK_M) / 10.0)
        for k in range(first, first + int((self.BACK_M + self.AHEAD_M) / 10) + 2):
            d = k * 10.0 - x[ego]
            sx = ax + (d + self.BACK_M) * scale
            if ax <= sx <= ax + aw - 3 * scale:
                pygame.draw.rect(surface, _MARK, (int(sx), lane.top - 4, int(3 * scale), 3))
                pygame.draw.rect(surface, _MARK, (int(sx), lane.bottom + 1, int(3 * scale), 3))
        ahead = (x - x[ego] + L / 2) % L - L / 2  # signed distance of each front bumper
        for i in np.flatnonzero((ahead > -self.BACK_M) & (ahead < self.AHEAD_M + sc.vehicle_length_m)):
            front = ax + (ahead[i] + self.BACK_M) * scale
            rear = front - sc.vehicle_length_m * scale
            r = pygame.Rect(int(max(rear, ax)), lane.top + 12,
                            int(min(front, ax + aw) - max(rear, ax)), lane.height - 24)
            if r.width > 0:
                pygame.draw.rect(surface, _EGO if i == ego else _speed_colour(v[i]), r,
                                 border_radius=4)
        leader = (ego + 1) % len(x)
        gap = (x[leader] - x[ego]) % L - sc.vehicle_length_m
        self._text(surface, f"road ahead   gap to the car in front: {gap:5.1f} m",
                   (ax, ay + ah + 2), 24)
        # --- status and speedometer
        title = {"warm-up": "WARM-UP: drive as you normally would",
                 "advice": "ADVICE: keep your speed in the green band",
                 "practice": "PRACTICE: keep your speed in the green band"}.get(frame.phase,
                                                                                 frame.phase)
        self._text(surface, title, (20, 18), 34)
        left = max(frame.time_left_s, 0.0)
        self._text(surface, f"time left {int(left // 60)}:{int(left % 60):02d}", (20, 420), 30)
        self._text(surface, "Up/W throttle, Down/S brake, Space full brake, Esc quit",
                   (20, 600), 22, (150, 150, 150))
        if frame.message:
            self._text(surface, frame.message, (20, 460), 26, (255, 210, 80))
        self.speedometer.draw(surface, float(v[ego]), frame.advice_mps)
