"""The paper's three turn-based games, batched (``make``) and as PettingZoo AEC envs
(``make_aec``). Games know nothing of agents or tracking."""

from __future__ import annotations

from typing import Any

import torch

from somlab.games.base import StepResult, TurnBasedGame
from somlab.games.coin import CoinGame
from somlab.games.door import DoorGame
from somlab.games.recipe import RecipeGame

GAMES: dict[str, type[TurnBasedGame]] = {"coin": CoinGame, "recipe": RecipeGame, "door": DoorGame}


def make(
    name: str,
    batch_size: int = 1,
    device: str | torch.device = "cpu",
    seed: int | None = 0,
    generator: torch.Generator | None = None,
    **options: Any,
) -> TurnBasedGame:
    """A batched game of ``batch_size`` episodes; ``options`` are the game's own (e.g.
    ``overlap=False`` for Recipe's pre-training variant)."""
    if name not in GAMES:
        raise ValueError(f"unknown game {name!r}; choose one of {', '.join(GAMES)}")
    return GAMES[name](batch_size, device=device, seed=seed, generator=generator, **options)


def make_aec(name: str, render_mode: str | None = None, **options: Any):
    """A PettingZoo AEC environment (one episode at a time) on the same rules."""
    from somlab.games.pettingzoo_env import SomlabAECEnv

    return SomlabAECEnv(name, render_mode=render_mode, **options)


__all__ = [
    "GAMES",
    "CoinGame",
    "DoorGame",
    "RecipeGame",
    "StepResult",
    "TurnBasedGame",
    "make",
    "make_aec",
]
