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
    DEFAULT_OUT,
    MODEL_STYLE,
    X_LABEL_RECIPE,
    DrawResult,
    Missing,
    bound_lines,
    draw_band,
    draw_yardsticks,
    episode_axis,
    figure_legend,
    finish,
    hollow_entry,
    legend_entry,
    new_figure,
    no_data,
    save,
    seed_range,
    styled,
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


def pair_rows(runs: pd.DataFrame, a: str, b: str) -> pd.DataFrame:
    """The runs of the pairing a–b in either slot order."""
    if a == b:
        return runs_of(runs, a)
    return pd.concat([runs_of(runs, a, b), runs_of(runs, b, a)])


@styled
def draw(out_dir: Path | str = DEFAULT_OUT) -> DrawResult:
    """Each panel's lines in the models' :data:`MODEL_STYLE`, its seeds in its title; a
    legend above the panels names the models once, one below them the yardsticks and the
    bounds."""
    runs = train_runs("recipe")
    cache = histories(runs, KEYS)
    ys, missing = yardsticks("recipe", "recipe/win", YARDSTICKS)
    fig = new_figure(len(PAIRS) + 1, sharey=True)
    drawn = 0
    used: list[pd.DataFrame] = []
    shown: set[str] = set()
    counts: list[int] = []
    for ax, (a, b) in zip(fig.axes, PAIRS, strict=False):
        ax.set_title(f"{LABEL[a]}–{LABEL[b]}")
        wins_a, wins_b = pair_curves(runs, a, b, cache)
        if not wins_a:
            missing.append(missing_pair(a, b))
            no_data(ax)
        else:
            used.append(pair_rows(runs, a, b))
            pairs = ((a, wins_a), (b, wins_b))
            n = [draw_band(ax, band(wins), None, MODEL_STYLE[m]) for m, wins in pairs]
            ax.set_title(f"{LABEL[a]}–{LABEL[b]} ({seed_range(n)})")
            shown |= {a, b}
            counts += n
            drawn += 1
    same = fig.axes[-1]
    same.set_title("same-type pairs")
    same_counts: list[int] = []
    for model in SAME_TYPE:
        wins, _ = pair_curves(runs, model, model, cache)
        if not wins:
            missing.append(missing_pair(model, model))
            continue
        used.append(pair_rows(runs, model, model))
        same_counts.append(draw_band(same, band(wins), None, MODEL_STYLE[model]))
        shown.add(model)
    if same_counts:
        same.set_title(f"same-type pairs ({seed_range(same_counts)})")
        counts += same_counts
        drawn += 1
    else:
        no_data(same)
    if not drawn:
        return Missing(NAME, missing)
    frozen = max((int(r["frozen"].max()) for r in used if not r.empty), default=0)
    bounds = bound_lines("recipe")
    lines = []
    for i, ax in enumerate(fig.axes):
        ax.set_ylim(-0.02, 1.02)
        lines = draw_yardsticks(ax, ys, bounds, labelled=False)
        if frozen > 0:
            ax.axvline(frozen, color="0.6", ls=":", lw=1)
            if i == 0:
                ax.annotate(
                    "training starts",
                    xy=(frozen, 1.0),
                    xytext=(2, -10),
                    textcoords="offset points",
                    color="0.4",
                )
        episode_axis(ax, X_LABEL_RECIPE if ax.get_subplotspec().is_last_row() else "")
        ax.set_ylim(-0.02, 1.02)
    fig.supylabel("win fraction")
    models = [legend_entry(style, LABEL[m]) for m, style in MODEL_STYLE.items() if m in shown]
    hollow = [hollow_entry()] if 1 in counts else []
    figure_legend(fig, [*models, *hollow])
    figure_legend(fig, lines, where="lower")
    return finish(NAME, save(fig, NAME, out_dir), missing)
