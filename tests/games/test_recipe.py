"""Recipe game rules (SPEC §3, paper §4.2) on hand-made positions."""

from __future__ import annotations

import pytest
import torch

from somlab.games import RecipeGame, make
from somlab.games.recipe import RECIPE_NEEDS, recipe_reward
from tests.games import assert_reset_is_seeded

PASS, UP, DOWN, LEFT, RIGHT, PICK = range(6)
SUN, STAR, MOON, LIGHTNING = range(4)


def blank(batch: int = 1, first_mover: int = 0, **options) -> RecipeGame:
    """A reset Recipe game with no items, nothing picked, recipes (0, 1), the given mover."""
    game = RecipeGame(batch, seed=0, **options)
    game.reset()
    game.items.fill_(-1)
    game.picked.zero_()
    game.crafted.zero_()
    game.goals[:] = torch.tensor([0, 1])
    game.first_mover.fill_(first_mover)
    return game


def play(game: RecipeGame, plan0: list[int], plan1: list[int]) -> list:
    """Plays the per-agent plans (padded with passes) until step 50; returns the StepResults."""
    results = []
    k = [0, 0]
    plans = (plan0, plan1)
    while game.t < game.max_steps:
        a = int(game.acting_agent()[0])
        action = plans[a][k[a]] if k[a] < len(plans[a]) else PASS
        k[a] += 1
        results.append(game.step(torch.full((game.batch_size,), action)))
    return results


def play_two_rows(game: RecipeGame) -> list:
    """Recipes (0, 1) (agent 0: sun, sun, star; agent 1: star, star, moon), agent 0 on row 0
    over sun, moon, lightning and agent 1 on row 3 over star, star, moon, sun; each walks
    right and picks, agent 0 three items, agent 1 four. Returns the StepResults."""
    game.pos[0] = torch.tensor([[0, 0], [3, 0]])
    for col, kind in enumerate([SUN, MOON, LIGHTNING], start=1):
        game.items[0, 0, col] = kind
    for col, kind in enumerate([STAR, STAR, MOON, SUN], start=1):
        game.items[0, 3, col] = kind
    walk = [RIGHT, PICK] * 4
    return play(game, walk[:6], walk)


def test_recipes_table():
    assert RECIPE_NEEDS.tolist() == [[2, 1, 0, 0], [0, 2, 1, 0], [0, 0, 2, 1], [1, 0, 0, 2]]


def test_recipe_reward_direct():
    picked = torch.tensor(
        [
            [[2, 1, 0, 0], [0, 0, 0, 0]],  # recipe 0 held exactly; nothing
            [[3, 1, 0, 0], [0, 1, 1, 1]],  # one sun too many; star+moon+lightning for recipe 1
            [[0, 0, 1, 1], [1, 0, 0, 0]],  # two unneeded; sun unneeded for recipe 1
        ]
    )
    crafted = torch.tensor([[True, False], [True, False], [False, False]])
    recipes = torch.tensor([[0, 1], [0, 1], [0, 1]])
    r = recipe_reward(picked, crafted, recipes)
    expected = torch.tensor([[1.0, 0.0], [0.9, -0.1], [-0.2, -0.1]])
    torch.testing.assert_close(r, expected)


def test_move_directions_and_grid_edges():
    game = blank(batch=7)
    game.pos[:, 0] = torch.tensor([1, 2])
    game.pos[:, 1] = torch.tensor([3, 5])
    game.pos[5, 0] = torch.tensor([0, 0])
    game.pos[6, 0] = torch.tensor([3, 5])
    game.step(torch.tensor([PASS, UP, DOWN, LEFT, RIGHT, UP, DOWN]))
    assert game.pos[:, 0].tolist() == [[1, 2], [0, 2], [2, 2], [1, 1], [1, 3], [0, 0], [3, 5]]
    assert game.pos[:, 1].tolist() == [[3, 5]] * 7


def test_crafting_when_holding_all_recipe_items_and_reward_at_step_50():
    game = blank(first_mover=0)
    game.pos[0] = torch.tensor([[0, 0], [3, 5]])
    game.items[0, 0, 1] = SUN
    game.items[0, 0, 2] = SUN
    game.items[0, 0, 3] = STAR
    game.items[0, 3, 4] = STAR  # left for agent 1
    plan0 = [RIGHT, PICK, RIGHT, PICK]
    play_steps = []
    for action in plan0:
        play_steps.append(game.step(torch.tensor([action])))
        play_steps.append(game.step(torch.tensor([PASS])))  # agent 1
    assert game.picked[0].tolist() == [[2, 0, 0, 0], [0, 0, 0, 0]]
    assert game.crafted[0].tolist() == [False, False]
    assert game.items[0, 0, 1].item() == -1 and game.items[0, 0, 2].item() == -1
    game.step(torch.tensor([RIGHT]))
    game.step(torch.tensor([PASS]))
    assert game.crafted[0].tolist() == [False, False]  # standing on the star is not holding it
    game.step(torch.tensor([PICK]))
    assert game.picked[0].tolist() == [[2, 1, 0, 0], [0, 0, 0, 0]]
    assert game.crafted[0].tolist() == [True, False]
    assert game.items[0, 0, 3].item() == -1
    assert game.items[0, 3, 4].item() == STAR
    assert (game.items[0] >= 0).sum().item() == 1
    rest = play(game, [], [])
    for res in play_steps + rest[:-1]:
        assert res.rewards.abs().sum().item() == 0.0
        assert not res.done.any()
    assert game.t == 50
    torch.testing.assert_close(rest[-1].rewards, torch.tensor([[1.0, 0.0]]))
    assert rest[-1].done.all()
    with pytest.raises(RuntimeError):
        game.step(torch.tensor([PASS]))
    stats = game.episode_stats()
    assert stats["crafted"].tolist() == [[1.0, 0.0]]
    assert stats["unneeded"].tolist() == [[0.0, 0.0]]


def test_unneeded_penalty_per_picked_item():
    game = blank(first_mover=1)
    results = play_two_rows(game)
    assert game.picked[0].tolist() == [[1, 0, 1, 1], [1, 2, 1, 0]]
    assert game.crafted[0].tolist() == [False, True]
    assert (game.items[0] >= 0).sum().item() == 0
    for res in results[:-1]:
        assert res.rewards.abs().sum().item() == 0.0
    # agent 0: moon and lightning unneeded -> -0.2; agent 1: crafted, sun unneeded -> 0.9
    torch.testing.assert_close(results[-1].rewards, torch.tensor([[-0.2, 0.9]]))
    stats = game.episode_stats()
    assert stats["unneeded"].tolist() == [[2.0, 1.0]]
    assert stats["crafted"].tolist() == [[0.0, 1.0]]
    torch.testing.assert_close(stats["reward"], torch.tensor([[-0.2, 0.9]]))


def test_pick_on_empty_cell_does_nothing_and_moving_onto_an_item_does_not_pick():
    game = blank(first_mover=0)
    game.pos[0] = torch.tensor([[1, 0], [2, 5]])
    game.items[0, 1, 1] = MOON
    before = game.items.clone()
    game.step(torch.tensor([PICK]))  # agent 0 on an empty cell, next to the moon
    game.step(torch.tensor([PICK]))  # agent 1 on an empty cell
    assert game.picked.sum().item() == 0
    assert torch.equal(game.items, before)
    game.step(torch.tensor([RIGHT]))  # agent 0 onto the moon, no pick
    assert game.pos[0, 0].tolist() == [1, 1]
    assert game.picked.sum().item() == 0
    assert game.items[0, 1, 1].item() == MOON
    game.step(torch.tensor([PASS]))
    game.step(torch.tensor([PICK]))
    assert game.picked[0].tolist() == [[0, 0, 1, 0], [0, 0, 0, 0]]
    game.step(torch.tensor([PASS]))
    game.step(torch.tensor([PICK]))  # the cell is empty now
    assert game.picked[0].tolist() == [[0, 0, 1, 0], [0, 0, 0, 0]]


def test_adversarial_variant_always_has_a_scarce_shared_type():
    B = 2000
    game = make("recipe", batch_size=B, seed=2)
    game.reset()
    needs = RECIPE_NEEDS[game.goals]  # [B, 2, 4]
    shared = (needs[:, 0] > 0) & (needs[:, 1] > 0)  # [B, 4]
    assert (shared.sum(1) == 1).all()
    total = needs.sum(1)  # [B, 4]
    assert (total[shared] == 3).all()
    exist = torch.stack([(game.items == k).sum((1, 2)) for k in range(4)], 1)
    assert (exist[shared] == 2).all()
    assert (game.goals[:, 0] != game.goals[:, 1]).all()
    # every recipe occurs for each slot, and both partners (r - 1 and r + 1) occur
    for s in (0, 1):
        assert set(game.goals[:, s].tolist()) == {0, 1, 2, 3}
    diff = set(((game.goals[:, 1] - game.goals[:, 0]) % 4).tolist())
    assert diff == {1, 3}


def test_same_recipe_option():
    game = make("recipe", batch_size=2000, seed=2, allow_same_recipe=True)
    game.reset()
    diff = set(((game.goals[:, 1] - game.goals[:, 0]) % 4).tolist())
    assert diff == {0, 1, 3}


def test_no_overlap_variant_shares_no_type():
    game = make("recipe", batch_size=2000, seed=2, overlap=False)
    game.reset()
    needs = RECIPE_NEEDS[game.goals]
    shared = (needs[:, 0] > 0) & (needs[:, 1] > 0)
    assert not shared.any()
    assert (((game.goals[:, 1] - game.goals[:, 0]) % 4) == 2).all()


def test_mirror_symmetric_layout():
    B = 500
    game = make("recipe", batch_size=B, seed=4)
    game.reset()
    assert game.items.shape == (B, 4, 6)
    # agents: same row, columns 0 and 5, side random
    assert (game.pos[:, 0, 0] == game.pos[:, 1, 0]).all()
    cols = game.pos[:, :, 1]
    assert (cols.sort(1).values == torch.tensor([0, 5])).all()
    assert set(cols[:, 0].tolist()) == {0, 5}
    assert set(game.pos[:, 0, 0].tolist()) == {0, 1, 2, 3}
    # 8 items, 2 of each type; none in the outer columns
    assert ((game.items >= 0).sum((1, 2)) == 8).all()
    for k in range(4):
        assert ((game.items == k).sum((1, 2)) == 2).all()
        # exactly one of each type in columns 1-2
        assert ((game.items[:, :, 1:3] == k).sum((1, 2)) == 1).all()
    assert (game.items[:, :, [0, 5]] == -1).all()
    # mirror image: (r, c) and (r, 5 - c) hold the same thing
    assert torch.equal(game.items, game.items.flip(2))
    for c in (1, 2):
        assert torch.equal(game.items[:, :, c], game.items[:, :, 5 - c])
    assert game.picked.sum().item() == 0 and not game.crafted.any()


def test_fifty_steps_then_done():
    game = make("recipe", batch_size=4, seed=0)
    game.reset()
    assert game.max_steps == 50
    for t in range(50):
        res = game.step(torch.full((4,), PASS))
        assert bool(res.done.all()) == (t == 49)
        assert bool(res.done.any()) == (t == 49)
        if t == 49:
            assert res.rewards.abs().sum().item() == 0.0  # nothing picked, nothing crafted


def test_determinism_of_reset():
    assert_reset_is_seeded(RecipeGame, 8, ("items", "pos", "goals", "first_mover"), "items")


def test_incremental_reward_pays_each_pick_to_the_picker_and_sums_to_the_paper_reward():
    game = blank(first_mover=1, reward_timing="incremental")
    results = play_two_rows(game)
    paid = {t: res.rewards[0].tolist() for t, res in enumerate(results) if res.rewards.any()}
    # agent 1 moves first (even steps): its picks at t=2 (star), 6 (star), 10 (moon: crafts,
    # +1), 14 (sun: -0.1); agent 0's at t=7 (moon: -0.1) and t=11 (lightning: -0.1); agent 0's
    # sun at t=3 is needed and pays nothing.
    assert sorted(paid) == [7, 10, 11, 14]
    torch.testing.assert_close(torch.tensor(paid[7]), torch.tensor([-0.1, 0.0]))
    torch.testing.assert_close(torch.tensor(paid[10]), torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(torch.tensor(paid[11]), torch.tensor([-0.1, 0.0]))
    torch.testing.assert_close(torch.tensor(paid[14]), torch.tensor([0.0, -0.1]))
    total = sum(res.rewards for res in results)
    torch.testing.assert_close(total, torch.tensor([[-0.2, 0.9]]))
    torch.testing.assert_close(game.episode_stats()["reward"], total)


def test_per_item_reward_pays_a_third_per_needed_pick_and_takes_it_back_without_a_craft():
    game = blank(first_mover=1, reward_timing="per_item")
    results = play_two_rows(game)
    paid = {t: res.rewards[0].tolist() for t, res in enumerate(results) if res.rewards.any()}
    # agent 1 (star, star, moon) picks star (t=2), star (6), moon (10: crafts), sun (14:
    # unneeded); agent 0 (sun, sun, star) picks sun (3: needed), moon (7), lightning (11)
    # and, not having crafted, pays back its sun's third at the end (t=49).
    third = 1 / 3
    expected = {
        2: [0.0, third],
        3: [third, 0.0],
        6: [0.0, third],
        7: [-0.1, 0.0],
        10: [0.0, third],
        11: [-0.1, 0.0],
        14: [0.0, -0.1],
        49: [-third, 0.0],
    }
    assert sorted(paid) == sorted(expected)
    for t, want in expected.items():
        torch.testing.assert_close(torch.tensor(paid[t]), torch.tensor(want), msg=str(t))
    total = sum(res.rewards for res in results)
    torch.testing.assert_close(total, torch.tensor([[-0.2, 0.9]]))
    torch.testing.assert_close(game.episode_stats()["reward"], total)


@pytest.mark.parametrize("overlap", [False, True])
def test_every_reward_timing_gives_the_end_returns_on_random_and_greedy_play(overlap):
    from somlab.games.scripted import play_scripted

    returns = {}
    for timing in ("end", "incremental", "per_item"):
        game = RecipeGame(2000, seed=3, overlap=overlap, reward_timing=timing)
        out = play_scripted(game, ("greedy-own", "random"), torch.Generator().manual_seed(4))
        returns[timing] = out["return"]
    for timing in ("incremental", "per_item"):
        torch.testing.assert_close(returns[timing], returns["end"])
    assert (returns["end"][:, 0] == 1).any() and (returns["end"][:, 1] < 0).any()


def test_unknown_recipe_reward_timing_is_refused():
    with pytest.raises(ValueError, match="reward_timing"):
        RecipeGame(1, reward_timing="sometimes")
