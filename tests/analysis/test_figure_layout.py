"""Figures that read at a glance: at most two panels to a row and text that reads when a
viewer scales the figure to 690 pixels, every model's line its own, lines that lie on one
another still told apart, labels said once, axes that do not draw noise as a swing, and
single seeds marked. Drawn from the committed quick export (one seed of everything)."""

from __future__ import annotations

import colorsys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.text import Text

from analysis import FIGURES, coin_strategy, inference_steps
from analysis.plotting import (
    CAP_HEIGHT,
    COLOR,
    FIGURE_WIDTH,
    MAX_COLUMNS,
    MIN_VIEW_PX,
    MODEL_STYLE,
    VIEW_PX,
    draw_band,
    grid,
    keep_span,
    new_figure,
)
from analysis.runs import snapshot
from analysis.source import ExportSource, use_source
from analysis.stats import RunCurve, band

QUICK = Path(__file__).resolve().parents[2] / "docs" / "results" / "quick" / "export"


@pytest.fixture(scope="module")
def drawn(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Figure]:
    """Every figure as drawn from the quick export, caught as it is saved."""
    caught: dict[str, Figure] = {}
    savefig = Figure.savefig

    def catch(fig: Figure, fname, *args, **kwargs):
        caught.setdefault(Path(fname).stem, fig)
        return savefig(fig, fname, *args, **kwargs)

    out = tmp_path_factory.mktemp("figures")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Figure, "savefig", catch)
        with use_source(ExportSource(QUICK)), snapshot():
            for module in FIGURES.values():
                module.draw(out)
    return caught


def test_the_grid_is_at_most_two_panels_wide_and_one_panel_is_one_wide():
    assert [grid(n) for n in (1, 2, 3, 5, 6)] == [(1, 1), (2, 1), (3, 1), (3, 2), (3, 2)]
    six = new_figure(6, sharey=True)
    assert [ax.get_subplotspec().rowspan.start for ax in six.axes] == [0, 0, 1, 1, 2, 2]
    assert len(new_figure(5).axes) == 5
    assert new_figure(3).get_size_inches()[0] == new_figure(1).get_size_inches()[0]


def test_every_figure_is_drawn_and_its_text_reads_at_the_viewers_width(drawn):
    assert set(drawn) == set(FIGURES)
    for name, fig in drawn.items():
        width = fig.get_size_inches()[0]
        assert width == pytest.approx(FIGURE_WIDTH), name
        columns = {ax.get_subplotspec().colspan.start for ax in fig.axes if ax.get_subplotspec()}
        assert len(columns) <= MAX_COLUMNS, name
        texts = [
            t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()
        ]  # tick labels, legends, titles, line labels
        smallest = min(t.get_fontsize() for t in texts)
        cap_px = smallest / 72 * VIEW_PX / width * CAP_HEIGHT
        assert cap_px >= MIN_VIEW_PX, (name, smallest, cap_px)


def test_every_model_has_a_colour_dashes_and_marker_of_its_own_and_som_exact_is_no_green():
    colours = [to_rgb(c) for c in COLOR.values()]
    assert len(set(colours)) == len(colours)
    som, exact = (colorsys.rgb_to_hsv(*to_rgb(COLOR[m]))[0] for m in ("som", "som-exact"))
    apart = min(abs(som - exact), 1 - abs(som - exact))
    assert apart > 0.2, apart  # darkolivegreen beside tab:green: 0.11 of the hue circle
    styles = list(MODEL_STYLE.values())
    for field in ("ls", "marker", "phase"):
        assert len({str(getattr(s, field)) for s in styles}) == len(styles), field


def test_door_models_all_at_zero_each_show_their_own_markers(drawn):
    """Quick's five Door models lie at 0.0 on one another: their markers sit apart."""
    (ax,) = drawn["door_success"].axes
    marks = [line for line in ax.get_lines() if line.get_linestyle() == "None"]
    assert len(marks) == 5
    xs = [set(np.round(line.get_xdata(), 6)) for line in marks]
    assert all(not (a & b) for i, a in enumerate(xs) for b in xs[i + 1 :])
    assert len({line.get_color() for line in marks}) == 5


def test_coin_strategys_lines_that_may_coincide_differ_in_style_width_and_markers():
    styles = {kind: style for kind, (_, style) in coin_strategy.KINDS.items()}
    assert styles["self"].ls != styles["other"].ls
    assert styles["self"].lw > styles["other"].lw  # the one below is the wider
    assert len({str(s.ls) for s in styles.values()}) == 3
    assert len({s.phase for s in styles.values()}) == 3


def test_recipes_yardsticks_are_named_once_in_a_legend_off_the_panels(drawn):
    fig = drawn["recipe_win"]
    for ax in fig.axes:
        assert not any(name in t.get_text() for t in ax.texts for name in ("random", "greedy"))
        assert ax.get_legend() is None
    labels = [t.get_text() for legend in fig.legends for t in legend.get_texts()]
    assert sum(label.startswith("random (") for label in labels) == 1
    assert sum(label.startswith("greedy-own (") for label in labels) == 1
    assert {"SOM", "TOG", "NOM", "IPP", "SPP"} <= set(labels)
    renderer = fig.canvas.get_renderer()
    for legend in fig.legends:
        box = legend.get_window_extent(renderer)
        assert not any(box.overlaps(ax.get_window_extent(renderer)) for ax in fig.axes)


def test_the_inference_steps_score_axes_span_at_least_their_least_span(drawn):
    fig = drawn["inference_steps"]
    left = [ax for ax in fig.axes if ax.get_ylabel() and ax.yaxis.get_label_position() == "left"]
    assert len(left) == 3
    for ax, game in zip(left, ("coin", "recipe", "door"), strict=True):
        low, high = ax.get_ylim()
        assert high - low >= inference_steps.MIN_SPAN[game] - 1e-9, game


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


def test_a_single_seeds_markers_are_hollow_and_a_bands_are_filled():
    ax = new_figure(1).axes[0]
    steps = np.arange(1, 40) * 100.0
    one = [RunCurve("a", 0, steps, np.linspace(0, 1, 39))]
    two = one + [RunCurve("b", 1, steps, np.linspace(0, 0.9, 39))]
    assert draw_band(ax, band(one), "SOM", MODEL_STYLE["som"]) == 1
    assert draw_band(ax, band(two), "NOM", MODEL_STYLE["nom"]) == 2
    single, several = [line for line in ax.get_lines() if line.get_linestyle() == "None"]
    assert single.get_markerfacecolor() == "white"
    assert to_rgb(several.get_markerfacecolor()) == to_rgb(COLOR["nom"])
    assert len(ax.collections) == 1  # the band of the two seeds only
    assert [t.get_text() for t in ax.legend().get_texts()] == ["SOM", "NOM"]
