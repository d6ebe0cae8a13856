"""Figure 5: SOM's inference accuracy (``som/inference_acc``: the fraction of episodes whose
estimate of the other's goal is right at the end and stays right from some step on) vs
training episodes, one panel per game. On Recipe, one line per pairing SOM plays in; on Coin
and Door, SOM-exact's line beside SOM's where it ran."""

from __future__ import annotations

from pathlib import Path

from analysis.plotting import (
    DEFAULT_OUT,
    GAME_TITLE,
    MODEL_STYLE,
    X_LABEL,
    X_LABEL_RECIPE,
    DrawResult,
    Line,
    Panel,
    Style,
    draw_panels,
    styled,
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

NAME = "inference_accuracy"
TITLE = "Figure 5 — SOM inference accuracy vs training episodes"
KEY = "som/inference_acc"


def series_style(label: str) -> Style:
    """SOM's line on Coin and Door (SOM-exact's own); on Recipe the line of SOM's partner."""
    if label == LABEL[EXACT]:
        return MODEL_STYLE[EXACT]
    other = label.removeprefix("SOM").removeprefix(" vs ").lower() or "som"
    return MODEL_STYLE.get(other, MODEL_STYLE["som"])


def panel(game: str) -> Panel:
    """``game``'s panel: one line per series of SOM's runs (:func:`analysis.runs.som_runs`)."""
    xlabel = X_LABEL_RECIPE if game == "recipe" else X_LABEL
    groups = som_runs(train_runs(game), game, exact=True)
    if not groups:
        return Panel(GAME_TITLE[game], missing=missing_model(game, "som"), xlabel=xlabel)
    lines = [
        Line(
            label,
            series_style(label),
            curves_of(rows, KEY, histories(rows, [KEY])),
            missing_metric(game, label, KEY),
        )
        for label, rows in groups.items()
    ]
    return Panel(GAME_TITLE[game], lines, xlabel=xlabel)


@styled
def draw(out_dir: Path | str = DEFAULT_OUT) -> DrawResult:
    return draw_panels(
        NAME,
        [panel(game) for game in GAMES],
        "inference accuracy",
        out_dir,
        no_lines=f"no {KEY}",
        legend="right",
        ylim=(-0.02, 1.02),
    )
