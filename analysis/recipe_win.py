"""Figure 3: Recipe win fraction vs training episodes for the pairs SOM–NOM, SOM–IPP,
SOM–SPP, SOM–TOG and NOM–SPP (both players' lines in each panel, mean ± std over seeds),
and a panel of same-type pairs (the win fraction of one player of each type).

The x-axis counts episodes of the adversarial game (pre-training on the no-overlap variant is
logged separately under ``pretrain/``); when runs played ``train.recipe_frozen_episodes``
without learning first, a dotted line marks where training starts (the paper's 100k). The
yardsticks random and greedy-own are dashed grey lines; the scripted bounds (the oracle, told
the other's recipe, against greedy-own, single-first and doubled-first; issue #29, not the
paper's) dotted coloured ones, where their runs exist."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from analysis.plotting import (
    COLOR,
    DEFAULT_OUT,
    GRID_COLUMNS,
    X_LABEL_RECIPE,
    DrawResult,
    Missing,
    bound_lines,
    draw_band,
    draw_yardsticks,
    episode_axis,
    finish,
    first_in_row,
    new_figure,
    no_data,
    save,
)
from analysis.runs import (
    LABEL,
    MODELS,
    histories,
    missing_pair,
    pair_curves,
    runs_of,
    train_runs,
    yardsticks,
)
from analysis.stats import band
from somlab.config import RECIPE_PAIRS

NAME = "recipe_win"
TITLE = "Figure 3 — Recipe: win fraction vs training episodes"
PAIRS = RECIPE_PAIRS
SAME_TYPE = MODELS
KEYS = ("recipe/win", "recipe/win_opponent")
YARDSTICKS = ("random", "greedy-own")
SAME_TYPE_STYLES = (
    ("-", 3.0),
    ((0, (5, 2)), 2.2),
    ((0, (3, 1, 1, 1)), 1.8),
    (":", 1.8),
    ("-", 0.9),
)
"""Line style and width of each same-type pair's line, so that one under another shows."""


def pair_rows(runs: pd.DataFrame, a: str, b: str) -> pd.DataFrame:
    """The runs of the pairing a–b in either slot order."""
    if a == b:
        return runs_of(runs, a)
    return pd.concat([runs_of(runs, a, b), runs_of(runs, b, a)])


def draw(out_dir: Path | str = DEFAULT_OUT) -> DrawResult:
    runs = train_runs("recipe")
    cache = histories(runs, KEYS)
    ys, missing = yardsticks("recipe", "recipe/win", YARDSTICKS)
    fig = new_figure(len(PAIRS) + 1, height=3.0, sharey=True, columns=GRID_COLUMNS)
    drawn = 0
    used: list[pd.DataFrame] = []
    for ax, (a, b) in zip(fig.axes, PAIRS, strict=False):
        ax.set_title(f"{LABEL[a]}–{LABEL[b]}")
        wins_a, wins_b = pair_curves(runs, a, b, cache)
        if not wins_a:
            missing.append(missing_pair(a, b))
            no_data(ax)
        else:
            used.append(pair_rows(runs, a, b))
            draw_band(ax, band(wins_a), LABEL[a], COLOR[a])
            draw_band(ax, band(wins_b), LABEL[b], COLOR[b])
            drawn += 1
    same = fig.axes[-1]
    same.set_title("same-type pairs")
    found = False
    for i, model in enumerate(SAME_TYPE):
        wins, _ = pair_curves(runs, model, model, cache)
        if not wins:
            missing.append(missing_pair(model, model))
            continue
        used.append(pair_rows(runs, model, model))
        # the pairs sit near 0.5 on one another: each its own dashes, the first widest
        label = f"{LABEL[model]}–{LABEL[model]}"
        ls, lw = SAME_TYPE_STYLES[i % len(SAME_TYPE_STYLES)]
        draw_band(same, band(wins), label, COLOR[model], ls, lw)
        found = True
    if not found:
        no_data(same)
    drawn += found
    if not drawn:
        return Missing(NAME, missing)
    frozen = max((int(r["frozen"].max()) for r in used if not r.empty), default=0)
    bounds = bound_lines("recipe")
    for i, ax in enumerate(fig.axes):
        ax.set_ylim(-0.02, 1.02)
        draw_yardsticks(ax, ys, bounds)
        if frozen > 0:
            ax.axvline(frozen, color="0.6", ls=":", lw=1)
            if i == 0:
                ax.annotate(
                    "training starts",
                    xy=(frozen, 1.0),
                    xytext=(2, -10),
                    textcoords="offset points",
                    fontsize=7,
                    color="0.4",
                )
        episode_axis(ax, "")
        ax.set_ylim(-0.02, 1.02)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper left")
    for ax in fig.axes:
        if first_in_row(fig, ax):
            ax.set_ylabel("win fraction")
    fig.supxlabel(X_LABEL_RECIPE, fontsize=10)
    return finish(NAME, save(fig, NAME, out_dir), missing)
