"""Where each learned run's score curve levels off, and how fast it still moves at its end,
read from an export or the MLflow store: the measurement behind a profile's budgets
(docs/DECISIONS.md, "Budgets of the reproduction's profiles"). Writes nothing.

    .venv/bin/python experiments/level_off.py --runs docs/results/overnight/export

Per game, model (Recipe: pairing and slot) and seed: the final score (the mean of the last
10% of points), the slope over the last 20% of its episodes (per 100k episodes;
:func:`analysis.stats.end_slope`) and the first episode from which its moving mean stays
within the tolerance of the final (:func:`analysis.stats.levels_at`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from analysis import runs as R  # noqa: E402
from analysis import stats  # noqa: E402
from analysis.source import ExportSource, MlflowSource, use_source  # noqa: E402
from somlab.config import RECIPE_PAIRS  # noqa: E402

TOLERANCE = {"coin": 0.5, "recipe": 0.02, "door": 0.02}
"""How close to its final a curve must stay to count as level: half a coin's reward on Coin,
2 points of win or success rate on Recipe and Door."""


def rows(game: str) -> list[tuple[str, stats.RunCurve]]:
    runs = R.train_runs(game)
    key = R.SCORE_KEY[game]
    keys = (
        [key, "recipe/win_opponent", "som/inference_acc"]
        if game == "recipe"
        else [key, "som/inference_acc"]
    )
    cache = R.histories(runs, keys)
    out: list[tuple[str, stats.RunCurve]] = []
    if game == "recipe":
        for a, b in [*RECIPE_PAIRS, *((m, m) for m in R.MODELS)]:
            first, second = R.pair_curves(runs, a, b, cache)
            out += [(f"{a}-vs-{b}/{a}", c) for c in first]
    else:
        curves, _ = R.model_curves(runs, game, key, cache=cache)
        out += [(m, c) for m, cs in curves.items() for c in cs]
    for name, rowset in R.som_runs(runs, game).items():
        for c in R.som_slot_curves(rowset, game, "som/inference_acc", cache):
            out.append((f"{name}/inference_acc", c))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", help="an export folder (default: the MLflow store)")
    p.add_argument("--games", default="coin,recipe,door")
    args = p.parse_args()
    source = ExportSource(args.runs) if args.runs else MlflowSource()
    with use_source(source):
        for game in args.games.split(","):
            tol = TOLERANCE[game]
            print(f"{game} (level = within {tol} of the final)")
            print(
                f"  {'run':<34}{'seed':>5}{'episodes':>11}{'final':>9}{'slope/100k':>12}"
                f"{'levels at':>11}"
            )
            for name, c in rows(game):
                level = stats.levels_at(c, tol if "acc" not in name else 0.02)
                print(
                    f"  {name:<34}{c.seed:>5}{c.last_step:>11,}{c.final:>9.3f}"
                    f"{stats.end_slope(c):>12.3f}{level:>11,}"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
