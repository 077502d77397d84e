"""The paper's advisory speedometer, drawn with pygame.

A round gauge with a needle and the current speed as a large number. When advice is in
force the advised range is a green band on the gauge, ``advice +- band_halfwidth_mps``,
with a red line at the advice itself; the number is green while the speed is inside the
band and white outside it (and white when there is no advice). The rule is the paper's
(its Fig. "speedometer"); the paper's band is "a 1 m/s area around the red line", read
here as +-1 m/s (``band_halfwidth_mps``, configurable).

Geometry is exposed (:meth:`Speedometer.point_at`, :attr:`Speedometer.number_rect`) so
that tests can check the colours at known pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from carp_bench.human.fonts import font

__all__ = ["Speedometer", "UNITS", "GREEN", "RED", "WHITE", "BAND_GREEN", "in_band"]

#: Display units: name -> (factor from m/s, label).
UNITS: dict[str, tuple[float, str]] = {"mps": (1.0, "m/s"), "kmh": (3.6, "km/h"),
                                       "mph": (2.2369362920544, "mph")}

BAND_GREEN = (0, 170, 60)  # the advised range on the gauge
RED = (230, 20, 20)  # the line at the advice
GREEN = (40, 230, 80)  # the speed number inside the band
WHITE = (255, 255, 255)  # the speed number outside the band
_FACE = (24, 26, 30)
_TRACK = (70, 74, 82)
_TICK = (200, 200, 200)
_NEEDLE = (235, 235, 235)

START_DEG = 225.0  # angle of speed 0 (math convention, counter-clockwise from +x)
SWEEP_DEG = 270.0  # the gauge sweeps clockwise over this angle to max_speed_mps


def in_band(speed_mps: float, advice_mps: float | None, band_halfwidth_mps: float) -> bool:
    """Whether the speed is inside the advised range (False without advice)."""
    if advice_mps is None or math.isnan(advice_mps):
        return False
    return abs(speed_mps - advice_mps) <= band_halfwidth_mps + 1e-9


@dataclass
class Speedometer:
    """A gauge of radius ``radius_px`` centred at ``center_px``, from 0 to ``max_speed_mps``."""

    center_px: tuple[int, int]
    radius_px: int = 150
    max_speed_mps: float = 35.0
    band_halfwidth_mps: float = 1.0
    units: str = "mph"

    def __post_init__(self) -> None:
        if self.units not in UNITS:
            raise ValueError(f"units={self.units!r} is invalid; allowed: {list(UNITS)}")
        if not self.band_halfwidth_mps > 0:
            raise ValueError(f"band_halfwidth_mps={self.band_halfwidth_mps!r} is invalid; "
                             "allowed: a number > 0")
        if not self.max_speed_mps > 0:
            raise ValueError(f"max_speed_mps={self.max_speed_mps!r} is invalid; allowed: > 0")
        self._layer = None

    # ------------------------------------------------------------------ geometry
    @property
    def band_inner_px(self) -> float:
        return self.radius_px * 0.74

    @property
    def band_outer_px(self) -> float:
        return self.radius_px * 0.93

    def angle_deg(self, speed_mps: float) -> float:
        """Gauge angle of a speed (clamped to the gauge's range)."""
        frac = min(max(speed_mps / self.max_speed_mps, 0.0), 1.0)
        return START_DEG - SWEEP_DEG * frac

    def point_at(self, speed_mps: float, radius_px: float) -> tuple[int, int]:
        """Pixel at ``radius_px`` from the centre along the angle of ``speed_mps``."""
        a = math.radians(self.angle_deg(speed_mps))
        cx, cy = self.center_px
        return (int(round(cx + radius_px * math.cos(a))), int(round(cy - radius_px * math.sin(a))))

    @property
    def number_rect(self):
        """Where the speed number is drawn (a ``pygame.Rect``)."""
        import pygame

        w, h = int(self.radius_px * 0.78), int(self.radius_px * 0.46)
        r = pygame.Rect(0, 0, w, h)
        r.center = (self.center_px[0], self.center_px[1] + int(self.radius_px * 0.02))
        return r

    def number_colour(self, speed_mps: float, advice_mps: float | None) -> tuple[int, int, int]:
        """Green inside the advised range, white outside it (the paper's rule)."""
        return GREEN if in_band(speed_mps, advice_mps, self.band_halfwidth_mps) else WHITE

    # ------------------------------------------------------------------ drawing
    def _font(self, size: int):
        return font(size, self.__dict__.setdefault("_fonts", {}))

    def _sector(self, surface, lo_mps: float, hi_mps: float, r_in: float, r_out: float,
                colour) -> None:
        import pygame

        a0, a1 = self.angle_deg(lo_mps), self.angle_deg(hi_mps)
        n = max(2, int(abs(a0 - a1) / 1.5) + 2)
        outer = [self._polar(a0 + (a1 - a0) * i / (n - 1), r_out) for i in range(n)]
        inner = [self._polar(a1 + (a0 - a1) * i / (n - 1), r_in) for i in range(n)]
        pygame.draw.polygon(surface, colour, outer + inner)

    def _polar(self, angle_deg: float, radius: float) -> tuple[float, float]:
        a = math.radians(angle_deg)
        return (self.center_px[0] + radius * math.cos(a), self.center_px[1] - radius * math.sin(a))

    def _static_layer(self):
        """Face, track, ticks and labels: drawn once, blitted every frame."""
        import pygame

        if getattr(self, "_layer", None) is None:
            factor, _ = UNITS[self.units]
            R = self.radius_px
            layer = pygame.Surface((2 * R + 2, 2 * R + 2), pygame.SRCALPHA)
            gauge = Speedometer((R + 1, R + 1), R, self.max_speed_mps, self.band_halfwidth_mps,
                                self.units)
            pygame.draw.circle(layer, _FACE, gauge.center_px, R)
            gauge._sector(layer, 0.0, self.max_speed_mps, self.band_inner_px,
                          self.band_outer_px, _TRACK)
            top = self.max_speed_mps * factor
            step = 10 if top <= 100 else 20  # ticks every 10 display units, labels every 20
            for i in range(int(top // step) + 1):
                s = i * step / factor
                long = i % 2 == 0
                pygame.draw.line(layer, _TICK, gauge.point_at(s, R * (0.60 if long else 0.66)),
                                 gauge.point_at(s, R * 0.71), 3 if long else 2)
                if long:
                    text = self._font(int(R * 0.16)).render(str(i * step), True, _TICK)
                    layer.blit(text, text.get_rect(center=gauge.point_at(s, R * 0.51)))
            self._layer = layer
        return self._layer

    def draw(self, surface, speed_mps: float, advice_mps: float | None) -> None:
        """Draw the gauge for this speed and advice (None or NaN: no advice)."""
        import pygame

        if advice_mps is not None and math.isnan(advice_mps):
            advice_mps = None
        factor, label = UNITS[self.units]
        R = self.radius_px
        surface.blit(self._static_layer(), (self.center_px[0] - R - 1, self.center_px[1] - R - 1))
        if advice_mps is not None:
            hw = self.band_halfwidth_mps
            self._sector(surface, max(advice_mps - hw, 0.0), min(advice_mps + hw,
                         self.max_speed_mps), self.band_inner_px, self.band_outer_px, BAND_GREEN)
        if advice_mps is not None:
            pygame.draw.line(surface, RED, self.point_at(advice_mps, self.band_inner_px - 4),
                             self.point_at(advice_mps, self.band_outer_px + 4), 5)
        # Needle: from the hub towards the rim, short of the number.
        pygame.draw.line(surface, _NEEDLE, self.point_at(speed_mps, R * 0.30),
                         self.point_at(speed_mps, R * 0.70), 4)
        colour = self.number_colour(speed_mps, advice_mps)
        box = self.number_rect
        pygame.draw.rect(surface, _FACE, box)
        number = self._font(int(R * 0.55)).render(f"{speed_mps * factor:.0f}", True, colour)
        surface.blit(number, number.get_rect(center=box.center))
        unit = self._font(int(R * 0.16)).render(label, True, _TICK)
        surface.blit(unit, unit.get_rect(center=(self.center_px[0], box.bottom + int(R * 0.1))))
