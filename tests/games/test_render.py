"""``render_text`` (the PettingZoo ``ansi`` render mode) on hand-made positions of each game:
the agents over the objects (X: both on one cell), then the game's status line."""

from __future__ import annotations

import pytest
import torch

from tests.games import test_coin, test_door, test_recipe


def coin():
    game = test_coin.blank()
    game.pos[0] = torch.tensor([[0, 1], [2, 2]])
    test_coin.put_coin(game, 0, 0, 2)
    test_coin.put_coin(game, 2, 2, 0)  # under agent 1: the agent is drawn
    test_coin.put_coin(game, 7, 7, 1)
    return game


def coin_both_on_one_cell():
    game = test_coin.blank()
    game.pos[0] = torch.tensor([[5, 5], [5, 5]])
    return game


def recipe():
    game = test_recipe.blank()
    game.pos[0] = torch.tensor([[0, 0], [1, 1]])
    game.items[0, 0, 2] = 1  # a star
    game.items[0, 3, 5] = 3  # a lightning
    return game


def door():
    game = test_door.blank()
    test_door.place(game, (2, 3), (4, 8))  # agent 1 on row 4's switch: door 4 is open
    return game


POSITIONS = {
    coin: "c0......\n........\n..1.....\n........\n........\n........\n........\n.......b\n"
    "t=0 goals: 0->a 1->b collected=[[0, 0, 0], [0, 0, 0]]",
    coin_both_on_one_cell: "........\n" * 5
    + ".....X..\n"
    + "........\n" * 2
    + "t=0 goals: 0->a 1->b collected=[[0, 0, 0], [0, 0, 0]]",
    recipe: "0.R...\n.1....\n......\n.....L\n"
    "t=0 recipes: 0->0 1->1 picked=[[0, 0, 0, 0], [0, 0, 0, 0]] crafted=[False, False]",
    door: "0 G|......s\n1 G|......s\n2 G|.0....s\n3 G|......s\n4 G_......1\n"
    "t=0 goals: 0->0 1->4 reached=False",
}


@pytest.mark.parametrize("position", list(POSITIONS), ids=lambda f: f.__name__)
def test_render_text_draws_the_hand_made_position(position):
    assert position().render_text(0) == POSITIONS[position]
