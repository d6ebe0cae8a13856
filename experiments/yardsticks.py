"""What knowing the other's goal is worth, bounded by scripted players (issue #29): every
Recipe player against every other, and Door's pair that knows nothing of the other's goal
against greedy-both, played with the games' own code (:func:`somlab.games.scripted.play_scripted`).
Writes nothing; prints two Markdown tables.

    .venv/bin/python experiments/yardsticks.py --episodes 4000 --seed 0

Recipe: each cell is slot 0's player (row) against slot 1's (column); it gives the win
fraction of slot 0 / slot 1 over all episodes, then slot 0's win fraction when it is the
agent that needs one copy of the shared type ("single") and when it needs both ("doubled").
The oracle is told the other's recipe (:data:`somlab.games.scripted.BOUNDS`). Door: each
pair's success, its mean episode length and its mean return per agent.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

from somlab.games import make  # noqa: E402
from somlab.games.recipe import RECIPE_NEEDS  # noqa: E402
from somlab.games.scripted import play_scripted  # noqa: E402

RECIPE_PLAYERS = ("greedy-own", "single-first", "doubled-first", "oracle", "random")
DOOR_PAIRS = (
    ("greedy-both", "greedy-both"),
    ("by-position", "by-position"),
    ("greedy-own", "greedy-own"),
    ("random", "random"),
)


def recipe_cell(slot0: str, slot1: str, episodes: int, seed: int) -> dict[str, float]:
    """Win fractions of one pairing: ``win0``, ``win1`` over all episodes; ``win0_single``
    and ``win0_doubled``: slot 0's when it needs one copy (both copies) of the shared type;
    ``single0``: the fraction of episodes where slot 0 needs one copy."""
    game = make("recipe", batch_size=episodes, seed=seed)
    generator = torch.Generator().manual_seed(seed)
    crafted = play_scripted(game, (slot0, slot1), generator)["crafted"]
    needs = RECIPE_NEEDS[game.goals]  # [B, 2, 4]
    shared = (needs[:, 0] > 0) & (needs[:, 1] > 0)  # [B, 4], one type per episode
    single0 = (needs[:, 0] * shared).sum(1) == 1  # slot 0 needs one copy of it
    return {
        "win0": crafted[:, 0].mean().item(),
        "win1": crafted[:, 1].mean().item(),
        "win0_single": crafted[single0, 0].mean().item(),
        "win0_doubled": crafted[~single0, 0].mean().item(),
        "single0": single0.float().mean().item(),
    }


def door_pair(players: tuple[str, str], episodes: int, seed: int) -> dict[str, float]:
    """One Door pair's success, mean length (steps) and mean return per agent."""
    game = make("door", batch_size=episodes, seed=seed)
    generator = torch.Generator().manual_seed(seed)
    out = play_scripted(game, players, generator)
    return {
        "success": out["success"].mean().item(),
        "length": out["length"].mean().item(),
        "return": out["return"].mean().item(),
    }


def recipe_table(episodes: int, seed: int) -> str:
    head = "| slot 0 \\ slot 1 | " + " | ".join(RECIPE_PLAYERS) + " |"
    lines = [head, "| --- " * (len(RECIPE_PLAYERS) + 1) + "|"]
    for row in RECIPE_PLAYERS:
        cells = []
        for col in RECIPE_PLAYERS:
            c = recipe_cell(row, col, episodes, seed)
            cells.append(
                f"{c['win0']:.3f} / {c['win1']:.3f} "
                f"(1: {c['win0_single']:.3f}, 2: {c['win0_doubled']:.3f})"
            )
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def door_table(episodes: int, seed: int) -> str:
    lines = ["| pair | success | mean length | mean return |", "| --- | --- | --- | --- |"]
    for pair in DOOR_PAIRS:
        d = door_pair(pair, episodes, seed)
        lines.append(
            f"| {pair[0]} × {pair[1]} | {d['success']:.3f} | {d['length']:.2f} | "
            f"{d['return']:.3f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=4000, help="episodes per cell (default 4000)")
    p.add_argument("--seed", type=int, default=0, help="the games' and players' seed")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    print(f"Recipe, {args.episodes} episodes per cell, seed {args.seed}: win fraction of slot 0")
    print("/ slot 1 (slot 0's when it needs 1 copy of the shared type, and 2 copies)\n")
    print(recipe_table(args.episodes, args.seed))
    print(f"\nDoor, {args.episodes} episodes per pair, seed {args.seed}\n")
    print(door_table(args.episodes, args.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
