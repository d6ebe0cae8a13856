"""Figure 1: Coin reward vs training episodes, SOM, TOG, NOM, IPP, SPP (mean ± std over
seeds), with the scripted yardsticks random, greedy-own and greedy-both."""

from __future__ import annotations

from pathlib import Path

from analysis.plotting import DEFAULT_OUT, DrawResult, draw_model_curves, styled

NAME = "coin_reward"
TITLE = "Figure 1 — Coin: reward vs training episodes"


@styled
def draw(out_dir: Path | str = DEFAULT_OUT) -> DrawResult:
    return draw_model_curves(NAME, "coin", out_dir)
