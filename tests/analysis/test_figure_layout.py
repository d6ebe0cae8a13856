"""Figures that read at a glance: many panels on a grid, every model's colour its own, lines
that lie on one another still told apart, axes that do not draw noise as a swing, and single
seeds marked. Drawn from the committed quick export (one seed of everything)."""

from __future__ import annotations

import colorsys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from PIL import Image

from analysis import coin_strategy, recipe_win
from analysis.plotting import COLOR, GRID_COLUMNS, LINESTYLE, keep_span, new_figure
from analysis.source import ExportSource, use_source

QUICK = Path(__file__).resolve().parents[2] / "docs" / "results" / "quick" / "export"


def test_six_panels_are_two_rows_of_three_and_five_leave_the_last_cell_out():
    six = new_figure(6, height=3.0, sharey=True, columns=GRID_COLUMNS)
    assert [ax.get_subplotspec().rowspan.start for ax in six.axes] == [0, 0, 0, 1, 1, 1]
    assert six.get_size_inches() == pytest.approx((3.4 * 3, 6.0))
    five = new_figure(5, columns=GRID_COLUMNS)
    assert len(five.axes) == 5
    assert new_figure(3, columns=GRID_COLUMNS).get_size_inches()[1] == pytest.approx(3.2)


@pytest.mark.parametrize("module", [coin_strategy, recipe_win], ids=lambda m: m.NAME)
def test_the_six_panel_figures_read_at_page_width(module, tmp_path):
    with use_source(ExportSource(QUICK)):
        paths = module.draw(tmp_path)
    paths = paths.paths if hasattr(paths, "paths") else paths
    width, height = Image.open(next(p for p in paths if p.suffix == ".png")).size
    assert width <= 1600 and height >= 2 * 400, (width, height)  # was a 3060 x 450 strip


def test_every_model_has_a_colour_of_its_own_and_som_exact_is_no_green():
    colours = [to_rgb(c) for c in COLOR.values()]
    assert len(set(colours)) == len(colours)
    som, exact = (colorsys.rgb_to_hsv(*to_rgb(COLOR[m]))[0] for m in ("som", "som-exact"))
    apart = min(abs(som - exact), 1 - abs(som - exact))
    assert apart > 0.2, apart  # darkolivegreen beside tab:green: 0.11 of the hue circle
    assert LINESTYLE["som-exact"] != "-"


def test_coin_strategys_lines_that_may_coincide_differ_in_style_and_width():
    styles = {kind: (ls, lw) for kind, (_, _, ls, lw) in coin_strategy.KINDS.items()}
    assert styles["self"][0] != styles["other"][0]
    assert styles["self"][1] > styles["other"][1]  # the one below is the wider
    assert len({str(ls) for ls, _ in styles.values()}) == 3


def test_a_narrow_axis_is_widened_to_the_least_span_within_its_bounds():
    ax = new_figure(1).axes[0]
    ax.set_ylim(0.4775, 0.4925)  # Recipe's inference-steps panel, 1.5 points
    keep_span(ax, 0.2, 0.0, 1.0)
    low, high = ax.get_ylim()
    assert high - low == pytest.approx(0.2) and low < 0.4775 and high > 0.4925
    ax.set_ylim(0.0, 0.05)
    keep_span(ax, 0.2, 0.0, 1.0)
    assert ax.get_ylim() == pytest.approx((0.0, 0.2))  # within the bounds
    ax.set_ylim(0.0, 0.9)
    keep_span(ax, 0.2, 0.0, 1.0)
    assert ax.get_ylim() == pytest.approx((0.0, 0.9))  # wide already: left alone


def test_a_single_seeds_line_is_marked_and_a_bands_is_not():
    from analysis.plotting import draw_band
    from analysis.stats import RunCurve, band

    ax = new_figure(1).axes[0]
    steps = np.arange(1, 40) * 100.0
    one = [RunCurve("a", 0, steps, np.linspace(0, 1, 39))]
    two = one + [RunCurve("b", 1, steps, np.linspace(0, 0.9, 39))]
    draw_band(ax, band(one), "SOM", "tab:green")
    draw_band(ax, band(two), "NOM", "tab:red")
    single, several = ax.get_lines()
    assert single.get_marker() == "." and several.get_marker() in ("None", None, "")
