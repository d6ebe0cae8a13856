"""Figure 2: Coin strategy — Self / Other / Neither coins per agent and episode vs training
episodes, one panel per model (TOG, SOM, NOM, IPP, SPP as in the paper, and SOM-exact where
it ran)."""

from __future__ import annotations

from pathlib import Path

from analysis.plotting import (
    DEFAULT_OUT,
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
    LABEL,
    curves_of,
    histories,
    missing_metric,
    missing_model,
    runs_of,
    train_runs,
)
from analysis.stats import band

NAME = "coin_strategy"
TITLE = "Figure 2 — Coin strategy: Self / Other / Neither coins vs training episodes"
PANELS = ("tog", "som", "nom", "ipp", "spp")
KINDS = {
    "self": ("Self", "tab:blue"),
    "other": ("Other", "tab:red"),
    "neither": ("Neither", "tab:green"),
}
KEYS = [f"coin/{kind}" for kind in KINDS]


def draw(out_dir: Path | str = DEFAULT_OUT) -> DrawResult:
    runs = train_runs("coin")
    cache = histories(runs, KEYS)
    panels = PANELS + ((EXACT,) if not runs_of(runs, EXACT).empty else ())
    fig = new_figure(len(panels), height=3.0, sharey=True)
    missing: list[str] = []
    drawn = 0
    for ax, model in zip(fig.axes, panels, strict=True):
        ax.set_title(LABEL[model])
        episode_axis(ax)
        rows = runs_of(runs, model)
        if rows.empty:
            missing.append(missing_model("coin", model))
            no_data(ax)
            continue
        found = False
        for kind, (label, color) in KINDS.items():
            curves = curves_of(rows, f"coin/{kind}", cache)
            if not curves:
                missing.append(missing_metric("coin", f"model {model}", f"coin/{kind}"))
                continue
            draw_band(ax, band(curves), label, color)
            found = True
        drawn += found
        if found:
            ax.legend(fontsize=7, loc="upper left")
        else:
            no_data(ax, "no coin/* metrics")
    if not drawn:
        return Missing(NAME, missing)
    fig.axes[0].set_ylabel("coins per agent and episode")
    return finish(NAME, save(fig, NAME, out_dir), missing)
