"""Figure 5: SOM's inference accuracy (``som/inference_acc``: the fraction of episodes whose
estimate of the other's goal is right at the end and stays right from some step on) vs
training episodes, one panel per game. On Recipe, one line per pairing SOM plays in; on Coin
and Door, SOM-exact's line beside SOM's where it ran."""

from __future__ import annotations

from pathlib import Path

from analysis.plotting import (
    COLOR,
    DEFAULT_OUT,
    GAME_TITLE,
    X_LABEL,
    X_LABEL_RECIPE,
    DrawResult,
    Missing,
    draw_band,
    episode_axis,
    finish,
    new_figure,
    no_data,
    save,
)
from analysis.runs import (
    EXACT,
    GAMES,
    LABEL,
    curves_of,
    histories,
    missing_metric,
    missing_model,
    som_runs,
    train_runs,
)
from analysis.stats import band

NAME = "inference_accuracy"
TITLE = "Figure 5 — SOM inference accuracy vs training episodes"
KEY = "som/inference_acc"


def series_color(label: str) -> str:
    """SOM's green on Coin and Door (SOM-exact's own); on Recipe the colour of SOM's partner."""
    if label == LABEL[EXACT]:
        return COLOR[EXACT]
    other = label.removeprefix("SOM").removeprefix(" vs ").lower() or "som"
    return COLOR.get(other, COLOR["som"])


def draw(out_dir: Path | str = DEFAULT_OUT) -> DrawResult:
    fig = new_figure(len(GAMES), height=3.0, sharey=True)
    missing: list[str] = []
    drawn = 0
    for ax, game in zip(fig.axes, GAMES, strict=True):
        ax.set_title(GAME_TITLE[game])
        episode_axis(ax, X_LABEL_RECIPE if game == "recipe" else X_LABEL)
        groups = som_runs(train_runs(game), game, exact=True)
        if not groups:
            missing.append(missing_model(game, "som"))
            no_data(ax)
            continue
        found = False
        for label, rows in groups.items():
            curves = curves_of(rows, KEY, histories(rows, [KEY]))
            if not curves:
                missing.append(missing_metric(game, label, KEY))
                continue
            draw_band(ax, band(curves), label, series_color(label))
            found = True
        if found:
            ax.legend(fontsize=7, loc="lower right")
            drawn += 1
        else:
            no_data(ax, f"no {KEY}")
    if not drawn:
        return Missing(NAME, missing)
    fig.axes[0].set_ylabel("inference accuracy")
    fig.axes[0].set_ylim(-0.02, 1.02)
    return finish(NAME, save(fig, NAME, out_dir), missing)
