"""Render modes of the views, a top-down picture of a ring drawn with numpy alone, and the
window the views show it in.

Every view renders ``"rgb_array"`` on every backend, one picture of ring 0 (the vector
env: one per ring) of the shape :func:`frame_shape` gives for the backend:

* where the backend's class has a ``frame_shape`` (``backend="highway"``: ``(150, 600,
  3)``), the backend's own picture, told the advised vehicles and the advice in force
  (:meth:`carp_bench.world.RingSimulation.render_frame`; on highway, highway-env's road
  and vehicle graphics following the advised vehicle, the advised vehicles green, the
  advice and its speed written at the top: :mod:`carp_bench.world.highway_graphics`);
* elsewhere :func:`ring_frame`, ``(256, 256, 3)``: the ring seen from above, each vehicle
  a dot on a circle (one circle a lane) (coloured by its speed, red at standstill to blue
  at the speed limit) and the advised vehicles larger, black with a yellow ring; inside
  the ring a legend: the speed colours from 0 to the speed limit [m/s], and the advised
  vehicles' mark.

``"human"`` shows the ring live, on every backend. A backend whose class
``supports_gui`` shows its simulator's own GUI (sumo-gui on ``sumo``/``traci``, the
highway backend's pygame window on ``highway``); on every other (``numpy``, ``numba``,
...) the view opens a pygame window (:class:`RingWindow`, pygame from the ``human``
extra) and draws the ``rgb_array`` picture into it after ``reset()`` and after each of
its ``step()`` calls (never inside the simulation of a hold). Drawing does not wait:
the window shows the episode as fast as the view is stepped. Every window needs a display
(``$DISPLAY``, e.g. under ``xvfb-run``; pygame also draws into none with
``SDL_VIDEODRIVER=dummy``). A view's ``metadata["render_modes"]`` is set per instance
from its backend (:func:`render_modes`); the class-level metadata lists every mode some
backend has (:data:`ALL_RENDER_MODES`).
"""

from __future__ import annotations

import functools
import os

import numpy as np

__all__ = ["ALL_RENDER_MODES", "render_modes", "check_render_mode", "ring_frame",
           "FRAME_SIZE_PX", "frame_shape", "RingWindow", "human_window", "LiveView"]

#: Every render mode some backend supports (the views' class-level metadata).
ALL_RENDER_MODES = ("human", "rgb_array")
#: Width and height of a :func:`ring_frame` image [px].
FRAME_SIZE_PX = 256

_BACKGROUND = (255, 255, 255)
_ROAD = (190, 190, 190)
_SLOW = np.array([214.0, 39.0, 40.0])  # at standstill
_FAST = np.array([31.0, 119.0, 180.0])  # at the speed limit
_ADVISED = (0, 0, 0)
_HIGHLIGHT = (255, 200, 0)


def render_modes(backend: str) -> list[str]:
    """The render modes a view on ``backend`` can do: ``["rgb_array", "human"]`` on every
    backend (``"human"``: the backend's own GUI where its class ``supports_gui``, else
    the view's :class:`RingWindow`). ``ValueError`` for an unknown backend."""
    from carp_bench.world import backend_class

    backend_class(backend)
    return ["rgb_array", "human"]


def frame_shape(backend: str) -> tuple[int, int, int]:
    """``(height, width, 3)`` of a view's ``rgb_array`` picture on ``backend``: its class's
    ``frame_shape`` where it draws its own, else :func:`ring_frame`'s ``(256, 256, 3)``."""
    from carp_bench.world import backend_class

    own = backend_class(backend).frame_shape
    return tuple(own) if own is not None else (FRAME_SIZE_PX, FRAME_SIZE_PX, 3)


def check_render_mode(render_mode, backend: str) -> str | None:
    """``render_mode`` if a view on ``backend`` can do it; ``ValueError`` naming the
    allowed modes otherwise (``None`` is always allowed: no rendering). ``"human"`` on a
    backend without a GUI of its own needs pygame
    (:class:`~carp_bench.extras.MissingExtraError` with the install hint otherwise)."""
    from carp_bench.world import backend_class

    allowed = render_modes(backend)
    if render_mode is not None and render_mode not in allowed:
        raise ValueError(f"render_mode={render_mode!r} is invalid for backend={backend!r}; "
                         f"allowed: {[None] + allowed}")
    if render_mode == "human" and not backend_class(backend).supports_gui:
        from carp_bench.extras import require_extras

        require_extras("human", for_what=f"render_mode='human' on backend={backend!r} (a "
                                         "pygame window)", modules=("pygame",))
    return render_mode


def human_window(render_mode, backend: str, title: str) -> "RingWindow | None":
    """The window a view draws its frames in: a :class:`RingWindow` for
    ``render_mode="human"`` on a backend without a GUI of its own, else None (no
    rendering, ``rgb_array``, or the simulator's GUI shows the ring)."""
    from carp_bench.world import backend_class

    if render_mode != "human" or backend_class(backend).supports_gui:
        return None
    return RingWindow(title)


class LiveView:
    """What a view mixes in for ``render_mode="human"``: ``self._window`` (set from
    :func:`human_window` in its constructor), redrawn by :meth:`_draw` with ring 0's
    picture (``self.core.frame(0)``) after ``reset()`` and each ``step()``."""

    _window: "RingWindow | None" = None

    def _draw(self) -> None:
        if self._window is not None:
            self._window.show(self.core.frame(0))

    def _close_window(self) -> None:
        if self._window is not None:
            self._window.close()


#: SDL's video drivers that draw into memory, not onto a screen.
_HEADLESS = ("offscreen", "dummy")


class RingWindow:
    """A pygame window showing a view's ``rgb_array`` pictures, each pixel ``scale`` x
    ``scale`` screen pixels (nearest neighbour: the legend's letters stay sharp).

    It opens at the first :meth:`show` (a view made only to read its metadata opens
    none) and closes with :meth:`close`. pygame has one display per process: a second
    window open at once draws into the same one. ``RuntimeError`` from :meth:`show` where
    no display can be opened (it says how to get one).
    """

    def __init__(self, title: str = "carp-bench", scale: int = 3) -> None:
        if isinstance(scale, bool) or not isinstance(scale, int) or scale < 1:
            raise ValueError(f"scale={scale!r} is invalid; allowed: an int >= 1")
        self.title = str(title)
        self.scale = scale
        self._screen = None

    @property
    def is_open(self) -> bool:
        return self._screen is not None

    def show(self, frame: np.ndarray) -> None:
        """Draw ``frame`` (``(H, W, 3)`` ``uint8``) and handle the window's events (so
        the desktop does not take it for hung)."""
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame

        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"frame of shape {frame.shape} and dtype {frame.dtype} is "
                             "invalid; allowed: (H, W, 3) uint8")
        size = (frame.shape[1] * self.scale, frame.shape[0] * self.scale)
        if self._screen is None or self._screen.get_size() != size:
            try:
                pygame.display.init()
                screen = pygame.display.set_mode(size)
                problem = None
            except pygame.error as err:
                problem = str(err)
            # without a display SDL falls back to drawing into memory: refuse that unless
            # asked for (SDL_VIDEODRIVER=dummy or offscreen), or nobody would see a thing
            driver = pygame.display.get_driver() if pygame.display.get_init() else None
            if problem is None and driver in _HEADLESS and os.environ.get(
                    "SDL_VIDEODRIVER") != driver:
                problem = f"SDL found no display and chose its {driver!r} driver"
            if problem is not None:
                pygame.display.quit()
                raise RuntimeError(
                    f"render_mode='human' could not open a window ({problem}): it needs a "
                    "display ($DISPLAY; e.g. run under xvfb-run), or SDL_VIDEODRIVER=dummy "
                    "to draw into none")
            self._screen = screen
            pygame.display.set_caption(self.title)
        pygame.event.pump()
        image = pygame.surfarray.make_surface(np.ascontiguousarray(frame.swapaxes(0, 1)))
        pygame.transform.scale(image, size, self._screen)
        pygame.display.flip()

    def close(self) -> None:
        """Close the window (idempotent)."""
        if self._screen is not None:
            import pygame

            self._screen = None
            pygame.display.quit()


def ring_frame(positions_m, ring_length_m: float, advised=(), speeds_mps=None,
               max_speed_mps: float = 35.0, size_px: int = FRAME_SIZE_PX, lanes=None,
               num_lanes: int = 1, merge_lane_m=None, legend: bool = True) -> np.ndarray:
    """A top-down picture of one ring.

    Args:
        positions_m: the vehicles' positions along the ring, shape ``(N,)`` [m]; position
            0 is at the top and the traffic goes clockwise.
        ring_length_m: the ring's length [m].
        advised: indices of the advised vehicles (drawn larger, black with a yellow ring).
        speeds_mps: the vehicles' speeds ``(N,)`` [m/s], which colour the dots (None: all
            drawn as at half the speed limit).
        max_speed_mps: the speed drawn in the fastest colour [m/s].
        size_px: the image's width and height [px], at least 32.
        lanes: each vehicle's lane ``(N,)`` (None: all in lane 0); lane 0 is the outer
            circle, each further lane a circle further in.
        num_lanes: the road's lanes (circles drawn).
        merge_lane_m: ``(start, end)`` [m] of a merge lane (the last lane, drawn on that
            arc only), or None.
        legend: draw the legend inside the ring (from ``size_px`` 128 up): "speed [m/s]"
            over a bar of the dot colours from 0 to ``max_speed_mps``, and the advised
            vehicles' mark.

    Returns:
        An ``(size_px, size_px, 3)`` ``uint8`` RGB image.
    """
    if isinstance(size_px, bool) or not isinstance(size_px, (int, np.integer)) or size_px < 32:
        raise ValueError(f"size_px={size_px!r} is invalid; allowed: an int >= 32")
    if not ring_length_m > 0:
        raise ValueError(f"ring_length_m={ring_length_m!r} is invalid; allowed: a length > 0 m")
    x = np.asarray(positions_m, dtype=float).reshape(-1)
    v = (np.full_like(x, 0.5 * max_speed_mps) if speeds_mps is None
         else np.asarray(speeds_mps, dtype=float).reshape(-1))
    size = int(size_px)
    img = np.empty((size, size, 3), dtype=np.uint8)
    img[:] = _BACKGROUND
    centre = (size - 1) / 2.0
    lane_px = size / 32
    rows, cols = np.mgrid[0:size, 0:size]
    dist = np.hypot(rows - centre, cols - centre)
    along = np.mod(np.arctan2(cols - centre, centre - rows), 2 * np.pi) / (2 * np.pi) * ring_length_m
    for lane in range(num_lanes):
        road = np.abs(dist - (0.40 * size - lane * lane_px)) <= max(1.0, size / 128)
        if merge_lane_m is not None and lane == num_lanes - 1:
            road &= (along >= merge_lane_m[0]) & (along < merge_lane_m[1])
        img[road] = _ROAD
    lane_of = np.zeros(len(x)) if lanes is None else np.asarray(lanes, dtype=float).reshape(-1)
    radius = 0.40 * size - lane_of * lane_px
    angle = 2.0 * np.pi * np.mod(x, ring_length_m) / ring_length_m
    ys, xs = centre - radius * np.cos(angle), centre + radius * np.sin(angle)
    frac = np.clip(np.nan_to_num(v / max_speed_mps, nan=0.0), 0.0, 1.0)[:, None]
    colours = np.rint((1.0 - frac) * _SLOW + frac * _FAST).astype(np.uint8)
    dot = max(2.0, size / 80)
    advised = {int(i) for i in np.asarray(advised, dtype=int).reshape(-1)}
    for i in range(len(x)):
        if i not in advised:
            _disk(img, ys[i], xs[i], dot, colours[i])
    for i in sorted(advised):  # on top of the others
        _disk(img, ys[i], xs[i], 2.2 * dot, _HIGHLIGHT)
        _disk(img, ys[i], xs[i], 1.4 * dot, _ADVISED)
    if legend and size >= _LEGEND_MIN_PX:
        mask, colours = _legend(size, float(max_speed_mps))
        img[mask] = colours[mask]
    return img


#: The smallest :func:`ring_frame` that gets a legend [px].
_LEGEND_MIN_PX = 128
_TEXT = (60, 60, 60)

#: A 5 x 7 pixel font for the legend's characters ("#": ink).
_GLYPHS = {
    "0": (".###.", "#...#", "#..##", "#.#.#", "##..#", "#...#", ".###."),
    "1": ("..#..", ".##..", "..#..", "..#..", "..#..", "..#..", ".###."),
    "2": (".###.", "#...#", "....#", "...#.", "..#..", ".#...", "#####"),
    "3": ("#####", "...#.", "..#..", "...#.", "....#", "#...#", ".###."),
    "4": ("...#.", "..##.", ".#.#.", "#..#.", "#####", "...#.", "...#."),
    "5": ("#####", "#....", "####.", "....#", "....#", "#...#", ".###."),
    "6": ("..##.", ".#...", "#....", "####.", "#...#", "#...#", ".###."),
    "7": ("#####", "....#", "...#.", "..#..", ".#...", ".#...", ".#..."),
    "8": (".###.", "#...#", "#...#", ".###.", "#...#", "#...#", ".###."),
    "9": (".###.", "#...#", "#...#", ".####", "....#", "...#.", ".##.."),
    ".": (".....", ".....", ".....", ".....", ".....", ".##..", ".##.."),
    "-": (".....", ".....", ".....", "#####", ".....", ".....", "....."),
    "+": (".....", "..#..", "..#..", "#####", "..#..", "..#..", "....."),
    "[": (".###.", ".#...", ".#...", ".#...", ".#...", ".#...", ".###."),
    "]": (".###.", "...#.", "...#.", "...#.", "...#.", "...#.", ".###."),
    "/": (".....", "....#", "...#.", "..#..", ".#...", "#....", "....."),
    " ": (".....",) * 7,
    "a": (".....", ".....", ".###.", "....#", ".####", "#...#", ".####"),
    "d": ("....#", "....#", ".##.#", "#..##", "#...#", "#...#", ".####"),
    "e": (".....", ".....", ".###.", "#...#", "#####", "#....", ".###."),
    "i": ("..#..", ".....", ".##..", "..#..", "..#..", "..#..", ".###."),
    "m": (".....", ".....", "##.#.", "#.#.#", "#.#.#", "#...#", "#...#"),
    "p": (".....", ".....", "####.", "#...#", "####.", "#....", "#...."),
    "s": (".....", ".....", ".####", "#....", ".###.", "....#", "####."),
    "v": (".....", ".....", "#...#", "#...#", "#...#", ".#.#.", "..#.."),
}


def _text(mask: np.ndarray, colours: np.ndarray, text: str, centre_x: float, top: int,
          scale: int) -> None:
    """Write ``text`` (characters of :data:`_GLYPHS`) centred on ``centre_x`` [px]."""
    width = (6 * len(text) - 1) * scale
    left = int(round(centre_x - width / 2))
    for k, ch in enumerate(text):
        glyph = np.array([[c == "#" for c in row] for row in _GLYPHS[ch]])
        ink = np.kron(glyph, np.ones((scale, scale), dtype=bool))
        x0 = left + 6 * k * scale
        region = (slice(top, top + ink.shape[0]), slice(x0, x0 + ink.shape[1]))
        mask[region] |= ink
        colours[region][ink] = _TEXT


@functools.lru_cache(maxsize=8)
def _legend(size: int, max_speed_mps: float) -> tuple[np.ndarray, np.ndarray]:
    """The legend's pixels for a ``size`` x ``size`` frame: a mask and their colours,
    laid out inside the innermost lane's circle (made once per size and speed limit)."""
    mask = np.zeros((size, size), dtype=bool)
    colours = np.zeros((size, size, 3), dtype=np.uint8)
    scale = max(1, size // 256)
    centre = (size - 1) / 2.0
    line = 9 * scale  # a text line's height, with its gap [px]
    top = int(round(centre - 2.2 * line))
    _text(mask, colours, "speed [m/s]", centre, top, scale)
    bar_w, bar_h = 70 * scale, 6 * scale
    bar_left, bar_top = int(round(centre - bar_w / 2)), top + line
    frac = np.linspace(0.0, 1.0, bar_w)[:, None]
    mask[bar_top:bar_top + bar_h, bar_left:bar_left + bar_w] = True
    colours[bar_top:bar_top + bar_h, bar_left:bar_left + bar_w] = np.rint(
        (1.0 - frac) * _SLOW + frac * _FAST).astype(np.uint8)[None, :, :]
    numbers_top = bar_top + bar_h + 2 * scale
    _text(mask, colours, "0", bar_left + 2.5 * scale, numbers_top, scale)
    top_speed = f"{max_speed_mps:.3g}"
    _text(mask, colours, top_speed, bar_left + bar_w - (6 * len(top_speed) - 1) * scale / 2,
          numbers_top, scale)
    # the advised vehicles' mark (as drawn on the ring) and its word
    mark_y = numbers_top + int(1.8 * line)
    word = "advised"
    word_w = (6 * len(word) - 1) * scale
    dot = max(2.0, size / 80)
    mark_x = centre - (word_w + 6 * dot) / 2 + 2.2 * dot
    ring = np.zeros((size, size, 3), dtype=np.uint8)
    ring[:] = 255
    _disk(ring, mark_y, mark_x, 2.2 * dot, _HIGHLIGHT)
    _disk(ring, mark_y, mark_x, 1.4 * dot, _ADVISED)
    drawn = (ring != 255).any(axis=2)
    mask |= drawn
    colours[drawn] = ring[drawn]
    _text(mask, colours, word, mark_x + 2.2 * dot + 3 * scale + word_w / 2,
          mark_y - 3 * scale, scale)
    mask.setflags(write=False)
    colours.setflags(write=False)
    return mask, colours


def _disk(img: np.ndarray, y: float, x: float, r: float, colour) -> None:
    """Fill the disk of radius ``r`` [px] at ``(y, x)`` [px], clipped to the image."""
    h, w = img.shape[:2]
    top, bottom = max(0, int(np.floor(y - r))), min(h, int(np.ceil(y + r)) + 1)
    left, right = max(0, int(np.floor(x - r))), min(w, int(np.ceil(x + r)) + 1)
    if top >= bottom or left >= right:
        return
    yy, xx = np.mgrid[top:bottom, left:right]
    inside = (yy - y) ** 2 + (xx - x) ** 2 <= r * r
    img[top:bottom, left:right][inside] = colour
