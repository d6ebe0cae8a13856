"""What the evaluation traces show of a failed claim's mechanism (issue #29): one line of
numbers under each Coin, Recipe and Door claim whose checks fail, read by
:mod:`analysis.mechanism` from the ``eval_trace.json`` tables of the evaluations of the main
SOM training runs (:func:`analysis.runs.eval_tables`), all the evaluations of a game pooled.

- Coin: which colour SOM's estimates name: the other's (right), its own (impossible: Coin
  deals two different colours), the third;
- Recipe: each model's win rate by role (it needs one copy of the shared type, or both) and
  how often its first pick was a copy of the shared type;
- Door: SOM's accuracy by the role the other took (goer, switch-sitter, neither), and the
  roles SOM's slots took and when.

Traces without the columns a game's line needs (evaluated before these columns existed) or
no traces at all give "no data" and why, never an error.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import pandas as pd

from analysis.mechanism import (
    DOOR_ROLES,
    coin_estimate_names,
    door_accuracy_by_role,
    door_role_table,
    recipe_role_table,
)
from analysis.runs import LABEL, MODELS, eval_tables

MECHANISM_OF: dict[str, str | tuple[str, ...]] = {
    "coin-som-beats-baselines": "coin",
    "coin-som-other-neither": "coin",
    "coin-accuracy-with-separation": "coin",
    "inference-accuracy-coin": "coin",
    "recipe-som-wins": "recipe",
    "recipe-baselines-win-little": "recipe",
    "recipe-tog-beats-som": "recipe",
    "door-som-beats-baselines": "door",
    "door-smaller-margin": "door",
    "inference-accuracy-range": ("coin", "recipe", "door"),
    "inference-inferred-fraction": ("coin", "recipe", "door"),
}
"""Claim id → the game whose traces show its mechanism; for a claim on every game, the games
of which those whose checks fail (a check's name starts with its game) give the line."""
NEEDS = {
    "coin": ("goal", "other_goal", "estimates", "inferred"),
    "recipe": ("role", "outcome", "first_pick", "shared_first"),
    "door": ("role", "goer_step", "sitter_step", "inferred", "outcome"),
}
"""The trace columns each game's line reads (:mod:`somlab.evaluate` writes them)."""
RECIPE_ROLES_SHOWN = ("single", "doubled")


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%" if isinstance(x, int | float) and math.isfinite(x) else "n/a"


def _coin(trace: pd.DataFrame) -> tuple[str, dict[str, Any]]:
    names = coin_estimate_names(trace)
    som = trace[trace["inferred"].notna()]
    finals = int(sum(1 for e in som["estimates"] if isinstance(e, list) and e))
    every = int(sum(len(e) for e in som["estimates"] if isinstance(e, list)))
    values = {**names, "final_estimates": finals, "estimates": every}
    if not finals:
        return "no data: the traces hold no SOM estimate.", values
    line = (
        f"SOM's final estimate names the other's colour in {_pct(names['final_other'])}, its "
        f"own colour (impossible: Coin deals two different colours) in "
        f"{_pct(names['final_own'])} and the third in {_pct(names['final_neither'])} of "
        f"{finals:,} episode-slots; over all its {every:,} estimates "
        f"{_pct(names['all_other'])} / {_pct(names['all_own'])} / {_pct(names['all_neither'])}."
    )
    return line, values


def _recipe(trace: pd.DataFrame) -> tuple[str, dict[str, Any]]:
    table = recipe_role_table(trace)
    values: dict[str, Any] = {}
    parts = []
    models = [m for m in MODELS if not table.empty and m in table.index.get_level_values(0)]
    for model in models:
        rows = table.loc[model]
        shown = [r for r in RECIPE_ROLES_SHOWN if r in rows.index]
        if not shown:
            continue
        values[model] = {
            role: {k: float(v) for k, v in rows.loc[role].items()} for role in rows.index
        }
        win = " / ".join(_pct(rows.loc[r, "win"]) for r in shown)
        first = " / ".join(_pct(rows.loc[r, "shared_first"]) for r in shown)
        n = " / ".join(f"{int(rows.loc[r, 'rows']):,}" for r in shown)
        parts.append(f"{LABEL[model]} {win}, first pick shared {first} (n {n})")
    if not parts:
        return "no data: the traces hold no slot needing one or both copies of a shared type.", {}
    line = (
        "Win rate by role (the slot needs one copy of the shared type / both copies), and "
        "how often its first pick was a copy of the shared type: " + "; ".join(parts) + "."
    )
    return line, values


def _door(trace: pd.DataFrame) -> tuple[str, dict[str, Any]]:
    accuracy = door_accuracy_by_role(trace)
    roles = door_role_table(trace)
    if accuracy.empty or roles.empty or "som" not in roles.index:
        return "no data: the traces hold no SOM estimate.", {}
    som = roles.loc["som"]
    values = {
        "accuracy_by_other_role": {
            role: {"episodes": int(accuracy.loc[role, "episodes"]), "accuracy": float(acc)}
            for role, acc in accuracy["accuracy"].items()
        },
        "som_roles": {k: float(v) for k, v in som.items()},
    }
    about = {"goer": "a goer", "sitter": "a sitter", "neither": "a partner doing neither"}
    by_role = ", ".join(
        f"{_pct(accuracy.loc[r, 'accuracy'])} about {about[r]}"
        f" (n {int(accuracy.loc[r, 'episodes']):,})"
        for r in DOOR_ROLES
        if r in accuracy.index
    )

    def step(x: float) -> str:
        return f"{x:.0f}" if math.isfinite(x) else "n/a"

    line = (
        f"SOM's final estimate names the other's goal {by_role}. SOM's slots go to their "
        f"goal in {_pct(som['goer'])} (median step {step(som['goer_step'])}), sit on the "
        f"switch in {_pct(som['sitter'])} (median step {step(som['sitter_step'])}), neither "
        f"in {_pct(som['neither'])}; success {_pct(som['success'])}."
    )
    return line, values


LINES: dict[str, Callable[[pd.DataFrame], tuple[str, dict[str, Any]]]] = {
    "coin": _coin,
    "recipe": _recipe,
    "door": _door,
}


def mechanism_line(game: str) -> tuple[str, dict[str, Any]]:
    """``(line, values)`` of ``game``'s mechanism from the current run source: the numbers,
    or "no data: ..." and why."""
    trace, missing = eval_tables(game)
    if missing or trace.empty:
        return f"no data: {'; '.join(missing) or 'no evaluation traces'}.", {}
    lacking = [c for c in NEEDS[game] if c not in trace]
    if lacking:
        return (
            f"no data: the evaluation traces lack the column{'s' if len(lacking) > 1 else ''} "
            f"{', '.join(lacking)} (evaluated before issue #29's traces; evaluate the training "
            "runs again with `somlab eval`).",
            {},
        )
    episodes = trace["eval_run"].nunique()
    line, values = LINES[game](trace)
    values = {"eval_runs": int(episodes), **values}
    return line, values


class Mechanisms:
    """Each game's line, read on first use (a report reads each game's traces once)."""

    def __init__(self) -> None:
        self._lines: dict[str, tuple[str, dict[str, Any]]] = {}

    def of(self, game: str) -> tuple[str, dict[str, Any]]:
        if game not in self._lines:
            self._lines[game] = mechanism_line(game)
        return self._lines[game]
