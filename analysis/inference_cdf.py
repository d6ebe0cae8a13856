"""Figure 6: the cumulative distribution of t_inf — the game step (1-based, both agents'
turns counted) from which SOM's estimate of the other's goal is right until the end — over
the episodes whose goal was inferred, from the ``eval_trace.json`` tables of evaluation runs
of trained SOM agents; one line per game (dashed: SOM-exact, where it ran)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from analysis.plotting import (
    DEFAULT_OUT,
    GAME_COLOR,
    GAME_TITLE,
    DrawResult,
    Missing,
    finish,
    new_figure,
    save,
    styled,
)
from analysis.runs import EXACT, GAMES, eval_traces

NAME = "inference_cdf"
TITLE = "Figure 6 — Inference step distribution (CDF of t_inf)"
WITHIN = 5
"""The paper's mark: 80% of correct inferences within the first five steps."""


def cdf(t_inf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, fraction of t_inf <= step)`` for steps 0..max(t_inf)."""
    t_inf = np.sort(np.asarray(t_inf, dtype=int))
    steps = np.arange(0, int(t_inf.max()) + 1)
    return steps, np.searchsorted(t_inf, steps, side="right") / t_inf.size


def summary(rows: pd.DataFrame) -> dict:
    """The numbers the report uses, from the SOM slots' trace rows of one game."""
    inferred = rows[rows["inferred"]]
    t = inferred["t_inf"].to_numpy(dtype=int)
    return {
        "rows": int(len(rows)),
        "inferred": int(t.size),
        "inferred_fraction": float(t.size / len(rows)) if len(rows) else float("nan"),
        "within_5": float((t <= WITHIN).mean()) if t.size else float("nan"),
        "median_t_inf": float(np.median(t)) if t.size else float("nan"),
        "eval_runs": sorted(rows["eval_run"].unique().tolist()),
        "source_runs": sorted(rows["source_run"].unique().tolist()),
        "seeds": sorted(int(s) for s in rows["seed"].unique()),
    }


@styled
def draw(out_dir: Path | str = DEFAULT_OUT) -> DrawResult:
    fig = new_figure(1)
    ax = fig.axes[0]
    missing: list[str] = []
    drawn = 0
    for game in GAMES:
        rows, lacking = eval_traces(game)
        missing += lacking
        t = rows.loc[rows["inferred"].astype(bool), "t_inf"].to_numpy(dtype=int)
        if t.size == 0:
            if not lacking:
                missing.append(f"{game}: the SOM eval traces hold no inferred episode")
            continue
        steps, frac = cdf(t)
        label = f"{GAME_TITLE[game]} ({t.size} inferred of {len(rows)} SOM episode-slots)"
        ax.step(steps, frac, where="post", color=GAME_COLOR[game], lw=1.5, label=label)
        drawn += 1
        exact, _ = eval_traces(game, EXACT)  # where SOM-exact ran; never reported missing
        t = exact.loc[exact["inferred"].astype(bool), "t_inf"].to_numpy(dtype=int)
        if t.size:
            steps, frac = cdf(t)
            label = f"{GAME_TITLE[game]} SOM-exact ({t.size} of {len(exact)})"
            ax.step(steps, frac, where="post", color=GAME_COLOR[game], lw=1.5, ls="--", label=label)
    if not drawn:
        return Missing(NAME, missing)
    ax.axvline(WITHIN, color="0.6", ls=":", lw=1)
    ax.axhline(0.8, color="0.6", ls=":", lw=1)
    ax.set_xlabel("t_inf (game step, 1-based, both agents' turns)")
    ax.set_ylabel("fraction of inferred episodes")
    ax.set_ylim(0, 1.02)
    ax.set_xlim(left=0)
    ax.set_title("Inference step distribution")
    ax.legend(loc="lower right")
    return finish(NAME, save(fig, NAME, out_dir), missing)
