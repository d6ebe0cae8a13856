"""Scripted reference players: hand-made positions and the yardstick orderings (SPEC §4)."""

from __future__ import annotations

import pytest
import torch

from somlab.games import make
from somlab.games.scripted import (
    SCRIPTED,
    door_position_roles,
    door_roles,
    play_scripted,
    scripted_action,
    scripted_names,
)

COIN_UP, COIN_DOWN, COIN_LEFT, COIN_RIGHT, COIN_PASS = range(5)
R_PASS, R_UP, R_DOWN, R_LEFT, R_RIGHT, R_PICK = range(6)
D_UP, D_DOWN, D_LEFT, D_RIGHT, D_PASS = range(5)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def fresh(name: str, batch: int = 1, actor: int = 0, **options):
    """A reset game whose acting slot is ``actor`` in every episode."""
    game = make(name, batch_size=batch, seed=0, **options)
    game.reset()
    game.first_mover = torch.full((batch,), actor, dtype=torch.long)
    return game


# --------------------------------------------------------------------------- API
def test_names_and_errors():
    assert scripted_names("coin") == ["random", "greedy-own", "greedy-both", "greedy-all"]
    assert scripted_names("recipe") == ["random", "greedy-own"]
    assert scripted_names("door") == ["random", "greedy-own", "greedy-both"]
    assert set(SCRIPTED) == {"coin", "recipe", "door"}
    game = fresh("recipe")
    with pytest.raises(ValueError, match="greedy-own"):
        scripted_action("greedy-both", game, gen())
    with pytest.raises(ValueError, match="unknown game"):
        scripted_names("chess")
    with pytest.raises(ValueError, match="random"):
        play_scripted(game, ("random", "nope"), gen())


@pytest.mark.parametrize("name", ["coin", "recipe", "door"])
def test_random_is_uniform_and_batched(name):
    game = fresh(name, batch=6000)
    actions = scripted_action("random", game, gen())
    assert actions.shape == (6000,) and actions.dtype == torch.long
    freq = torch.bincount(actions, minlength=game.num_actions).float() / 6000
    assert freq.numel() == game.num_actions
    assert (freq - 1 / game.num_actions).abs().max() < 0.03


def test_play_scripted_outputs():
    game = make("coin", batch_size=16, seed=3)
    out = play_scripted(game, ("greedy-own", "random"), gen())
    assert out["return"].shape == (16, 2)
    assert torch.equal(out["return"][:, 0], out["reward"])
    assert {"self", "other", "neither", "reward"} <= set(out)
    assert bool(game.done.all())


# --------------------------------------------------------------------------- Coin
def set_coins(game, coins_per_episode):
    """``coins_per_episode``: list (per episode) of {(row, col): colour}."""
    game.coins.fill_(-1)
    for b, coins in enumerate(coins_per_episode):
        for (r, c), colour in coins.items():
            game.coins[b, r * game.width + c] = colour


def test_coin_greedy_targets():
    game = fresh("coin", batch=3)
    game.goals = torch.tensor([[0, 1]] * 3)  # slot 0 -> colour 0, slot 1 -> colour 1; 2 neither
    game.pos = torch.tensor([[[4, 4], [0, 0]]] * 3)
    # own colour far to the right (3), other's colour up (2), neither colour on the left (1).
    layout = {(4, 7): 0, (2, 4): 1, (4, 3): 2}
    set_coins(game, [layout] * 3)
    assert scripted_action("greedy-own", game, gen()).tolist() == [COIN_RIGHT] * 3
    assert scripted_action("greedy-both", game, gen()).tolist() == [COIN_UP] * 3
    assert scripted_action("greedy-all", game, gen()).tolist() == [COIN_LEFT] * 3
    # Slot 1 acting (goal colour 1) from (2, 0): its own coin is to the right.
    game.first_mover = torch.ones(3, dtype=torch.long)
    game.pos[:, 1] = torch.tensor([2, 0])
    assert scripted_action("greedy-own", game, gen()).tolist() == [COIN_RIGHT] * 3


def test_coin_vectorised_per_episode_and_pass():
    game = fresh("coin", batch=3)
    game.goals = torch.tensor([[0, 1], [2, 0], [1, 2]])
    game.pos = torch.tensor([[[3, 3], [7, 7]], [[3, 3], [7, 7]], [[3, 3], [7, 7]]])
    set_coins(game, [{(0, 3): 0}, {(6, 3): 2}, {(3, 5): 0}])  # episode 2: no colour-1 coin
    assert scripted_action("greedy-own", game, gen()).tolist() == [COIN_UP, COIN_DOWN, COIN_PASS]
    game.coins.fill_(-1)
    for name in ("greedy-own", "greedy-both", "greedy-all"):
        assert scripted_action(name, game, gen()).tolist() == [COIN_PASS] * 3


def test_coin_random_axis_and_ties():
    batch = 4000
    game = fresh("coin", batch=batch)
    game.goals = torch.tensor([[0, 1]] * batch)
    game.pos = torch.tensor([[[4, 4], [0, 0]]] * batch)
    set_coins(game, [{(2, 6): 0}] * batch)  # up-right: both axes reduce the distance
    acts = scripted_action("greedy-own", game, gen())
    assert set(acts.tolist()) == {COIN_UP, COIN_RIGHT}
    assert abs((acts == COIN_UP).float().mean().item() - 0.5) < 0.05
    set_coins(game, [{(4, 1): 0, (4, 7): 0}] * batch)  # two own coins at distance 3
    acts = scripted_action("greedy-own", game, gen())
    assert set(acts.tolist()) == {COIN_LEFT, COIN_RIGHT}
    assert abs((acts == COIN_LEFT).float().mean().item() - 0.5) < 0.05


def test_coin_greedy_collects_its_coins():
    game = fresh("coin")
    game.goals = torch.tensor([[0, 1]])
    game.pos = torch.tensor([[[0, 0], [7, 7]]])
    set_coins(game, [{(0, 3): 0, (2, 3): 0}])
    g = gen()
    for _ in range(game.max_steps):
        game.step(scripted_action("greedy-own", game, g))
    assert game.collected[0, 0, 0].item() == 2


# --------------------------------------------------------------------------- Recipe
def test_recipe_greedy_own_walks_picks_and_passes():
    game = fresh("recipe", batch=4)
    game.goals = torch.tensor([[0, 2]] * 4)  # slot 0 needs sun, sun, star
    game.items.fill_(-1)
    game.picked.zero_()
    game.items[:, 1, 1] = 2  # a moon: not needed by slot 0
    game.items[:, 1, 4] = 1  # a star: needed
    game.pos = torch.tensor([[[1, 1], [0, 5]]] * 4)
    game.pos[1, 0] = torch.tensor([1, 4])  # ep 1: standing on the star
    game.picked[2, 0] = torch.tensor([2, 1, 0, 0])  # ep 2: recipe complete
    game.picked[3, 0] = torch.tensor([2, 0, 0, 0])  # ep 3: needs only the star
    game.items[3, 1, 4] = -1  # ... and none is left
    acts = scripted_action("greedy-own", game, gen())
    # ep 0 stands on the unneeded moon and walks right towards the star; ep 1 picks.
    assert acts.tolist() == [R_RIGHT, R_PICK, R_PASS, R_PASS]


def test_recipe_greedy_own_prefers_still_missing_type():
    game = fresh("recipe")
    game.goals = torch.tensor([[0, 2]])
    game.items.fill_(-1)
    game.items[0, 0, 2] = 1  # star, near
    game.items[0, 3, 2] = 0  # sun, far
    game.pos = torch.tensor([[[0, 0], [3, 5]]])
    game.picked[0, 0] = torch.tensor([0, 1, 0, 0])  # the star is already in hand
    assert scripted_action("greedy-own", game, gen()).item() in (R_DOWN, R_RIGHT)
    game.picked[0, 0] = torch.tensor([0, 0, 0, 0])
    assert scripted_action("greedy-own", game, gen()).item() == R_RIGHT


# --------------------------------------------------------------------------- Door
def test_door_greedy_own_waits_enters_and_reaches():
    game = fresh("door", batch=4)
    game.goals = torch.tensor([[2, 0]] * 4)
    game.pos = torch.tensor(
        [
            [[2, 2], [0, 5]],  # beside its door, closed -> wait
            [[2, 2], [2, 8]],  # beside its door, other on switch 2 -> enter
            [[2, 1], [0, 5]],  # in the door -> step onto the goal
            [[2, 6], [0, 5]],  # same row, far -> walk left
        ]
    )
    assert scripted_action("greedy-own", game, gen()).tolist() == [D_PASS, D_LEFT, D_LEFT, D_LEFT]
    game.pos = torch.tensor([[[4, 2], [0, 5]]] * 4)  # below the door cell: only up helps
    assert scripted_action("greedy-own", game, gen()).tolist() == [D_UP] * 4
    game.pos = torch.tensor([[[0, 1], [0, 5]]] * 4)  # in a wrong alcove: leave it first
    assert scripted_action("greedy-own", game, gen()).tolist() == [D_RIGHT] * 4


def test_door_greedy_both_roles_and_switch():
    game = fresh("door", batch=3)
    game.goals = torch.tensor([[1, 3], [1, 3], [1, 3]])
    game.pos = torch.tensor(
        [
            [[1, 3], [3, 7]],  # slot 0 nearer its door (2 vs 6): slot 0 goes, slot 1 switches
            [[1, 7], [3, 3]],  # slot 1 nearer: slot 1 goes, slot 0 switches
            [[1, 4], [3, 4]],  # tie (3 vs 3): slot 0 goes
        ]
    )
    game.t = 0
    assert door_roles(game).tolist() == [0, 1, 0]
    acts = scripted_action("greedy-both", game, gen())
    # ep 0: slot 0 goes left to its door; ep 1: slot 0 heads to switch 3 (down or right is
    # fine, it is at column 7 row 1); ep 2: slot 0 goes left.
    assert acts[0].item() == D_LEFT and acts[2].item() == D_LEFT
    assert acts[1].item() in (D_DOWN, D_RIGHT)
    game.first_mover = torch.ones(3, dtype=torch.long)  # slot 1 acting
    acts = scripted_action("greedy-both", game, gen())
    # ep 0: slot 1 (at 3,7) heads to switch 1: up or right; ep 1: slot 1 goes left.
    assert acts[0].item() in (D_UP, D_RIGHT) and acts[1].item() == D_LEFT
    game.pos[0, 1] = torch.tensor([1, 8])  # slot 1 on switch 1: stays
    assert scripted_action("greedy-both", game, gen())[0].item() == D_PASS


def test_door_greedy_both_roles_are_fixed_for_the_episode():
    game = fresh("door")
    game.goals = torch.tensor([[1, 3]])
    game.pos = torch.tensor([[[1, 4], [3, 4]]])  # tie: slot 0 goes
    assert door_roles(game).tolist() == [0]
    game.t = 3
    game.pos = torch.tensor([[[1, 7], [3, 3]]])  # slot 1 now nearer: roles do not flip
    assert door_roles(game).tolist() == [0]
    game.goals = torch.tensor([[1, 3]])  # a new episode's goals: roles from the positions now
    assert door_roles(game).tolist() == [1]


def played_door_episode(player: str, goals: list[int], pos: list[list[int]]):
    """A fresh one-episode Door game from the hand-made ``goals`` and positions ``pos``,
    played to its end with ``player`` in both slots."""
    game = fresh("door")
    game.goals = torch.tensor([goals])
    game.pos = torch.tensor([pos])
    g = gen()
    while not bool(game.done.all()):
        game.step(scripted_action(player, game, g))
    return game


def test_door_greedy_both_solves_a_hand_made_episode():
    game = played_door_episode("greedy-both", goals=[0, 4], pos=[[0, 3], [4, 6]])
    # slot 1 needs 6 moves to switch 0, then slot 0 two more (door, goal): 2 * 8 steps at most
    assert bool(game.reached[0]) and game.ended_at[0].item() <= 16


# --------------------------------------------------------------------------- yardsticks
def mean_stat(name, players, key, **options):
    game = make(name, batch_size=2000, seed=0, **options)
    return play_scripted(game, players, gen(0))[key].float().mean().item()


def test_coin_yardstick_ordering():
    rewards = {p: mean_stat("coin", (p, p), "reward") for p in scripted_names("coin")}
    print("coin mean reward (both slots the same player):", rewards)
    assert rewards["greedy-both"] > rewards["greedy-own"] > rewards["random"]
    assert 0.4 < rewards["random"] < 1.4


def test_recipe_greedy_crafts_without_overlap():
    crafted = mean_stat("recipe", ("greedy-own", "greedy-own"), "crafted", overlap=False)
    unneeded = mean_stat("recipe", ("greedy-own", "greedy-own"), "unneeded", overlap=False)
    random_crafted = mean_stat("recipe", ("random", "random"), "crafted", overlap=False)
    print(f"recipe overlap=False crafted: greedy-own {crafted:.3f}, random {random_crafted:.3f}")
    assert crafted > 0.95 and unneeded == 0.0
    assert random_crafted < 0.05


def test_door_yardsticks():
    both = mean_stat("door", ("greedy-both", "greedy-both"), "success")
    rand = mean_stat("door", ("random", "random"), "success")
    print(f"door success: greedy-both {both:.3f}, random {rand:.3f}")
    assert both > 0.9
    assert rand < 0.05


# --------------------------------------------------------------------------- bounds (#29)
def recipe_position(goals, actor=0):
    """A Recipe position with slot ``actor`` acting at (1, 0) and slot 1 - actor at (1, 5):
    a sun at (0, 1), a star at (3, 1) and a moon at (1, 2) on the left half; nothing else."""
    game = fresh("recipe", actor=actor)
    game.goals = torch.tensor([goals])
    game.items.fill_(-1)
    game.picked.zero_()
    game.items[0, 0, 1] = 0  # sun: up-right, distance 2
    game.items[0, 3, 1] = 1  # star: down-right, distance 3
    game.items[0, 1, 2] = 2  # moon: right, distance 2
    game.pos = torch.tensor([[[1, 0], [1, 5]]])
    if actor == 1:
        game.pos = game.pos.flip(1)
    return game


def test_recipe_single_and_doubled_first_pick_their_type_first():
    # slot 0's recipe 0 needs sun, sun, star: its single type is the star, its doubled the sun.
    game = recipe_position([0, 1])
    assert scripted_action("greedy-own", game, gen()).item() in (R_UP, R_RIGHT)  # sun nearer
    assert scripted_action("single-first", game, gen()).item() in (R_DOWN, R_RIGHT)  # star
    game.pos[0, 0] = torch.tensor([2, 1])  # now the star is nearer (1) than the sun (2)
    assert scripted_action("doubled-first", game, gen()).item() == R_UP  # the sun all the same
    assert scripted_action("single-first", game, gen()).item() == R_DOWN
    # once its first type is held (or gone), it plays greedy-own: the nearest needed item
    game.picked[0, 0] = torch.tensor([0, 1, 0, 0])
    assert scripted_action("single-first", game, gen()).item() == R_UP
    game.picked.zero_()
    game.items[0, 0, 1] = -1  # no sun left on the board: doubled-first takes the star
    assert scripted_action("doubled-first", game, gen()).item() == R_DOWN
    game.pos[0, 0] = torch.tensor([3, 1])  # standing on the star: picks it
    assert scripted_action("doubled-first", game, gen()).item() == R_PICK


def test_recipe_oracle_takes_the_shared_type_first_in_either_role():
    # recipes 0 (sun, sun, star) and 1 (star, star, moon) share the star: slot 0 needs one.
    game = recipe_position([0, 1])
    assert scripted_action("oracle", game, gen()).item() in (R_DOWN, R_RIGHT)  # the star
    # recipes 0 and 3 (lightning, lightning, sun) share the sun, slot 0's doubled type
    game.goals = torch.tensor([[0, 3]])
    game.pos[0, 0] = torch.tensor([2, 1])  # the star is nearer, the sun still wanted first
    assert scripted_action("oracle", game, gen()).item() == R_UP
    # slot 1 acting with recipe 1 against slot 0's 0: the shared star, which it needs twice
    game = recipe_position([0, 1], actor=1)
    assert scripted_action("oracle", game, gen()).item() in (R_DOWN, R_RIGHT)
    assert scripted_action("doubled-first", game, gen()).item() in (R_DOWN, R_RIGHT)
    assert scripted_action("single-first", game, gen()).item() == R_RIGHT  # the moon


def test_recipe_oracle_bounds_the_others():
    # the oracle never loses a cell to the same opponent that another slot-0 player wins
    for opponent in ("greedy-own", "doubled-first"):
        oracle = mean_stat("recipe", ("oracle", opponent), "crafted")
        for player in ("greedy-own", "single-first", "doubled-first"):
            assert oracle >= mean_stat("recipe", (player, opponent), "crafted") - 0.02


def test_door_by_position_roles_read_no_goal():
    game = fresh("door", batch=3)
    game.pos = torch.tensor(
        [
            [[1, 3], [3, 7]],  # slot 0 in the smaller column: it goes
            [[1, 7], [3, 3]],  # slot 1 goes
            [[1, 4], [3, 4]],  # tie: slot 0 goes
        ]
    )
    game.t = 0
    game.goals = torch.tensor([[1, 3]] * 3)
    assert door_position_roles(game).tolist() == [0, 1, 0]
    game.goals = torch.tensor([[4, 0]] * 3)  # other goals, same positions: same roles
    assert door_position_roles(game).tolist() == [0, 1, 0]
    game.t = 3
    game.pos[0] = torch.tensor([[1, 7], [3, 3]])  # roles stay fixed within the episode
    assert door_position_roles(game).tolist() == [0, 1, 0]


def test_door_by_position_sitter_follows_the_goers_row():
    game = fresh("door", batch=2, actor=1)  # slot 1 sits (column 7 > 3)
    game.goals = torch.tensor([[1, 4], [3, 0]])
    game.pos = torch.tensor([[[1, 3], [3, 7]], [[1, 3], [3, 7]]])
    game.t = 0
    acts = scripted_action("by-position", game, gen())
    assert set(acts.tolist()) <= {
        D_UP,
        D_RIGHT,
    }  # towards (1, 8): the goer's row, whatever its goal
    game.pos[:, 1] = torch.tensor([3, 8])  # on switch 3, the goer in row 1: go up the column
    assert scripted_action("by-position", game, gen()).tolist() == [D_UP, D_UP]
    game.pos[:, 1] = torch.tensor([1, 8])  # on the goer's row: stays
    assert scripted_action("by-position", game, gen()).tolist() == [D_PASS, D_PASS]


def test_door_by_position_solves_a_hand_made_episode():
    game = played_door_episode("by-position", goals=[0, 4], pos=[[2, 3], [4, 6]])
    assert bool(game.reached[0]) and game.ended_at[0].item() <= 22


def test_door_by_position_matches_greedy_both():
    both = mean_stat("door", ("greedy-both", "greedy-both"), "success")
    blind = mean_stat("door", ("by-position", "by-position"), "success")
    assert blind > 0.97 and abs(blind - both) < 0.02
