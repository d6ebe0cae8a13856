"""Figure 4: Door success fraction vs training episodes, the five models (mean ± std over
seeds), with the scripted yardsticks random, greedy-own and greedy-both."""

from __future__ import annotations

from pathlib import Path

from analysis.common import (
    COLOR,
    DEFAULT_OUT,
    LABEL,
    MODELS,
    DrawResult,
    Missing,
    band,
    draw_band,
    draw_yardsticks,
    episode_axis,
    finish,
    model_curves,
    new_figure,
    save,
    train_runs,
    yardsticks,
)

NAME = "door_success"
TITLE = "Figure 4 — Door: success fraction vs training episodes"
KEY = "door/success"
YARDSTICKS = ("random", "greedy-own", "greedy-both")


def draw(out_dir: Path | str = DEFAULT_OUT) -> DrawResult:
    curves, missing = model_curves(train_runs("door"), "door", KEY, MODELS)
    ys, ys_missing = yardsticks("door", KEY, YARDSTICKS)
    missing += ys_missing
    if not curves and not ys:
        return Missing(NAME, missing)
    fig = new_figure(1, width=6.0, height=4.0)
    ax = fig.axes[0]
    for model, model_curves_ in curves.items():
        draw_band(ax, band(model_curves_), LABEL[model], COLOR[model])
    draw_yardsticks(ax, ys)
    episode_axis(ax)
    ax.set_ylabel("success fraction")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("Door")
    if curves:
        ax.legend(fontsize=8, loc="upper left")
    return finish(NAME, save(fig, NAME, out_dir), missing)
