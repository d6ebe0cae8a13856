"""Tests of the games; shared test helpers."""

from __future__ import annotations

import torch

from somlab.games.base import TurnBasedGame


def assert_reset_is_seeded(
    game_cls: type[TurnBasedGame], batch_size: int, state: tuple[str, ...], layout: str
) -> None:
    """``reset`` draws from the game's own seed: two games built with one seed agree on every
    tensor named in ``state``, and a third with another seed lays out ``layout`` differently."""
    a, b, c = (game_cls(batch_size, seed=s) for s in (11, 11, 12))
    for game in (a, b, c):
        game.reset()
    for name in state:
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert not torch.equal(getattr(a, layout), getattr(c, layout))
