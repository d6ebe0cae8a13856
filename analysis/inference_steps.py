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
    figure_legend,
    finish,
    hollow_entry,
    keep_span,
    new_figure,
    no_data,
    save,
    styled,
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
from analysis.stats import Final, finals, up_to
from somlab.config import NINF_STEPS

NAME = "inference_steps"
TITLE = "Figure 7 — Score and inference accuracy vs number of inference steps"
ACC_KEY = "som/inference_acc"
SCORE_COLOR, ACC_COLOR = "tab:blue", "tab:red"
MARKERS = ("o", "s", "^", "D", "v")
MIN_SPAN = {"coin": 4.0, "recipe": 0.2, "door": 0.2}
"""The least range of each game's score axis, a fifth of its scale (a fraction's 0 to 1,
Coin's reward up to greedy-both's 19.69): differences of a few points are noise at these
seeds, and a panel spanning only them (Recipe's 0.4775-0.4925, Coin's 16.6-17.5 of one
point's error bar) would draw them as a swing."""
SCORE_BOUNDS = {"coin": (None, None), "recipe": (-0.02, 1.02), "door": (-0.02, 1.02)}
"""A fraction's axis stays within its range, with the margin of the other figures' (a
point at 0.0 is not cut by the axis)."""

Point = tuple[Final | None, Final | None]
"""(final score, final inference accuracy) of the runs with one number of steps."""


def sweep(game: str) -> tuple[dict[str, dict[int, Point]], list[str]]:
    """``({label: {num_steps: (score, accuracy)}}, missing)`` for the SOM runs of the sweep;
    labels as :func:`analysis.runs.som_runs` (one per Recipe pairing).

    Every point of a series is read at the same episodes: the sweep's own runs may train to
    a smaller budget than the main runs that are its default point (``overnight``'s Coin
    sweep to 1.3M beside the 3M main runs), so each curve is cut at the shortest run's last
    logged episode (:func:`analysis.stats.up_to`) before its final value is taken."""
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
        scores = som_slot_curves(rows, game, key, cache)
        accuracies = curves_of(rows, ACC_KEY, cache)
        common = min((c.last_step for c in [*scores, *accuracies]), default=0)
        scores, accuracies = up_to(scores, common), up_to(accuracies, common)
        for n in sorted(set(NINF_STEPS) | set(rows["num_steps"])):
            sub = rows[rows["num_steps"] == n]
            if sub.empty:
                where = f" ({label})" if game == "recipe" else ""
                missing.append(
                    f"{game}: no finished runs of the ninf sweep with inference.num_steps={n}"
                    + where
                )
                continue
            ids = set(sub["run_id"])
            points[n] = (
                finals([c for c in scores if c.run_id in ids]),
                finals([c for c in accuracies if c.run_id in ids]),
            )
        out[label] = points
    return out, missing


@styled
def draw(out_dir: Path | str = DEFAULT_OUT) -> DrawResult:
    """One panel per game; one legend above them names the two axes' lines, the markers of
    Recipe's pairings where the sweep ran several, and the hollow single-seed points."""
    fig = new_figure(len(GAMES))
    missing: list[str] = []
    drawn = 0
    hollow = False
    pairings: dict[str, str] = {}
    for ax, game in zip(fig.axes, GAMES, strict=True):
        ax.set_title(GAME_TITLE[game])
        ax.set_xlabel("number of inference steps")
        data, lacking = sweep(game)
        missing += lacking
        if not data:
            no_data(ax)
            ax.set_yticks([])
            continue
        twin = ax.twinx()
        several = len(data) > 1
        if game == "recipe" and not several:
            ax.set_title(f"{GAME_TITLE[game]} ({next(iter(data))})")
        for i, (label, points) in enumerate(data.items()):
            marker = MARKERS[i % len(MARKERS)]
            if several:
                pairings.setdefault(label, marker)
            for axis, index, color in ((ax, 0, SCORE_COLOR), (twin, 1, ACC_COLOR)):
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
        drawn += 1
    if not drawn:
        return Missing(NAME, missing)
    entries = [
        (Line2D([], [], color=SCORE_COLOR, marker="o", lw=1.2), "score (left axis)"),
        (Line2D([], [], color=ACC_COLOR, marker="o", lw=1.2), "inference accuracy (right axis)"),
        *((Line2D([], [], color="0.3", marker=m, ls="none"), p) for p, m in pairings.items()),
        *([hollow_entry()] if hollow else []),
    ]
    figure_legend(fig, entries)
    return finish(NAME, save(fig, NAME, out_dir), missing)
