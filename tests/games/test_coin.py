"""Coin game rules (SPEC §3, paper §4.1) on hand-made positions."""

from __future__ import annotations

import pytest
import torch

from somlab.games import CoinGame, make
from somlab.games.coin import coin_reward
from tests.games import assert_reset_is_seeded

UP, DOWN, LEFT, RIGHT, PASS = range(5)


def blank(batch: int = 1, first_mover: int = 0) -> CoinGame:
    """A reset Coin game with no coins, nothing collected, goals (0, 1) and the given mover."""
    game = CoinGame(batch, seed=0)
    game.reset()
    game.coins.fill_(-1)
    game.collected.zero_()
    game.goals[:] = torch.tensor([0, 1])
    game.first_mover.fill_(first_mover)
    return game


def put_coin(game: CoinGame, row: int, col: int, colour: int, b: int = 0) -> None:
    game.coins[b, row * game.width + col] = colour


def act(game: CoinGame, action: int):
    return game.step(torch.full((game.batch_size,), action))


# --------------------------------------------------------------------------- reward


def test_coin_reward_hand_computed():
    goals = torch.tensor([[0, 1], [2, 0], [0, 1], [1, 2], [1, 0]])
    collected = torch.tensor(
        [
            # agent 0: 2 of its colour (0) and 1 neither (2); agent 1: 1 of agent 0's colour
            # -> n_0 = 3, n_1 = 0, n_neither = 1 -> 9 + 0 - 1
            [[2, 0, 1], [1, 0, 0]],
            # goals 2 and 0, neither 1: n_2 = 3, n_0 = 1, n_1 = 3 -> 9 + 1 - 9
            [[1, 0, 2], [0, 3, 1]],
            # nothing collected
            [[0, 0, 0], [0, 0, 0]],
            # only neither (colour 0): 4 coins -> -16
            [[0, 0, 0], [4, 0, 0]],
            # each collects only its own colour: n_1 = 2, n_0 = 3 -> 4 + 9
            [[0, 2, 0], [3, 0, 0]],
        ]
    )
    r = coin_reward(collected, goals)
    assert r.dtype.is_floating_point
    assert r.tolist() == [8.0, 1.0, 0.0, -16.0, 13.0]
    # symmetric in the slots: swapping the slots (goals and counts) changes nothing
    assert coin_reward(collected.flip(1), goals.flip(1)).tolist() == r.tolist()


def test_reward_to_both_at_last_step_only():
    game = blank(first_mover=0)
    game.goals[0] = torch.tensor([0, 1])
    game.pos[0] = torch.tensor([[0, 0], [7, 7]])
    put_coin(game, 0, 1, 0)  # agent 0's colour
    put_coin(game, 0, 2, 0)
    put_coin(game, 0, 3, 2)  # neither
    put_coin(game, 7, 6, 0)  # agent 0's colour, collected by agent 1
    plan0 = [RIGHT, RIGHT, RIGHT] + [PASS] * 7
    plan1 = [LEFT] + [PASS] * 9
    for t in range(20):
        assert game.acting_agent().item() == t % 2
        action = plan0[t // 2] if t % 2 == 0 else plan1[t // 2]
        res = act(game, action)
        if t < 19:
            assert res.rewards.tolist() == [[0.0, 0.0]]
            assert not res.done.item()
        else:
            assert res.rewards.tolist() == [[8.0, 8.0]]
            assert res.done.item()
    assert game.collected[0].tolist() == [[2, 0, 1], [1, 0, 0]]
    stats = game.episode_stats()
    assert stats["reward"].tolist() == [8.0]


def test_twenty_steps_then_done():
    game = make("coin", batch_size=3, seed=1)
    game.reset()
    assert game.max_steps == 20
    for t in range(20):
        res = act(game, PASS)
        assert bool(res.done.all()) == (t == 19)
        assert bool(res.done.any()) == (t == 19)
    with pytest.raises(RuntimeError):
        act(game, PASS)


# --------------------------------------------------------------------------- moves


def test_stepping_onto_coin_collects_it_for_the_actor():
    game = blank(first_mover=0)
    game.pos[0] = torch.tensor([[3, 3], [5, 5]])
    put_coin(game, 2, 3, 1)  # agent 1's colour, collected by agent 0
    put_coin(game, 5, 4, 0)  # agent 0's colour, collected by agent 1
    put_coin(game, 6, 6, 2)  # untouched
    res = act(game, UP)  # agent 0
    assert res.rewards.tolist() == [[0.0, 0.0]]
    assert game.pos[0].tolist() == [[2, 3], [5, 5]]
    assert game.coins[0, 2 * 8 + 3].item() == -1
    assert game.collected[0].tolist() == [[0, 1, 0], [0, 0, 0]]
    act(game, LEFT)  # agent 1
    assert game.pos[0].tolist() == [[2, 3], [5, 4]]
    assert game.coins[0, 5 * 8 + 4].item() == -1
    assert game.collected[0].tolist() == [[0, 1, 0], [1, 0, 0]]
    assert (game.coins[0] >= 0).sum().item() == 1
    assert game.coins[0, 6 * 8 + 6].item() == 2
    # moving back over the emptied cell collects nothing more
    act(game, DOWN)  # agent 0 -> (3, 3)
    act(game, RIGHT)  # agent 1 -> (5, 5)
    act(game, UP)  # agent 0 -> (2, 3)
    assert game.collected[0].tolist() == [[0, 1, 0], [1, 0, 0]]
    stats = game.episode_stats()
    assert stats["self"].tolist() == [[0.0, 0.0]]
    assert stats["other"].tolist() == [[1.0, 1.0]]
    assert stats["neither"].tolist() == [[0.0, 0.0]]


def test_move_directions():
    game = blank(batch=4, first_mover=0)
    game.pos[:, 0] = torch.tensor([3, 3])
    game.pos[:, 1] = torch.tensor([7, 7])
    game.step(torch.tensor([UP, DOWN, LEFT, RIGHT]))
    assert game.pos[:, 0].tolist() == [[2, 3], [4, 3], [3, 2], [3, 4]]
    assert game.pos[:, 1].tolist() == [[7, 7]] * 4


def test_moving_off_the_grid_leaves_agent_in_place():
    game = blank(batch=5, first_mover=0)
    game.pos[:, 0] = torch.tensor([[0, 0], [0, 0], [7, 7], [7, 7], [0, 0]])
    game.pos[:, 1] = torch.tensor([4, 4])
    put_coin(game, 1, 0, 2, b=0)  # a coin next to the agent is not collected by a failed move
    res = game.step(torch.tensor([UP, LEFT, DOWN, RIGHT, RIGHT]))
    assert game.pos[:, 0].tolist() == [[0, 0], [0, 0], [7, 7], [7, 7], [0, 1]]
    assert game.pos[:, 1].tolist() == [[4, 4]] * 5
    assert res.rewards.abs().sum().item() == 0.0
    assert game.collected.sum().item() == 0
    assert game.coins[0, 8].item() == 2


def test_pass_does_nothing():
    game = make("coin", batch_size=16, seed=3)
    game.reset()
    pos, coins, collected = game.pos.clone(), game.coins.clone(), game.collected.clone()
    for _ in range(4):
        res = act(game, PASS)
        assert res.rewards.abs().sum().item() == 0.0
    assert torch.equal(game.pos, pos)
    assert torch.equal(game.coins, coins)
    assert torch.equal(game.collected, collected)


def test_agents_may_share_a_cell():
    game = blank(first_mover=1)
    game.pos[0] = torch.tensor([[4, 4], [4, 5]])
    act(game, LEFT)  # agent 1 onto agent 0's cell
    assert game.pos[0].tolist() == [[4, 4], [4, 4]]


# --------------------------------------------------------------------------- turns


def test_alternation_with_random_first_mover():
    game = make("coin", batch_size=256, seed=5)
    game.reset()
    fm = game.first_mover.clone()
    assert set(fm.tolist()) == {0, 1}
    gen = torch.Generator().manual_seed(0)
    moves = torch.zeros(256, 2, dtype=torch.long)
    for t in range(20):
        actor = game.acting_agent()
        assert torch.equal(actor, (fm + t) % 2)
        before = game.pos.clone()
        actions = torch.randint(0, 4, (256,), generator=gen)  # always a real move
        game.step(actions)
        other = 1 - actor
        ar = torch.arange(256)
        # the other agent never moves
        assert torch.equal(game.pos[ar, other], before[ar, other])
        moves[ar, actor] += 1
    assert (moves == 10).all()


# --------------------------------------------------------------------------- reset


def test_reset_layout():
    B = 200
    game = make("coin", batch_size=B, seed=7)
    game.reset()
    assert game.t == 0
    assert not game.done.any()
    assert game.coins.shape == (B, 64)
    assert game.pos.shape == (B, 2, 2)
    assert game.goals.shape == (B, 2)
    assert ((game.coins >= 0).sum(1) == 12).all()
    assert ((game.coins >= -1) & (game.coins <= 2)).all()
    for c in range(3):
        assert ((game.coins == c).sum(1) == 4).all()
    assert ((game.pos >= 0) & (game.pos < 8)).all()
    cells = game.pos[:, :, 0] * 8 + game.pos[:, :, 1]
    assert (cells[:, 0] != cells[:, 1]).all()
    under = game.coins.gather(1, cells)
    assert (under == -1).all()
    assert (game.goals[:, 0] != game.goals[:, 1]).all()
    assert ((game.goals >= 0) & (game.goals <= 2)).all()
    # every ordered pair of distinct goals occurs over the batch
    pairs = {tuple(g) for g in game.goals.tolist()}
    assert pairs == {(a, b) for a in range(3) for b in range(3) if a != b}
    assert game.collected.sum().item() == 0


def test_episode_stats_self_other_neither():
    game = blank(batch=2)
    game.goals[:] = torch.tensor([[0, 1], [2, 0]])
    game.collected[:] = torch.tensor([[[2, 0, 1], [1, 0, 0]], [[1, 3, 0], [2, 0, 4]]])
    stats = game.episode_stats()
    assert stats["self"].tolist() == [[2.0, 0.0], [0.0, 2.0]]
    assert stats["other"].tolist() == [[0.0, 1.0], [1.0, 4.0]]
    assert stats["neither"].tolist() == [[1.0, 0.0], [3.0, 0.0]]
    # episode 1: n_2 = 4, n_0 = 3, n_1 = 3 -> 16 + 9 - 9
    assert stats["reward"].tolist() == [8.0, 16.0]


def test_determinism_of_reset():
    assert_reset_is_seeded(CoinGame, 8, ("coins", "pos", "goals", "first_mover"), "coins")


def test_incremental_reward_pays_each_collection_and_sums_to_the_paper_reward():
    game = CoinGame(1, seed=0, reward_timing="incremental")
    game.reset()
    game.coins.fill_(-1)
    game.collected.zero_()
    game.goals[:] = torch.tensor([0, 1])
    game.first_mover.fill_(0)
    game.pos[0] = torch.tensor([[0, 0], [7, 7]])
    put_coin(game, 0, 1, 0)  # agent 0's colour, taken at t=0: R 0 -> 1
    put_coin(game, 7, 6, 0)  # agent 0's colour, taken by agent 1 at t=1: R 1 -> 4
    put_coin(game, 0, 2, 0)  # t=2: R 4 -> 9
    put_coin(game, 0, 3, 2)  # neither, t=4: R 9 -> 8
    plan0 = [RIGHT, RIGHT, RIGHT] + [PASS] * 7
    plan1 = [LEFT] + [PASS] * 9
    expected = {0: 1.0, 1: 3.0, 2: 5.0, 4: -1.0}
    total = torch.zeros(1, 2)
    for t in range(20):
        action = plan0[t // 2] if t % 2 == 0 else plan1[t // 2]
        res = act(game, action)
        assert res.rewards.tolist() == [[expected.get(t, 0.0)] * 2], t
        total += res.rewards
    assert total.tolist() == [[8.0, 8.0]]
    assert game.episode_stats()["reward"].tolist() == [8.0]


def test_incremental_and_end_rewards_give_equal_returns_on_random_play():
    from somlab.games.scripted import play_scripted

    returns = {}
    for timing in ("end", "incremental"):
        game = CoinGame(500, seed=3, reward_timing=timing)
        out = play_scripted(game, ("random", "greedy-all"), torch.Generator().manual_seed(4))
        returns[timing] = out["return"]
        assert torch.equal(out["return"][:, 0], out["reward"])
    assert torch.equal(returns["end"], returns["incremental"])


def test_unknown_reward_timing_is_refused():
    with pytest.raises(ValueError, match="reward_timing"):
        CoinGame(1, reward_timing="sometimes")
