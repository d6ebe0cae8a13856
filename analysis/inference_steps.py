"""Figure 7: SOM's final score (Coin reward, Recipe win fraction, Door success fraction) and
final inference accuracy vs the number of inference steps (1, 5, 10, 20), from the runs of
the inference-steps sweep (tag ``somlab.sweep`` = ``ninf``, differing by param
``inference.num_steps``); error bars are one standard deviation over seeds; one panel per
game (score on the left axis in blue, accuracy on the right axis in red, as in the paper)."""

from __future__ import annotations

from pathlib import Path

from matplotlib.lines import Line2D

from analysis.plotting import (
    DEFAULT_OUT,
    GAME_TITLE,
    SCORE_LABEL,
    DrawResult,
    Missing,
    finish,
    keep_span,
    new_figure,
    no_data,
    save,
)
from analysis.runs import (
    GAMES,
    NINF_SWEEP,
    SCORE_KEY,
    curves_of,
    game_keys,
    histories,
    som_runs,
    som_slot_curves,
    train_runs,
)
from analysis.stats import Final, finals
from somlab.config import NINF_STEPS

NAME = "inference_steps"
TITLE = "Figure 7 — Score and inference accuracy vs number of inference steps"
ACC_KEY = "som/inference_acc"
SCORE_COLOR, ACC_COLOR = "tab:blue", "tab:red"
MARKERS = ("o", "s", "^", "D", "v")
MIN_SPAN = {"coin": 0.5, "recipe": 0.2, "door": 0.2}
"""The least range of each game's score axis: differences below a few points of a fraction
(or a tenth of Coin's reward) are noise at these seeds, and a panel spanning only them
(Recipe's 0.4775-0.4925) would draw them as a swing."""
SCORE_BOUNDS = {"coin": (None, None), "recipe": (0.0, 1.0), "door": (0.0, 1.0)}

Point = tuple[Final | None, Final | None]
"""(final score, final inference accuracy) of the runs with one number of steps."""


def sweep(game: str) -> tuple[dict[str, dict[int, Point]], list[str]]:
    """``({label: {num_steps: (score, accuracy)}}, missing)`` for the SOM runs of the sweep;
    labels as :func:`analysis.runs.som_runs` (one per Recipe pairing)."""
    runs = train_runs(game, sweep=NINF_SWEEP)
    groups = som_runs(runs, game)
    if not groups:
        return {}, [f"{game}: no finished SOM runs of the ninf sweep (tag somlab.sweep=ninf)"]
    key = SCORE_KEY[game]
    cache = histories(runs, [*game_keys(game, key), ACC_KEY])
    out: dict[str, dict[int, Point]] = {}
    missing: list[str] = []
    for label, rows in groups.items():
        points: dict[int, Point] = {}
        for n in sorted(set(NINF_STEPS) | set(rows["num_steps"])):
            sub = rows[rows["num_steps"] == n]
            if sub.empty:
                where = f" ({label})" if game == "recipe" else ""
                missing.append(
                    f"{game}: no finished runs of the ninf sweep with inference.num_steps={n}"
                    + where
                )
                continue
            points[n] = (
                finals(som_slot_curves(sub, game, key, cache)),
                finals(curves_of(sub, ACC_KEY, cache)),
            )
        out[label] = points
    return out, missing


def draw(out_dir: Path | str = DEFAULT_OUT) -> DrawResult:
    fig = new_figure(len(GAMES), width=12.0, height=3.2)
    missing: list[str] = []
    drawn = 0
    for ax, game in zip(fig.axes, GAMES, strict=True):
        ax.set_title(GAME_TITLE[game])
        ax.set_xlabel("number of inference steps")
        data, lacking = sweep(game)
        missing += lacking
        if not data:
            no_data(ax)
            continue
        twin = ax.twinx()
        several = len(data) > 1
        hollow = False
        if game == "recipe" and not several:
            ax.set_title(f"{GAME_TITLE[game]} ({next(iter(data))})")
        for i, (label, points) in enumerate(data.items()):
            marker = MARKERS[i % len(MARKERS)]
            suffix = f" {label}" if several else ""
            for axis, index, color, what in (
                (ax, 0, SCORE_COLOR, SCORE_LABEL[game]),
                (twin, 1, ACC_COLOR, "inference accuracy"),
            ):
                xs = [n for n, p in points.items() if p[index] is not None]
                if not xs:
                    continue
                axis.errorbar(
                    xs,
                    [points[n][index].mean for n in xs],
                    yerr=[points[n][index].std for n in xs],
                    color=color,
                    marker=marker,
                    capsize=3,
                    lw=1.2,
                    label=what + suffix,
                )
                # a point of one seed has no error bar to show its noise: drawn hollow
                single = [n for n in xs if len(points[n][index].values) == 1]
                if single:
                    axis.plot(
                        single,
                        [points[n][index].mean for n in single],
                        ls="none",
                        marker=marker,
                        mfc="white",
                        mec=color,
                        mew=1.2,
                        zorder=5,
                    )
                    hollow = True
        ax.set_xticks(list(NINF_STEPS))
        ax.set_ylabel(SCORE_LABEL[game], color=SCORE_COLOR)
        keep_span(ax, MIN_SPAN[game], *SCORE_BOUNDS[game])
        twin.set_ylabel("inference accuracy", color=ACC_COLOR)
        twin.set_ylim(-0.02, 1.02)
        handles = ax.get_legend_handles_labels()
        twin_handles = twin.get_legend_handles_labels()
        if hollow:
            handles[0].append(
                Line2D([], [], ls="none", marker="o", mfc="white", mec="0.3", mew=1.2)
            )
            handles[1].append("hollow: one seed")
        # below the axes: inside, a legend of one axes would cover the other's line
        ax.legend(
            handles[0] + twin_handles[0],
            handles[1] + twin_handles[1],
            fontsize=7,
            loc="upper center",
            bbox_to_anchor=(0.5, -0.16),
            ncol=2,
            frameon=False,
        )
        drawn += 1
    if not drawn:
        return Missing(NAME, missing)
    return finish(NAME, save(fig, NAME, out_dir), missing)
