"""CF / mu / sigma and advice smoothness against hand-computed values."""

import math

import pytest

from carp_bench.scoring import advice_smoothness, congestion_factor, ego_metrics


def test_cf_mu_sigma_by_hand():
    speeds = [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]  # mean 5, population std 2
    m = ego_metrics(speeds)
    assert m["mu"] == pytest.approx(5.0)
    assert m["sigma"] == pytest.approx(2.0)
    assert m["cf"] == pytest.approx(5.0 - math.log10(2.0))
    assert m["sigma_floored"] is False


def test_sigma_floor_and_flag():
    m = ego_metrics([8.0] * 100)
    assert m["sigma"] == 0.0
    assert m["cf"] == pytest.approx(8.0 + 2.0)  # 8 - log10(0.01)
    assert m["sigma_floored"] is True
    assert congestion_factor(3.0, 0.1) == (pytest.approx(4.0), False)


def test_advice_smoothness():
    s = advice_smoothness([8.0, 8.0, 13.0, 12.0, float("nan"), 2.0])
    # changes over advised holds: 0, 5, 1, 10 -> mean 4, two jumps above 4 m/s
    assert s == {"advice_mean_abs_change_mps": pytest.approx(4.0), "advice_jumps": 2}
    assert advice_smoothness([float("nan")] * 3)["advice_jumps"] == 0


def test_empty_speeds_rejected():
    with pytest.raises(ValueError, match="speeds_mps is empty"):
        ego_metrics([])
