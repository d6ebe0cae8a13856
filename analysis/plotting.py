"""Drawing the figures: the paper's colours and labels, panels, bands, yardstick lines, saving
PNG and PDF, and what a figure's ``draw`` returns (its paths, or :class:`Missing`).

Figures are drawn on matplotlib's Agg canvas without pyplot, so drawing needs no display and
leaves the caller's matplotlib backend alone. One layout holds for all: :data:`FIGURE_WIDTH`
wide, at most :data:`MAX_COLUMNS` panels to a row (:func:`grid`), text in :data:`RC`'s sizes
(:func:`styled`), so that a figure scaled to :data:`VIEW_PX` still reads; each model drawn in
its :data:`MODEL_STYLE` wherever it appears.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import wraps
from pathlib import Path
from typing import Any, TypeVar

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter

from analysis.runs import (
    EXACT,
    LABEL,
    MODELS,
    SCORE_KEY,
    model_curves,
    runs_of,
    scripted_pair,
    train_runs,
    yardsticks,
)
from analysis.stats import Band, RunCurve, band


@dataclass(frozen=True)
class Style:
    """How one line is drawn: colour, dashes, width and marker. ``phase`` (0 to 1) places
    the line's markers between those of the other lines of its set, so that lines lying on
    one another (five Door models all at 0.0) still each show their own markers."""

    color: str
    ls: Any = "-"
    lw: float = 1.6
    marker: str = "o"
    phase: float = 0.5


def _phased(styles: dict[str, Style]) -> dict[str, Style]:
    """``styles`` with their phases spread evenly over the set, in its order."""
    n = len(styles)
    return {
        key: Style(s.color, s.ls, s.lw, s.marker, (i + 0.5) / n)
        for i, (key, s) in enumerate(styles.items())
    }


MODEL_STYLE = _phased(
    {
        # the paper's colours (Figures 2 and 4 captions)
        "som": Style("tab:green", "-", 1.8, "o"),
        "tog": Style("tab:blue", (0, (6, 2)), 1.6, "s"),
        "nom": Style("tab:red", (0, (4, 1.5, 1, 1.5)), 1.6, "^"),
        "ipp": Style("m", (0, (1, 1.2)), 1.8, "D"),
        "spp": Style("tab:orange", (0, (7, 1.5, 1, 1.5, 1, 1.5)), 1.6, "v"),
        # not a green: beside SOM's it must read as another model
        EXACT: Style("tab:brown", (0, (3, 1.5)), 1.6, "P"),
    }
)
"""Each model's line wherever it is drawn: its colour, and its own dashes and marker, so
that a line under another still shows (in the other's gaps, and by its markers)."""
COLOR = {model: style.color for model, style in MODEL_STYLE.items()}

VIEW_PX = 690
"""The width MLflow's artifact view and GitHub scale a figure to."""
FIGURE_WIDTH = 6.4
"""Inches, every figure (960 pixels at 150 dpi)."""
MAX_COLUMNS = 2
"""Panels per row at most: three in a row of :data:`FIGURE_WIDTH` are too narrow for text
that reads at :data:`VIEW_PX`."""
SINGLE_HEIGHT = 4.2
"""Inches, a figure of one panel."""
ROW_HEIGHT = 2.6
"""Inches per row of a figure of several panels."""
FONT_PT = 9
"""The smallest text of a figure (ticks, legends, line labels), in points."""
CAP_HEIGHT = 0.73
"""DejaVu Sans' height of a capital or a digit, in ems."""
MIN_VIEW_PX = 9
"""The least height of a capital in a figure scaled to :data:`VIEW_PX`:
``FONT_PT / 72 * VIEW_PX / FIGURE_WIDTH * CAP_HEIGHT`` is 9.8 pixels."""
RC = {
    "font.size": FONT_PT,
    "xtick.labelsize": FONT_PT,
    "ytick.labelsize": FONT_PT,
    "legend.fontsize": FONT_PT,
    "legend.title_fontsize": FONT_PT,
    "legend.handlelength": 3.0,
    "axes.labelsize": 10,
    "axes.titlesize": 11,
    "figure.labelsize": 10,
}
"""The text sizes every figure is drawn with (:func:`styled`); the handles are long
enough to show each model's dashes."""

Draw = TypeVar("Draw", bound=Callable[..., Any])


def styled(draw: Draw) -> Draw:
    """``draw`` run under :data:`RC`: a figure's text is created in these sizes, and the
    caller's matplotlib settings are left as they were."""

    @wraps(draw)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with matplotlib.rc_context(RC):
            return draw(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


GAME_COLOR = {"coin": "tab:blue", "recipe": "tab:red", "door": "tab:green"}
GAME_TITLE = {"coin": "Coin", "recipe": "Recipe", "door": "Door"}
X_LABEL = "training episodes"
X_LABEL_RECIPE = "training episodes\n(adversarial game, after pre-training)"
"""On two lines: on one it ran into the neighbouring panel's tick labels."""
DEFAULT_OUT = Path("figures")
SCORE_LABEL = {
    "coin": "mean reward per episode",
    "recipe": "win fraction",
    "door": "success fraction",
}
"""The axis label of each game's score (:data:`analysis.runs.SCORE_KEY`)."""


# ----------------------------------------------------------------------------- results


@dataclass
class Missing:
    """A figure (or claim) that lacks runs: ``items`` say which, one line each, e.g.
    ``"coin: no finished runs of model spp"``. ``paths`` holds what could still be drawn
    from the runs that do exist (empty when nothing could be drawn)."""

    figure: str
    items: list[str]
    paths: list[Path] = field(default_factory=list)

    def __str__(self) -> str:
        drawn = "partly drawn" if self.paths else "not drawn"
        return f"{self.figure} ({drawn}): " + "; ".join(self.items)


DrawResult = list[Path] | Missing


def finish(figure: str, paths: list[Path], missing: list[str]) -> DrawResult:
    """``paths`` when nothing is missing, else a :class:`Missing` carrying them."""
    return Missing(figure, missing, paths) if missing else paths


def result_paths(result: DrawResult) -> list[Path]:
    return result.paths if isinstance(result, Missing) else list(result)


def result_missing(result: DrawResult) -> list[str]:
    return result.items if isinstance(result, Missing) else []


# ----------------------------------------------------------------------------- drawing


def grid(panels: int) -> tuple[int, int]:
    """``(rows, columns)`` of a figure of ``panels``: one column up to three panels (each as
    wide as the figure), :data:`MAX_COLUMNS` beyond; the same rule for every figure."""
    columns = 1 if panels <= 3 else MAX_COLUMNS
    return -(-panels // columns), columns


def new_figure(panels: int = 1, sharey: bool = False) -> Figure:
    """A figure of ``panels`` axes on :func:`grid`'s rows and columns, :data:`FIGURE_WIDTH`
    wide and :data:`ROW_HEIGHT` per row (:data:`SINGLE_HEIGHT` for one panel), drawn by the
    Agg canvas: no display, no pyplot, and the caller's matplotlib backend left alone.
    ``fig.axes`` runs row by row; the cells of the last row past ``panels`` are left out."""
    rows, columns = grid(panels)
    height = SINGLE_HEIGHT if panels == 1 else ROW_HEIGHT * rows
    fig = Figure(figsize=(FIGURE_WIDTH, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, columns, squeeze=False, sharey=sharey)
    for ax in axes.flat[panels:]:
        fig.delaxes(ax)
    return fig


MARKS = 7
"""Markers on each line, evenly spaced in x and shifted by the line's :attr:`Style.phase`."""
MARKER_SIZE = 4.5


def marker_props(style: Style, single: bool) -> dict[str, Any]:
    """The marker of ``style``: filled, or hollow for a single seed."""
    return {
        "marker": style.marker,
        "ms": MARKER_SIZE,
        "mec": style.color,
        "mfc": "white" if single else style.color,
        "mew": 1.2,
    }


def mark_positions(grid_x: np.ndarray, phase: float) -> np.ndarray:
    """:data:`MARKS` x positions over ``grid_x``'s range, at ``phase`` of each spacing."""
    lo, hi = float(grid_x[0]), float(grid_x[-1])
    if hi <= lo:
        return np.array([lo])
    return lo + (hi - lo) / MARKS * (np.arange(MARKS) + phase)


def seeds(n: int) -> str:
    return f"{n} seed{'s' if n != 1 else ''}"


def seed_range(counts: Sequence[int]) -> str:
    """``"2 seeds"``, or ``"1–3 seeds"`` where the lines of a panel differ."""
    lo, hi = min(counts), max(counts)
    return seeds(lo) if lo == hi else f"{lo}–{hi} seeds"


def draw_band(ax: Axes, b: Band, label: str | None, style: Style) -> int:
    """The mean line in ``style`` and a shaded ± std band; returns the number of seeds.
    The line's markers identify it (they are not its points): filled for a mean of several
    seeds, hollow for a single seed (no band: one run's noise). ``label`` None: no legend
    entry."""
    n = len(b.seeds)
    marks = marker_props(style, n == 1)
    ax.plot(
        b.grid,
        b.mean,
        color=style.color,
        lw=style.lw,
        ls=style.ls,
        label=label if label is not None else "_nolegend_",
        markevery=[],  # the legend shows the marker; the line's own are placed below
        **marks,
    )
    xs = mark_positions(b.grid, style.phase)
    ax.plot(xs, np.interp(xs, b.grid, b.mean), ls="none", zorder=2.5, **marks)
    if n > 1:
        ax.fill_between(b.grid, b.mean - b.std, b.mean + b.std, color=style.color, alpha=0.2, lw=0)
    return n


def legend_entry(style: Style, label: str, single: bool = False) -> tuple[Line2D, str]:
    """A legend handle drawn like a line of ``style``."""
    line = Line2D([], [], color=style.color, lw=style.lw, ls=style.ls)
    line.set(**marker_props(style, single))
    return line, label


HOLLOW = "hollow marker: one seed"


def hollow_entry() -> tuple[Line2D, str]:
    """The legend's note that a hollow marker is a single seed."""
    return legend_entry(Style("0.3", "none"), HOLLOW, single=True)


def _rows_to_columns(entries: Sequence[Any], columns: int) -> list[list[Any]]:
    """``entries`` laid out row by row in ``columns``: the entries of each column."""
    return [list(entries[j::columns]) for j in range(columns)]


def figure_legend(fig: Figure, entries: Sequence[tuple[Any, str]], where: str = "upper") -> None:
    """One legend for all of ``fig``'s panels, above them (``where`` "upper") or below
    (``"lower"``): labels said once, covering no line. Its entries run row by row, in as
    many columns as fit in :data:`FIGURE_WIDTH` (a column as wide as its longest label)."""
    if not entries:
        return
    em = FONT_PT / 72  # inches
    handle = (RC["legend.handlelength"] + 0.8 + 2.0) * em

    def width(columns: int) -> float:
        cells = _rows_to_columns([len(label) for _, label in entries], columns)
        return sum(handle + 0.6 * em * max(column) for column in cells)

    columns = next(c for c in range(len(entries), 0, -1) if c == 1 or width(c) <= FIGURE_WIDTH)
    # matplotlib fills a legend column by column: handed the rows' entries column by column
    by_column = [e for column in _rows_to_columns(entries, columns) for e in column]
    handles, labels = zip(*by_column, strict=True)
    fig.legend(handles, labels, loc=f"outside {where} center", ncol=columns, frameon=False)


BOUND_LINES = {
    "recipe": (("oracle", "greedy-own"), ("oracle", "single-first"), ("oracle", "doubled-first")),
    "door": (("by-position", "by-position"),),
}
"""The scripted bounds (issue #29, not the paper's) drawn on the Recipe and Door figures: the
oracle, told the other's recipe, against each opponent not told it; the Door pair told
nothing of the other's goal. The report's bounds section gives them all."""


def bound_lines(game: str) -> dict[str, float]:
    """``{label: value}`` of ``game``'s :data:`BOUND_LINES` that have runs
    (:func:`analysis.runs.scripted_pair`). A bound without runs is left out and not reported
    missing by the figure (it is not the paper's; the report says what is missing)."""
    out = {}
    for a, b in BOUND_LINES.get(game, ()):
        value = scripted_pair(game, a, b)
        if value is not None:
            out[a if a == b else f"{a} vs {b}"] = value
    return out


BOUND_COLOR = "tab:cyan"
"""The scripted bounds' lines (issue #29, not the paper's): a colour no model has, so that
they read apart from the paper's yardsticks (grey)."""
LABEL_GAP = 0.045
"""Two line labels closer than this fraction of the panel's y-range are moved apart."""


YARDSTICK_STYLES = ("--", "-.", ":", (0, (5, 1)))
BOUND_STYLES = (":", (0, (1, 2.5)), (0, (4, 1, 1, 1, 1, 1)))


def draw_yardsticks(
    ax: Axes,
    values: dict[str, float],
    bounds: dict[str, float] | None = None,
    labelled: bool = True,
) -> list[tuple[Line2D, str]]:
    """Horizontal lines: the paper's yardsticks (``values``) dashed grey, players at the
    same value (to two decimals) sharing one label; the bounds (``bounds``,
    :mod:`analysis.claims.bounds`; not the paper's) dotted in :data:`BOUND_COLOR`, named
    "bound: ...". Returns ``(line, label)`` per label, for a legend. ``labelled``: each label
    is also written at the right of its line, one that would overprint the one below it
    (closer than :data:`LABEL_GAP` of the y-range) moved up; a figure of many panels says
    them once in its legend instead."""
    groups: dict[str, list[str]] = {}
    first: dict[str, Line2D] = {}
    for i, (name, value) in enumerate(values.items()):
        ls = YARDSTICK_STYLES[i % len(YARDSTICK_STYLES)]
        line = ax.axhline(value, color="0.45", lw=1.0, ls=ls, zorder=1)
        shown = f"{value:.2f}"
        groups.setdefault(shown, []).append(LABEL.get(name, name))
        first.setdefault(shown, line)
    labels = [
        (float(shown), f"{' = '.join(names)} ({shown})", "0.35", first[shown])
        for shown, names in groups.items()
    ]
    for i, (name, value) in enumerate((bounds or {}).items()):
        ls = BOUND_STYLES[i % len(BOUND_STYLES)]
        line = ax.axhline(value, color=BOUND_COLOR, lw=1.2, ls=ls, zorder=1)
        labels.append((value, f"bound: {name} ({value:.2f})", BOUND_COLOR, line))
    if labelled:
        _label_lines(ax, [(value, text, color) for value, text, color, _ in labels])
    return [(line, text) for _, text, _, line in labels]


def _label_lines(ax: Axes, labels: list[tuple[float, str, str]]) -> None:
    """Writes each ``(value, text, colour)`` at the right of the panel by its line, on a
    pale ground."""
    bottom, top = ax.get_ylim()
    gap = LABEL_GAP * (top - bottom)
    # labels sit above their lines, moved up off the one below; those near the top of the
    # panel sit under their lines instead, moved down off the one above
    high = [label for label in labels if label[0] > top - gap]
    placed: list[tuple[float, str, str, bool]] = []
    limit = -float("inf")
    for value, text, color in sorted((x for x in labels if x not in high), key=lambda x: x[0]):
        limit = max(value, limit + gap)
        placed.append((limit, text, color, True))
    limit = float("inf")
    for value, text, color in sorted(high, key=lambda x: -x[0]):
        limit = min(value, limit - gap)
        placed.append((limit, text, color, False))
    for y, text, color, above in placed:
        ax.annotate(
            text,
            xy=(1.0, y),
            xycoords=("axes fraction", "data"),
            xytext=(-2, 2 if above else -2),
            textcoords="offset points",
            ha="right",
            va="bottom" if above else "top",
            color=color,
            # a model's line crossing the label leaves it readable
            bbox={"boxstyle": "square,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.75},
        )


def _episodes(x: float, _pos: Any = None) -> str:
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:g}{suffix}"
    return f"{x:g}"


def episode_axis(ax: Axes, label: str = X_LABEL) -> None:
    """x-axis in real units: training episodes, ticks like 500k, 2M."""
    ax.set_xlabel(label)
    ax.xaxis.set_major_formatter(FuncFormatter(_episodes))


def keep_span(ax: Axes, span: float, lo: float | None = None, hi: float | None = None) -> None:
    """Widens ``ax``'s y-range to at least ``span`` about its middle, within ``[lo, hi]``, so
    that points a noise apart (a win fraction of 0.48 against 0.49) do not fill the panel
    as if they were a swing."""
    bottom, top = ax.get_ylim()
    if top - bottom >= span:
        return
    middle = (bottom + top) / 2
    bottom, top = middle - span / 2, middle + span / 2
    if lo is not None and bottom < lo:
        bottom, top = lo, lo + span
    if hi is not None and top > hi:
        bottom, top = hi - span, hi
    ax.set_ylim(bottom, top)


def no_data(ax: Axes, text: str = "no runs") -> None:
    """An empty panel that says so (its x-axis keeps its label, loses its ticks)."""
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.5")
    ax.set_xticks([])


def save(fig: Figure, name: str, out_dir: Path | str = DEFAULT_OUT) -> list[Path]:
    """Writes ``<out_dir>/<name>.png`` (150 dpi) and ``.pdf`` (undated); returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{name}.png", out / f"{name}.pdf"]
    fig.savefig(paths[0], dpi=150)
    # the layout is solved once, for the PNG; the PDF keeps it (same inches, same points)
    fig.set_layout_engine("none")
    # no creation date: the same runs give the same bytes, so a committed PDF diffs clean
    fig.savefig(paths[1], metadata={"CreationDate": None})
    return paths


# ----------------------------------------------------------------------------- by model


MODEL_CURVES_YARDSTICKS = ("random", "greedy-own", "greedy-both")
"""The scripted players drawn beside the learned models in Figures 1 and 4 (the ones both
Coin and Door have)."""


def draw_model_curves(
    name: str,
    game: str,
    out_dir: Path | str,
    ylim: tuple[float, float] | None = None,
    bounds: dict[str, float] | None = None,
) -> DrawResult:
    """One panel: the game's score (:data:`analysis.runs.SCORE_KEY`, axis label
    :data:`SCORE_LABEL`) vs episodes for the five models, and SOM-exact where it ran (mean ±
    std over seeds, each in its :data:`MODEL_STYLE`), with :data:`MODEL_CURVES_YARDSTICKS`
    as dashed lines and ``bounds`` (``{label: value}``, not the paper's) as dotted ones
    (Figures 1 and 4)."""
    key = SCORE_KEY[game]
    runs = train_runs(game)
    exact = [EXACT] if not runs_of(runs, EXACT).empty else []  # never reported missing
    curves, missing = model_curves(runs, game, key, [*MODELS, *exact])
    ys, ys_missing = yardsticks(game, key, MODEL_CURVES_YARDSTICKS)
    missing += ys_missing
    if not curves and not ys:
        return Missing(name, missing)
    fig = new_figure(1)
    ax = fig.axes[0]
    for model, runs in curves.items():
        b = band(runs)
        draw_band(ax, b, f"{LABEL[model]} ({seeds(len(b.seeds))})", MODEL_STYLE[model])
    if ylim is not None:
        ax.set_ylim(*ylim)
    draw_yardsticks(ax, ys, bounds)
    episode_axis(ax)
    ax.set_ylabel(SCORE_LABEL[game])
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.set_title(GAME_TITLE[game])
    if curves:
        ax.legend(loc="upper left")
    else:  # only the yardsticks: say that the models' curves are missing, not flat
        ax.text(0.5, 0.5, "no runs of the models", transform=ax.transAxes, ha="center", color="0.5")
    return finish(name, save(fig, name, out_dir), missing)


# ----------------------------------------------------------------------------- panels of bands


@dataclass
class Line:
    """One band of a :class:`Panel`: its legend label and style, its curves (one per seed),
    and the line to report missing when there are none."""

    label: str
    style: Style
    curves: list[RunCurve]
    missing: str


@dataclass
class Panel:
    """One panel of :func:`draw_panels`: its title, its lines and its x-axis label, or (no
    runs at all) the line to report ``missing`` instead of lines."""

    title: str
    lines: list[Line] = field(default_factory=list)
    missing: str | None = None
    xlabel: str = X_LABEL


def draw_panels(
    name: str,
    panels: Sequence[Panel],
    ylabel: str,
    out_dir: Path | str,
    no_lines: str,
    legend: str = "figure",
    ylim: tuple[float, float] | None = None,
) -> DrawResult:
    """Panels sharing the y-axis on :func:`grid`'s rows and columns, each line a band
    (Figures 2 and 5). ``legend``: ``"figure"``, one legend above the panels for lines that
    are the same in each (Coin strategy's kinds of coin), with each panel's seeds in its
    title; ``"right"``, each panel's own legend right of it, seeds in the labels (for lines
    that differ by panel). A panel without runs says "no runs", one whose runs log none of
    its lines says ``no_lines``; what is missing is reported panel by panel, line by line.
    Nothing is saved when no panel has a line to draw."""
    fig = new_figure(len(panels), sharey=True)
    missing: list[str] = []
    entries: dict[str, tuple[Line2D, str]] = {}
    single = False
    drawn = 0
    for ax, panel in zip(fig.axes, panels, strict=True):
        ax.set_title(panel.title)
        episode_axis(ax, panel.xlabel)
        if panel.missing is not None:
            missing.append(panel.missing)
            no_data(ax)
            continue
        counts: list[int] = []
        for line in panel.lines:
            if not line.curves:
                missing.append(line.missing)
                continue
            b = band(line.curves)
            n = len(b.seeds)
            label = None if legend == "figure" else f"{line.label} ({seeds(n)})"
            draw_band(ax, b, label, line.style)
            entries.setdefault(line.label, legend_entry(line.style, line.label))
            single |= n == 1
            counts.append(n)
        drawn += bool(counts)
        if not counts:
            no_data(ax, no_lines)
        elif legend == "figure":
            ax.set_title(f"{panel.title} ({seed_range(counts)})")
        else:
            ax.legend(loc="center left", bbox_to_anchor=(1.02, 0.5))
    if not drawn:
        return Missing(name, missing)
    fig.supylabel(ylabel)
    if ylim is not None:
        fig.axes[0].set_ylim(*ylim)
    if legend == "figure":
        figure_legend(fig, [*entries.values(), *([hollow_entry()] if single else [])])
    return finish(name, save(fig, name, out_dir), missing)
