"""Final values and bands over seeds (analysis/stats.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis.stats import RunCurve, band, final_value


def test_final_value_is_the_mean_of_the_last_tenth_of_points():
    assert final_value([1.0, 2.0, 3.0]) == 3.0
    assert final_value(list(range(20))) == pytest.approx(18.5)
    assert final_value(list(range(11))) == pytest.approx(9.5)  # ceil(1.1) = 2 points
    assert math.isnan(final_value([]))


def test_band_aligns_seeds_on_the_episodes_all_of_them_cover():
    a = RunCurve("a", 0, np.array([0.0, 10, 20, 30]), np.array([0.0, 1, 2, 3]))
    b = RunCurve("b", 1, np.array([5.0, 15, 25]), np.array([2.0, 4, 6]))
    got = band([a, b])
    assert got.grid.tolist() == [5, 10, 15, 20, 25]
    a_on_grid = np.array([0.5, 1, 1.5, 2, 2.5])
    b_on_grid = np.array([2, 3, 4, 5, 6])
    assert got.mean == pytest.approx((a_on_grid + b_on_grid) / 2)
    assert got.std == pytest.approx(np.std([a_on_grid, b_on_grid], axis=0, ddof=1))
    single = band([a])
    assert single.std.tolist() == [0, 0, 0, 0] and single.seeds == [0]
