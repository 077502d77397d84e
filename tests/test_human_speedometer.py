"""The speedometer follows the paper's colour rule (checked on pixels)."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest

pygame = pytest.importorskip("pygame")

from carp_bench.human.speedometer import BAND_GREEN, GREEN, RED, WHITE, Speedometer, in_band


@pytest.fixture
def surface():
    pygame.display.init()
    pygame.font.init()
    return pygame.Surface((500, 500))


def _draw(surface, speed, advice, hw=1.0):
    gauge = Speedometer(center_px=(250, 250), radius_px=200, max_speed_mps=35.0,
                        band_halfwidth_mps=hw, units="mph")
    surface.fill((0, 0, 0))
    gauge.draw(surface, speed, advice)
    return gauge


def _ring_pixel(surface, gauge, speed):
    r = (gauge.band_inner_px + gauge.band_outer_px) / 2
    return tuple(surface.get_at(gauge.point_at(speed, r)))[:3]


def _number_colours(surface, gauge):
    box = gauge.number_rect
    colours = {}
    for x in range(box.left, box.right):
        for y in range(box.top, box.bottom):
            c = tuple(surface.get_at((x, y)))[:3]
            colours[c] = colours.get(c, 0) + 1
    return colours


@pytest.mark.parametrize("advice", [3.0, 8.0, 14.5])
def test_band_is_green_around_the_advice_and_the_line_is_red(surface, advice):
    gauge = _draw(surface, speed=advice + 5, advice=advice)
    assert _ring_pixel(surface, gauge, advice) == RED
    for inside in (advice - 0.7, advice + 0.7):
        assert _ring_pixel(surface, gauge, inside) == BAND_GREEN
    for outside in (advice - 1.6, advice + 1.6):
        assert _ring_pixel(surface, gauge, outside) not in (BAND_GREEN, RED)


def test_band_width_follows_the_halfwidth(surface):
    gauge = _draw(surface, speed=0.0, advice=10.0, hw=2.0)
    assert _ring_pixel(surface, gauge, 11.7) == BAND_GREEN
    gauge = _draw(surface, speed=0.0, advice=10.0, hw=0.5)
    assert _ring_pixel(surface, gauge, 11.0) != BAND_GREEN


@pytest.mark.parametrize("speed,advice,expected", [
    (8.0, 8.0, GREEN), (8.9, 8.0, GREEN), (7.1, 8.0, GREEN),
    (9.5, 8.0, WHITE), (5.0, 8.0, WHITE), (8.0, None, WHITE)])
def test_speed_number_is_green_inside_the_band_and_white_outside(surface, speed, advice, expected):
    gauge = _draw(surface, speed, advice)
    colours = _number_colours(surface, gauge)
    other = WHITE if expected == GREEN else GREEN
    assert colours.get(expected, 0) > 50  # the glyphs' solid strokes
    assert colours.get(other, 0) == 0


def test_no_advice_draws_no_band_and_no_line(surface):
    gauge = _draw(surface, 6.0, None)
    for s in [x * 0.5 for x in range(0, 71)]:
        assert _ring_pixel(surface, gauge, s) not in (BAND_GREEN, RED)


def test_in_band_rule_and_bad_units():
    assert in_band(9.0, 8.0, 1.0) and not in_band(9.01, 8.0, 1.0)
    assert not in_band(8.0, None, 1.0) and not in_band(8.0, float("nan"), 1.0)
    with pytest.raises(ValueError, match=r"units='knots' is invalid; allowed: \['mps', 'kmh', 'mph'\]"):
        Speedometer(center_px=(0, 0), units="knots")
