"""Figure 2: Coin strategy — Self / Other / Neither coins per agent and episode vs training
episodes, one panel per model (TOG, SOM, NOM, IPP, SPP as in the paper, and SOM-exact where
it ran)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from analysis.plotting import DEFAULT_OUT, DrawResult, Line, Panel, Style, draw_panels, styled
from analysis.runs import (
    EXACT,
    LABEL,
    Histories,
    curves_of,
    histories,
    missing_metric,
    missing_model,
    runs_of,
    train_runs,
)

NAME = "coin_strategy"
TITLE = "Figure 2 — Coin strategy: Self / Other / Neither coins vs training episodes"
PANELS = ("tog", "som", "nom", "ipp", "spp")
KINDS = {
    # a model that takes every coin has Self on Other (TOG: both at ~2): the wide solid
    # Self under the dashed Other shows through its gaps, and each has its own markers
    "self": ("Self", Style("tab:blue", "-", 2.6, "o", 1 / 6)),
    "other": ("Other", Style("tab:red", (0, (4, 2)), 1.4, "s", 3 / 6)),
    "neither": ("Neither", Style("tab:green", (0, (1, 1.5)), 1.6, "^", 5 / 6)),
}
KEYS = [f"coin/{kind}" for kind in KINDS]


def panel(runs: pd.DataFrame, model: str, cache: Histories) -> Panel:
    """``model``'s panel: one line per kind of coin."""
    rows = runs_of(runs, model)
    if rows.empty:
        return Panel(LABEL[model], missing=missing_model("coin", model))
    lines = [
        Line(
            label,
            style,
            curves_of(rows, f"coin/{kind}", cache),
            missing_metric("coin", f"model {model}", f"coin/{kind}"),
        )
        for kind, (label, style) in KINDS.items()
    ]
    return Panel(LABEL[model], lines)


@styled
def draw(out_dir: Path | str = DEFAULT_OUT) -> DrawResult:
    runs = train_runs("coin")
    cache = histories(runs, KEYS)
    models = PANELS + ((EXACT,) if not runs_of(runs, EXACT).empty else ())
    return draw_panels(
        NAME,
        [panel(runs, model, cache) for model in models],
        "coins per agent and episode",
        out_dir,
        no_lines="no coin/* metrics",
    )
