"""Render modes of the views, and a top-down picture of a ring drawn with numpy alone.

Every view renders ``"rgb_array"`` on every backend, one picture of ring 0 (the vector
env: one per ring) of the shape :func:`frame_shape` gives for the backend:

* where the backend's class has a ``frame_shape`` (``backend="highway"``: ``(150, 600,
  3)``), the backend's own picture, told the advised vehicles and the advice in force
  (:meth:`carp_bench.world.RingSimulation.render_frame`; on highway, highway-env's road
  and vehicle graphics following the advised vehicle, the advised vehicles green, the
  advice and its speed written at the top: :mod:`carp_bench.world.highway_graphics`);
* elsewhere :func:`ring_frame`, ``(256, 256, 3)``: the ring seen from above, each vehicle
  a dot on a circle (one circle a lane) (coloured by its speed, red at standstill to blue
  at the speed limit) and the advised vehicles larger, black with a yellow ring.

``"human"`` is the simulator's own live GUI and exists only on a backend whose class
``supports_gui``: sumo-gui on ``sumo``/``traci``, a pygame window of the same picture as
``rgb_array`` on ``highway`` (redrawn after every step). Both need a display
(``$DISPLAY``, e.g. under ``xvfb-run``; pygame also draws into none with
``SDL_VIDEODRIVER=dummy``). A view's ``metadata["render_modes"]`` is therefore set per instance
from its backend (:func:`render_modes`); the class-level metadata lists
every mode some backend has (:data:`ALL_RENDER_MODES`), so ``gymnasium.make`` passes
``render_mode="human"`` on to the view, which refuses it where the backend has no GUI.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ALL_RENDER_MODES", "render_modes", "check_render_mode", "ring_frame",
           "FRAME_SIZE_PX", "frame_shape"]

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
    """The render modes a view on ``backend`` can do: ``["rgb_array"]``, plus ``"human"``
    where the backend's class ``supports_gui``."""
    from carp_bench.world import backend_class

    return ["rgb_array"] + (["human"] if backend_class(backend).supports_gui else [])


def frame_shape(backend: str) -> tuple[int, int, int]:
    """``(height, width, 3)`` of a view's ``rgb_array`` picture on ``backend``: its class's
    ``frame_shape`` where it draws its own, else :func:`ring_frame`'s ``(256, 256, 3)``."""
    from carp_bench.world import backend_class

    own = backend_class(backend).frame_shape
    return tuple(own) if own is not None else (FRAME_SIZE_PX, FRAME_SIZE_PX, 3)


def check_render_mode(render_mode, backend: str) -> str | None:
    """``render_mode`` if a view on ``backend`` can do it; ``ValueError`` naming the
    allowed modes otherwise (``None`` is always allowed: no rendering)."""
    from carp_bench.world import gui_backends

    allowed = render_modes(backend)
    if render_mode is not None and render_mode not in allowed:
        hint = ""
        if render_mode == "human":
            hint = f"; 'human' is the simulator's GUI, on a backend with one: {gui_backends()}"
        raise ValueError(f"render_mode={render_mode!r} is invalid for backend={backend!r}; "
                         f"allowed: {[None] + allowed}{hint}")
    return render_mode


def ring_frame(positions_m, ring_length_m: float, advised=(), speeds_mps=None,
               max_speed_mps: float = 35.0, size_px: int = FRAME_SIZE_PX, lanes=None,
               num_lanes: int = 1, merge_lane_m=None) -> np.ndarray:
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
    return img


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
