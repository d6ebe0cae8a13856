"""Drawing the figures: the paper's colours and labels, panels, bands, yardstick lines, saving
PNG and PDF, and what a figure's ``draw`` returns (its paths, or :class:`Missing`).

Figures are drawn on matplotlib's Agg canvas without pyplot, so drawing needs no display and
leaves the caller's matplotlib backend alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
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

# the paper's colours (Figures 2 and 4 captions)
COLOR = {
    "som": "tab:green",
    "tog": "tab:blue",
    "nom": "tab:red",
    "ipp": "m",
    "spp": "tab:orange",
    "som-exact": "tab:brown",  # not a green: beside SOM's it must read as another model
}
LINESTYLE = {"som-exact": "--"}
"""Models drawn dashed wherever their band is drawn: SOM-exact, so that it reads as a
yardstick of SOM's inference even where its line lies on SOM's."""
GRID_COLUMNS = 3
"""Panels per row of a figure of many (Figures 2, 3, 5): six panels in one row were 3060
pixels wide, unreadable at page width; two rows of three read at a glance."""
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


def new_figure(
    panels: int = 1,
    width: float | None = None,
    height: float = 3.2,
    sharey: bool = False,
    columns: int | None = None,
) -> Figure:
    """A figure of ``panels`` axes, ``columns`` to a row (default: all in one row, the
    paper's layout), ``height`` inches per row, drawn by the Agg canvas: no display, no
    pyplot, and the caller's matplotlib backend left alone. ``fig.axes`` runs row by row;
    the cells of the last row past ``panels`` are left out."""
    columns = min(columns or panels, panels)
    rows = -(-panels // columns)
    width = width or (5.5 if panels == 1 else 3.4 * columns)
    fig = Figure(figsize=(width, height * rows), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(rows, columns, squeeze=False, sharey=sharey)
    for ax in grid.flat[panels:]:
        fig.delaxes(ax)
    return fig


def first_in_row(fig: Figure, ax: Axes) -> bool:
    """Whether ``ax`` starts a row of ``fig``'s grid (where its y-axis label goes)."""
    spec = ax.get_subplotspec()
    return spec is None or spec.colspan.start == 0


def draw_band(ax: Axes, b: Band, label: str, color: str, ls: Any = "-", lw: float = 1.5) -> None:
    """The mean line and a shaded ± std band; the legend label says how many seeds, and a
    single seed's line is marked (dots at its points: no band, one run's noise)."""
    n = len(b.seeds)
    text = f"{label} ({n} seed{'s' if n != 1 else ''})"
    marks = {"marker": ".", "markevery": max(1, len(b.grid) // 12), "ms": 4} if n == 1 else {}
    ax.plot(b.grid, b.mean, color=color, lw=lw, ls=ls, label=text, **marks)
    if n > 1:
        ax.fill_between(b.grid, b.mean - b.std, b.mean + b.std, color=color, alpha=0.2, lw=0)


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


def draw_yardsticks(
    ax: Axes, values: dict[str, float], bounds: dict[str, float] | None = None
) -> None:
    """Horizontal lines, each labelled at the right: the paper's yardsticks (``values``)
    dashed grey, players at the same value (to two decimals) sharing one label; the bounds
    (``bounds``, :mod:`analysis.claims.bounds`; not the paper's) dotted in
    :data:`BOUND_COLOR`, named "bound: ...". A label that would overprint the one below it
    (closer than :data:`LABEL_GAP` of the y-range) is moved up."""
    styles = ("--", "-.", ":", (0, (5, 1)))
    groups: dict[str, list[str]] = {}
    for i, (name, value) in enumerate(values.items()):
        ax.axhline(value, color="0.45", lw=1.0, ls=styles[i % len(styles)], zorder=1)
        groups.setdefault(f"{value:.2f}", []).append(LABEL.get(name, name))
    labels = [
        (float(shown), f"{' = '.join(names)} ({shown})", "0.35") for shown, names in groups.items()
    ]
    for name, value in (bounds or {}).items():
        ax.axhline(value, color=BOUND_COLOR, lw=1.2, ls=":", zorder=1)
        labels.append((value, f"bound: {name} ({value:.2f})", BOUND_COLOR))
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
            fontsize=7,
            color=color,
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
    std over seeds), with :data:`MODEL_CURVES_YARDSTICKS` as dashed lines and ``bounds``
    (``{label: value}``, not the paper's) as dotted ones (Figures 1 and 4)."""
    key = SCORE_KEY[game]
    runs = train_runs(game)
    exact = [EXACT] if not runs_of(runs, EXACT).empty else []  # never reported missing
    curves, missing = model_curves(runs, game, key, [*MODELS, *exact])
    ys, ys_missing = yardsticks(game, key, MODEL_CURVES_YARDSTICKS)
    missing += ys_missing
    if not curves and not ys:
        return Missing(name, missing)
    fig = new_figure(1, width=6.0, height=4.0)
    ax = fig.axes[0]
    for model, runs in curves.items():
        draw_band(ax, band(runs), LABEL[model], COLOR[model], LINESTYLE.get(model, "-"))
    if ylim is not None:
        ax.set_ylim(*ylim)
    draw_yardsticks(ax, ys, bounds)
    episode_axis(ax)
    ax.set_ylabel(SCORE_LABEL[game])
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.set_title(GAME_TITLE[game])
    if curves:
        ax.legend(fontsize=8, loc="upper left")
    else:  # only the yardsticks: say that the models' curves are missing, not flat
        ax.text(0.5, 0.5, "no runs of the models", transform=ax.transAxes, ha="center", color="0.5")
    return finish(name, save(fig, name, out_dir), missing)


# ----------------------------------------------------------------------------- panels of bands


@dataclass
class Line:
    """One band of a :class:`Panel`: its legend label and colour, its curves (one per seed),
    and the line to report missing when there are none."""

    label: str
    color: str
    curves: list[RunCurve]
    missing: str
    ls: Any = "-"
    lw: float = 1.5
    """Line style and width: lines that may lie on one another (Coin strategy's Self and
    Other of a model that takes every coin) differ in both, so the one below still shows."""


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
    legend_loc: str,
    no_lines: str,
    ylim: tuple[float, float] | None = None,
) -> DrawResult:
    """Panels sharing the y-axis, :data:`GRID_COLUMNS` to a row, each line a band (Figures 2
    and 5). A panel without runs says "no runs", one whose runs log none of its lines says
    ``no_lines``; what is missing is reported panel by panel, line by line. Nothing is saved
    when no panel has a line to draw."""
    fig = new_figure(len(panels), height=3.0, sharey=True, columns=GRID_COLUMNS)
    missing: list[str] = []
    drawn = 0
    for ax, panel in zip(fig.axes, panels, strict=True):
        ax.set_title(panel.title)
        episode_axis(ax, panel.xlabel)
        if panel.missing is not None:
            missing.append(panel.missing)
            no_data(ax)
            continue
        found = False
        for line in panel.lines:
            if not line.curves:
                missing.append(line.missing)
                continue
            draw_band(ax, band(line.curves), line.label, line.color, line.ls, line.lw)
            found = True
        drawn += found
        if found:
            ax.legend(fontsize=7, loc=legend_loc)
        else:
            no_data(ax, no_lines)
    if not drawn:
        return Missing(name, missing)
    for ax in fig.axes:
        if first_in_row(fig, ax):
            ax.set_ylabel(ylabel)
    if ylim is not None:
        fig.axes[0].set_ylim(*ylim)
    return finish(name, save(fig, name, out_dir), missing)
