"""Pictures of a highway-env ring with highway-env's own renderer (pygame), for
``backend="highway"``'s ``rgb_array`` frames and its ``"human"`` window.

What is drawn (one ring, :data:`FRAME_SIZE_PX` = 600 x 150 px, highway-env's default
screen and scale, 5.5 px/m, so about 109 m of road):

* the road by ``highway_env.road.graphics.RoadGraphics.display``: grey ground, white
  edge lines and dashed lane lines, lane 0 at the top and each further lane below it;
* every vehicle by ``highway_env.vehicle.graphics.VehicleGraphics.display`` at its
  highway-env lateral position and heading (so a lane change in progress shows), its
  front bumper at its shared coordinate ``x``; humans in highway-env's IDM blue, the
  advised vehicles in highway-env's ego green (:data:`ADVISED_COLOUR`), a vehicle whose gap
  to its leader is ``<= 0`` (a collision) red;
* a text line at the top: the followed advised vehicle's index, its speed and the advice
  in force [m/s] ("none" before the first advice, or for a NaN advice), and how many
  advised vehicles there are when more than one.

The view follows the first advised vehicle: it is in the middle of the picture, the road
centred vertically below the text. highway-env has no periodic road, so the vehicles are
drawn at their positions unwrapped round that vehicle, ``x_e + ((x - x_e + L/2) mod L -
L/2)``, and the lanes drawn run from ``-L`` to ``2 L`` (``L`` = ``ring_length_m``): near
the wrap the picture is what a driver there sees, with no seam and no duplicate vehicles.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["RingPicture", "FRAME_SIZE_PX", "ADVISED_COLOUR", "HUMAN_COLOUR"]

#: Width and height of a picture [px] (highway-env's default screen).
FRAME_SIZE_PX = (600, 150)
#: The advised vehicles' colour (highway-env's ``VehicleGraphics.EGO_COLOR``).
ADVISED_COLOUR = (50, 200, 0)
#: The human vehicles' colour (highway-env's ``VehicleGraphics.BLUE``, its IDM vehicles').
HUMAN_COLOUR = (100, 200, 255)
_CRASHED = (255, 100, 100)
_TEXT = (255, 255, 255)
_FONT_PX = 20
_TEXT_PX = 24  # the text line's height; the road is centred below it

_windows = 0  # GUI worlds with the pygame window open (one window per process)


def _import_graphics():
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    from carp_bench.extras import require_backend

    require_backend("highway", "drawing backend='highway'")  # (highway-env brings pygame)
    import pygame
    from highway_env.road.graphics import RoadGraphics, WorldSurface
    from highway_env.road.lane import LineType, StraightLane
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.graphics import VehicleGraphics

    return pygame, RoadGraphics, WorldSurface, LineType, StraightLane, Road, RoadNetwork, \
        VehicleGraphics


class _Drawn:
    """What ``VehicleGraphics.display`` reads of a vehicle, at its drawn place."""

    def __init__(self, length_m, width_m, position, heading, colour) -> None:
        self.LENGTH, self.WIDTH = length_m, width_m
        self.position, self.heading, self.color = position, heading, colour
        self.crashed = False


class RingPicture:
    """Draws rings of one scenario (see the module docstring); ``gui=True`` also opens
    the pygame window that :meth:`draw` shows ring 0 in (closed by :meth:`close`)."""

    def __init__(self, scenario, lane_width_m: float, gui: bool = False) -> None:
        global _windows
        (self._pg, self._road_graphics, world_surface, line, straight, road_cls, network_cls,
         self._vehicle_graphics) = _import_graphics()
        pg = self._pg
        self.scenario = scenario
        self.lane_width_m = lane_width_m
        L, n = scenario.ring_length_m, scenario.num_lanes
        network = network_cls()
        for k in range(n):  # edge lines outside, dashed lines between lanes
            types = (line.CONTINUOUS_LINE if k == 0 else line.NONE,
                     line.CONTINUOUS_LINE if k == n - 1 else line.STRIPED)
            network.add_lane("a", "b", straight([-L, lane_width_m * k], [2 * L, lane_width_m * k],
                                                width=lane_width_m, line_types=types))
        self._road = road_cls(network=network, vehicles=[])
        if not pg.font.get_init():
            pg.font.init()
        self._font = pg.font.Font(None, _FONT_PX)
        self._surface = world_surface(FRAME_SIZE_PX, 0, pg.Surface(FRAME_SIZE_PX))
        # the road's middle (between the text and the bottom) at this height
        middle_px = (_TEXT_PX + FRAME_SIZE_PX[1]) / 2
        self._surface.centering_position = [0.5, middle_px / FRAME_SIZE_PX[1]]
        self._road_middle_m = lane_width_m * (n - 1) / 2
        self.gui = bool(gui)
        self._screen = None
        if self.gui:
            try:
                pg.display.init()
                pg.display.set_caption(f"carp-bench {scenario.id} (highway-env)")
                self._screen = pg.display.set_mode(FRAME_SIZE_PX)
            except pg.error as exc:
                if _windows == 0:
                    pg.display.quit()
                raise RuntimeError("gui=True (render_mode='human') opens a pygame window, "
                                   "which needs a display: $DISPLAY (e.g. under xvfb-run), "
                                   f"or SDL_VIDEODRIVER=dummy to draw into none ({exc})") from exc
            _windows += 1

    def draw(self, road, gaps_m, speeds_mps, advised, advice_mps, show: bool = False) -> np.ndarray:
        """A picture of ``road`` (a highway-env ``Road`` of the ring's vehicles, in index
        order), ``(150, 600, 3)`` ``uint8`` RGB; ``show``: also in the window (with ``gui``).

        Args:
            road: the ring's highway-env road; its vehicles' ``position[0]`` is the shared
                coordinate (front bumper) [m], ``position[1]`` and ``heading`` highway-env's.
            gaps_m: each vehicle's bumper-to-bumper gap to its leader ``(N,)`` [m] (<= 0:
                drawn red, a collision).
            speeds_mps: the vehicles' speeds ``(N,)`` [m/s], for the text.
            advised: indices of the advised vehicles ``(k,)``; the view follows the first.
            advice_mps: the advice in force for each advised vehicle ``(k,)`` [m/s] (NaN:
                none).
        """
        pg, surface, sc = self._pg, self._surface, self.scenario
        if not pg.font.get_init():  # someone quit pygame since: fonts are per session
            pg.font.init()
            self._font = pg.font.Font(None, _FONT_PX)
        L, length = sc.ring_length_m, sc.vehicle_length_m
        advised = [int(i) for i in np.asarray(advised, dtype=int).reshape(-1)]
        advice = np.asarray(advice_mps, dtype=float).reshape(-1)
        vehicles = road.vehicles
        ego = advised[0] if advised else 0
        x_ego = float(vehicles[ego].position[0])
        surface.move_display_window_to(np.array([x_ego, self._road_middle_m]))
        self._road_graphics.display(self._road, surface)
        marked = set(advised)
        order = [i for i in range(len(vehicles)) if i not in marked] + advised  # advised on top
        for i in order:
            veh = vehicles[i]
            x = x_ego + (float(veh.position[0]) - x_ego + L / 2) % L - L / 2 - length / 2
            if not surface.is_visible((x, veh.position[1])):
                continue
            colour = (_CRASHED if gaps_m[i] <= 0 else ADVISED_COLOUR if i in marked
                      else HUMAN_COLOUR)
            drawn = _Drawn(length, veh.WIDTH, np.array([x, veh.position[1]]), veh.heading,
                           colour)
            self._vehicle_graphics.display(drawn, surface, offscreen=True)
        a = float(advice[0]) if advice.size else np.nan
        text = (f"advised #{ego}: {float(speeds_mps[ego]):.1f} m/s, advice "
                + ("none" if np.isnan(a) else f"{a:.1f} m/s"))
        if len(advised) > 1:
            text += f"  ({len(advised)} advised, all green)"
        surface.blit(self._font.render(text, True, _TEXT), (6, 5))
        if show and self._screen is not None:
            self._screen.blit(surface, (0, 0))
            pg.display.flip()
            pg.event.pump()  # keep the window responsive
        return np.ascontiguousarray(pg.surfarray.array3d(surface).transpose(1, 0, 2),
                                    dtype=np.uint8)

    def close(self) -> None:
        """Close the window (the pygame display, once no other GUI world has it open)."""
        global _windows
        if self._screen is not None:
            self._screen = None
            _windows -= 1
            if _windows == 0:
                self._pg.display.quit()
