"""Door game rules (SPEC §3, paper §4.3) on hand-made positions."""

from __future__ import annotations

import pytest
import torch

from somlab.games import DoorGame, make
from tests.games import assert_reset_is_seeded

UP, DOWN, LEFT, RIGHT, PASS = range(5)


def blank(batch: int = 1, first_mover: int = 0) -> DoorGame:
    """A reset Door game with goals (0, 4) and the given first mover."""
    game = DoorGame(batch, seed=0)
    game.reset()
    game.goals[:] = torch.tensor([0, 4])
    game.first_mover.fill_(first_mover)
    return game


def place(game: DoorGame, a0: tuple[int, int], a1: tuple[int, int], b: int = 0) -> None:
    game.pos[b] = torch.tensor([a0, a1])


def step(game: DoorGame, action: int):
    return game.step(torch.full((game.batch_size,), action))


def test_layout_constants():
    game = blank()
    assert (game.height, game.width, game.max_steps, game.num_actions) == (5, 9, 22, 5)
    assert not game.blocks.any()


def test_door_closed_while_its_switch_is_free():
    game = blank(first_mover=0)
    place(game, (2, 2), (4, 4))
    assert game.open_doors().tolist() == [[False] * 5]
    res = step(game, LEFT)  # into closed door 2
    assert game.pos[0].tolist() == [[2, 2], [4, 4]]
    torch.testing.assert_close(res.rewards, torch.tensor([[-0.1, 0.0]]))
    assert not res.done.any()


def test_switch_of_another_row_does_not_open_the_door():
    game = blank(first_mover=0)
    place(game, (2, 2), (3, 8))
    assert game.open_doors().tolist() == [[False, False, False, True, False]]
    step(game, LEFT)
    assert game.pos[0, 0].tolist() == [2, 2]


def test_door_open_while_agent_on_switch_and_own_goal_wins():
    game = blank(first_mover=0)
    game.goals[0] = torch.tensor([2, 4])
    place(game, (2, 2), (2, 8))
    assert game.open_doors().tolist() == [[False, False, True, False, False]]
    res = step(game, LEFT)  # agent 0 into the open door
    assert game.pos[0, 0].tolist() == [2, 1]
    torch.testing.assert_close(res.rewards, torch.tensor([[-0.1, 0.0]]))
    res = step(game, PASS)  # agent 1 stays on the switch
    torch.testing.assert_close(res.rewards, torch.tensor([[0.0, -0.1]]))
    assert not res.done.any()
    res = step(game, LEFT)  # agent 0 onto its own goal
    assert game.pos[0, 0].tolist() == [2, 0]
    # +3 to both, the mover also pays its turn
    torch.testing.assert_close(res.rewards, torch.tensor([[2.9, 3.0]]))
    assert res.done.all()
    stats = game.episode_stats()
    assert stats["success"].tolist() == [1.0]
    assert stats["length"].tolist() == [3.0]
    # after the end: nothing moves, nobody is charged
    for action in (RIGHT, UP, LEFT):
        res = step(game, action)
        assert res.rewards.abs().sum().item() == 0.0
        assert res.done.all()
    assert game.pos[0].tolist() == [[2, 0], [2, 8]]
    assert game.episode_stats()["length"].tolist() == [3.0]


def test_second_agent_reaching_its_goal_rewards_both():
    game = blank(first_mover=0)
    game.goals[0] = torch.tensor([0, 1])
    place(game, (1, 8), (1, 1))  # agent 0 holds door 1 open; agent 1 stands in it
    step(game, PASS)
    res = step(game, LEFT)
    torch.testing.assert_close(res.rewards, torch.tensor([[3.0, 2.9]]))
    assert res.done.all()
    assert game.ended_at.tolist() == [2]


def test_door_cell_closing_behind_an_agent():
    game = blank(first_mover=1)
    place(game, (3, 1), (3, 8))  # agent 0 inside door 3, agent 1 on switch 3
    step(game, LEFT)  # agent 1 leaves the switch: door 3 closes
    assert game.open_doors().tolist() == [[False] * 5]
    step(game, RIGHT)  # agent 0 may still step out of the door
    assert game.pos[0, 0].tolist() == [3, 2]
    step(game, PASS)
    step(game, LEFT)  # and not back in
    assert game.pos[0, 0].tolist() == [3, 2]


def test_other_agents_goal_is_not_a_win():
    game = blank(first_mover=0)
    game.goals[0] = torch.tensor([1, 2])
    place(game, (2, 1), (2, 8))  # agent 0 in door 2, whose goal is agent 1's
    res = step(game, LEFT)
    assert game.pos[0, 0].tolist() == [2, 0]
    torch.testing.assert_close(res.rewards, torch.tensor([[-0.1, 0.0]]))
    assert not res.done.any()
    assert not game.reached.any()


def test_alcove_no_vertical_moves_in_two_leftmost_columns():
    game = blank(batch=6, first_mover=0)
    game.goals[:] = torch.tensor([4, 4])
    # agent 1 holds open the door (row 1 or 3) that a vertical move out of row 2 would enter
    starts = [(2, 1), (2, 1), (2, 0), (2, 0), (2, 2), (2, 1)]
    switch_rows = [1, 3, 1, 3, 1, 2]
    for b, (cell, srow) in enumerate(zip(starts, switch_rows, strict=True)):
        place(game, cell, (srow, 8), b=b)
    game.step(torch.tensor([UP, DOWN, UP, DOWN, UP, RIGHT]))
    # the target doors are open, yet vertical moves in/out of columns 0-1 fail; a vertical
    # move in column 2 and a horizontal move out of the alcove succeed
    assert game.pos[:, 0].tolist() == [[2, 1], [2, 1], [2, 0], [2, 0], [1, 2], [2, 2]]


def test_vertical_move_from_column_two_to_column_two_allowed_and_edges():
    game = blank(batch=4, first_mover=0)
    for b, cell in enumerate([(0, 4), (4, 4), (2, 8), (2, 2)]):
        place(game, cell, (0, 6), b=b)
    game.step(torch.tensor([UP, DOWN, RIGHT, DOWN]))
    assert game.pos[:, 0].tolist() == [[0, 4], [4, 4], [2, 8], [3, 2]]


def test_step_penalty_each_turn_including_pass_and_22_step_limit():
    game = blank(batch=2, first_mover=0)
    game.first_mover[1] = 1
    place(game, (2, 4), (3, 4), b=0)
    place(game, (2, 4), (3, 4), b=1)
    total = torch.zeros(2, 2)
    for t in range(22):
        actor = game.acting_agent()
        res = step(game, PASS if t % 3 else LEFT)
        expected = torch.zeros(2, 2)
        expected[torch.arange(2), actor] = -0.1
        torch.testing.assert_close(res.rewards, expected)
        assert bool(res.done.any()) == (t == 21)
        total += res.rewards
    torch.testing.assert_close(total, torch.full((2, 2), -1.1))
    stats = game.episode_stats()
    assert stats["success"].tolist() == [0.0, 0.0]
    assert stats["length"].tolist() == [22.0, 22.0]
    with pytest.raises(RuntimeError):
        step(game, PASS)


def test_start_cells_never_goals_doors_or_switches():
    B = 2000
    game = make("door", batch_size=B, seed=9)
    game.reset()
    rows, cols = game.pos[:, :, 0], game.pos[:, :, 1]
    assert ((rows >= 0) & (rows < 5)).all()
    assert ((cols >= 2) & (cols <= 7)).all()
    cells = rows * 9 + cols
    assert (cells[:, 0] != cells[:, 1]).all()
    assert len(set(cells.flatten().tolist())) == 30  # every free cell is used over the batch
    assert ((game.goals >= 0) & (game.goals < 5)).all()
    same = game.goals[:, 0] == game.goals[:, 1]
    assert same.any() and (~same).any()  # drawn independently
    assert not game.reached.any() and not game.done.any()
    assert set(game.first_mover.tolist()) == {0, 1}


def test_determinism_of_reset():
    assert_reset_is_seeded(DoorGame, 16, ("pos", "goals", "first_mover"), "pos")
