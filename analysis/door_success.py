"""Figure 4: Door success fraction vs training episodes, the five models (mean ± std over
seeds), with the scripted yardsticks random, greedy-own and greedy-both, and the bound told
nothing of the other's goal (by-position; issue #29, not the paper's) where its runs exist."""

from __future__ import annotations

from pathlib import Path

from analysis.plotting import DEFAULT_OUT, DrawResult, bound_lines, draw_model_curves, styled

NAME = "door_success"
TITLE = "Figure 4 — Door: success fraction vs training episodes"


@styled
def draw(out_dir: Path | str = DEFAULT_OUT) -> DrawResult:
    return draw_model_curves(NAME, "door", out_dir, ylim=(-0.02, 1.02), bounds=bound_lines("door"))
