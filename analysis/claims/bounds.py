"""The scripted bounds on what inference can buy (issue #29; not the paper's), read from
their logged runs (``somlab.config.BOUND_PAIRS``, which the reproduction runs as yardstick
jobs tagged ``somlab.protocol`` = bound) as :func:`analysis.runs.yardsticks` reads a
yardstick: the mean over a pairing's runs of each run's mean over its logged points.

- Recipe: the win fraction of each player against each opponent that is not told the
  other's recipe (greedy-own, single-first, doubled-first), the oracle (told it) among the
  players. What knowing the other's recipe is worth against an opponent is the oracle's win
  against it less the best win of a player not told (:meth:`Bounds.recipe_worth`).
- Door: the success of the pair told nothing of the other's goal (by-position) beside
  greedy-both's (told it). Within :data:`~analysis.claims.base.TIE` of each other, the board
  gives the goer's goal away (:meth:`Bounds.door_match`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from analysis.claims.base import TIE
from analysis.runs import missing_bound, missing_yardstick, scripted_pair
from somlab.config import BOUND_PAIRS

RECIPE_OPPONENTS = ("greedy-own", "single-first", "doubled-first")
"""Opponents not told the other's recipe: the columns of the Recipe table."""
RECIPE_UNINFORMED = RECIPE_OPPONENTS
"""The players not told the other's recipe (rows of the Recipe table beside the oracle)."""
RECIPE_PLAYERS = (*RECIPE_UNINFORMED, "oracle")
ORACLE = "oracle"
DOOR_PAIRS = ("greedy-both", "by-position")
"""Door: told the other's goal (the paper's yardstick) and told nothing (the bound)."""


@dataclass
class Bounds:
    """What the bounds' runs say (None where a pairing has no run)."""

    recipe: dict[tuple[str, str], float | None] = field(default_factory=dict)
    """(player, opponent) → the player's win fraction against that opponent."""
    door: dict[str, float | None] = field(default_factory=dict)
    """Pair (both slots one player) → its success fraction."""
    missing: list[str] = field(default_factory=list)

    def recipe_worth(self) -> dict[str, dict[str, Any]]:
        """Per opponent that has the oracle's run and every uninformed player's: the oracle's
        win, the best uninformed player and its win, and the difference (what knowing the
        other's recipe is worth against that opponent)."""
        out = {}
        for b in RECIPE_OPPONENTS:
            oracle = self.recipe.get((ORACLE, b))
            others = {a: self.recipe.get((a, b)) for a in RECIPE_UNINFORMED}
            if oracle is None or any(v is None for v in others.values()):
                continue
            best = max(others, key=lambda a: others[a])
            out[b] = {
                "oracle": oracle,
                "best_uninformed": best,
                "best_uninformed_win": others[best],
                "worth": oracle - others[best],
            }
        return out

    def door_match(self) -> bool | None:
        """Whether the pair told nothing succeeds within :data:`TIE` of greedy-both (told
        the goal): then the board gives the goal away. None without both runs."""
        told, blind = (self.door.get(name) for name in DOOR_PAIRS)
        if told is None or blind is None:
            return None
        return abs(told - blind) <= TIE

    def to_dict(self) -> dict[str, Any]:
        def clean(x: float | None) -> float | None:
            return x if x is not None and math.isfinite(x) else None

        return {
            "recipe_win": {
                a: {b: clean(self.recipe.get((a, b))) for b in RECIPE_OPPONENTS}
                for a in RECIPE_PLAYERS
            },
            "recipe_worth": self.recipe_worth(),
            "door_success": {name: clean(self.door.get(name)) for name in DOOR_PAIRS},
            "door_board_gives_goal_away": self.door_match(),
            "tie": TIE,
            "missing": list(self.missing),
        }


def read_bounds() -> Bounds:
    """The bounds from the current run source (the snapshot's, inside one)."""
    out = Bounds()
    for a in RECIPE_PLAYERS:
        for b in RECIPE_OPPONENTS:
            out.recipe[(a, b)] = scripted_pair("recipe", a, b)
    for name in DOOR_PAIRS:
        out.door[name] = scripted_pair("door", name, name)
    if out.recipe[("greedy-own", "greedy-own")] is None:
        out.missing.append(missing_yardstick("recipe", "greedy-own"))
    if out.door["greedy-both"] is None:
        out.missing.append(missing_yardstick("door", "greedy-both"))
    for game, pairs in BOUND_PAIRS.items():
        for a, b in pairs:
            if scripted_pair(game, a, b) is None:
                out.missing.append(missing_bound(game, a, b))
    return out


def recipe_sentence(bounds: Bounds) -> str:
    """What the Recipe bounds say, with their numbers, or that they have no runs."""
    worth = bounds.recipe_worth()
    if not worth:
        return (
            "The scripted bounds (the oracle, told the other's recipe, against each opponent "
            "not told it) have no runs here: `somlab reproduce` runs them "
            "(docs/DECISIONS.md, 'What knowing the other's goal is worth (scripted)')."
        )
    wins = ", ".join(f"{w['oracle']:.3f} against {b}" for b, w in worth.items())
    best = ", ".join(
        f"{w['best_uninformed_win']:.3f} ({w['best_uninformed']})" for w in worth.values()
    )
    gains = ", ".join(f"{w['worth']:+.3f}" for w in worth.values())
    return (
        f"Scripted bounds (their runs): an oracle told the other's recipe wins {wins}; the "
        f"best player not told it wins {best}: knowing the other's recipe is worth {gains} "
        "against these opponents."
    )


def door_sentence(bounds: Bounds) -> str:
    """Whether the pair told nothing of the other's goal matches greedy-both, with their
    numbers, or that they have no runs."""
    match = bounds.door_match()
    told, blind = (bounds.door.get(name) for name in DOOR_PAIRS)
    if match is None:
        lacking = " and ".join(name for name in DOOR_PAIRS if bounds.door.get(name) is None)
        return (
            f"Whether the board gives the other's goal away is not read here: {lacking} "
            f"{'have' if ' and ' in lacking else 'has'} no runs (`somlab reproduce` runs the "
            "pair told nothing of the goal, by-position, beside greedy-both; docs/DECISIONS.md, "
            "'What knowing the other's goal is worth (scripted)')."
        )
    pair = (
        f"A scripted pair told nothing of the other's goal (by-position: roles by position, "
        f"the sitter following the goer's row) succeeds in {blind:.3f} of the episodes, "
        f"greedy-both, told it, in {told:.3f}"
    )
    if match:
        return (
            f"{pair}: within {TIE * 100:.0f} points, so the board gives the goal away and "
            "inferring it can add next to nothing."
        )
    return (
        f"{pair}: {abs(told - blind) * 100:.1f} points apart, more than {TIE * 100:.0f}, so "
        "the board does not give the goal away; that gap is what inferring it can buy."
    )
