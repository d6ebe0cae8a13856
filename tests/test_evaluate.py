"""The evaluation trace's mechanism columns (issue #29) on hand-made positions: Recipe's roles
and picks, Door's roles and their steps, what SOM's policy is fed, and the states a played
game keeps for them."""

from __future__ import annotations

import torch

from somlab.backend.records import Rollout
from somlab.evaluate import door_mechanism, keep_states, policy_inputs, recipe_mechanism
from somlab.games import make

SUN, STAR, MOON, LIGHTNING = range(4)


def inventories(per_step: list[tuple[list[int], list[int]]]) -> torch.Tensor:
    """``[T, 1, 2, 4]`` from each step's (slot 0's, slot 1's) held items per type."""
    return torch.tensor([[list(map(list, step))] for step in per_step])


def test_recipe_roles_picks_and_first_pick():
    goals = torch.tensor([[0, 1]])  # sun sun star / star star moon: the star is shared
    picked = inventories(
        [
            ([0, 0, 0, 0], [0, 0, 1, 0]),  # step 1: slot 1 picks the moon
            ([0, 1, 0, 0], [0, 0, 1, 0]),  # step 2: slot 0 the star
            ([0, 1, 0, 0], [0, 0, 1, 0]),
            ([1, 1, 0, 0], [0, 0, 1, 0]),  # step 4: slot 0 a sun
        ]
    )
    zero = recipe_mechanism(goals, picked, 0, 0)
    assert zero == {
        "role": "single",
        "picks": [STAR, SUN],
        "pick_steps": [2, 4],
        "first_pick": "shared",
        "shared_first": True,
    }
    one = recipe_mechanism(goals, picked, 0, 1)
    assert one["role"] == "doubled" and one["picks"] == [MOON] and one["pick_steps"] == [1]
    assert one["first_pick"] == "needed" and not one["shared_first"]
    # a first pick the recipe does not need, and no pick at all
    picked = inventories([([0, 0, 0, 1], [0, 0, 0, 0]), ([0, 1, 0, 1], [0, 0, 0, 0])])
    assert recipe_mechanism(goals, picked, 0, 0)["first_pick"] == "unneeded"
    nothing = recipe_mechanism(goals, picked, 0, 1)
    assert (
        nothing["first_pick"] == "none" and nothing["picks"] == [] and not nothing["shared_first"]
    )
    # the same recipe (recipe_allow_same_recipe) and no shared type (pre-training)
    assert recipe_mechanism(torch.tensor([[2, 2]]), picked, 0, 0)["role"] == "same"
    assert recipe_mechanism(torch.tensor([[0, 2]]), picked, 0, 0)["role"] == "none"


def test_door_roles_and_their_steps():
    goals = torch.tensor([[1, 3]])  # slot 0 goes through door 1, switch 3 opens slot 1's door
    pos = torch.tensor(
        [
            [[[1, 4], [3, 7]]],  # step 1
            [[[1, 3], [3, 8]]],  # step 2: slot 1 on switch 3
            [[[1, 2], [3, 8]]],  # step 3: slot 0 beside door 1
            [[[1, 1], [3, 8]]],
        ]
    )  # [T, B, 2, 2]
    # slot 1 stands on switch 3: that is its own goal's row, not slot 0's (1): not a sitter
    zero = door_mechanism(goals, pos, 4, 0, 0)
    assert zero == {"role": "goer", "goer_step": 3, "sitter_step": -1, "reached_goal": False}
    assert door_mechanism(goals, pos, 4, 0, 1)["role"] == "neither"
    pos[1:, 0, 1] = torch.tensor([1, 8])  # now on switch 1 from step 2: slot 1 sits
    pos[3, 0, 0] = torch.tensor([1, 0])  # slot 0 on its goal at step 4
    assert door_mechanism(goals, pos, 4, 0, 1) == {
        "role": "sitter",
        "goer_step": -1,
        "sitter_step": 2,
        "reached_goal": False,
    }
    assert door_mechanism(goals, pos, 4, 0, 0)["reached_goal"]
    # only the steps played count: the episode ended at step 2
    assert door_mechanism(goals, pos, 2, 0, 0)["role"] == "neither"
    # sat first, went later: the first role counts
    pos[:, 0, 0] = torch.tensor([[3, 8], [3, 8], [1, 2], [1, 1]])
    assert door_mechanism(goals, pos, 4, 0, 0)["role"] == "sitter"


def rollout(first_mover: int, z_other_slot0: torch.Tensor, T: int = 4) -> Rollout:
    """A rollout of one episode with slot 0 fed ``z_other_slot0`` ``[T, G]``."""
    acting = (first_mover + torch.arange(T)) % 2
    zeros = torch.zeros(T, 1)
    return Rollout(
        first_mover=torch.tensor([first_mover]),
        acting=acting[:, None],
        obs=None,
        actions=zeros.long(),
        logp=zeros,
        values=zeros,
        rewards=torch.zeros(T, 1, 2),
        step_valid=torch.ones(T, 1, dtype=torch.bool),
        goals=torch.tensor([[0, 2]]),
        agent_ids=torch.tensor([[0, 1]]),
        z_other_in={0: z_other_slot0[:, None]},
    )


def test_policy_inputs_are_slot_turns_one_hot_goals_or_minus_one():
    z = torch.zeros(4, 3)
    z[0, 0] = 1.0  # step 1: goal 0 (slot 0 moves first)
    z[2] = 1 / 3  # step 3: a uniform input
    assert policy_inputs(rollout(0, z), 0, 0) == [0, -1]
    z[1, 2] = 1.0  # slot 0 moves second: its turns are steps 2 and 4 (the zero input)
    assert policy_inputs(rollout(1, z), 0, 0) == [2, -1]


def test_keep_states_records_each_step():
    for name, attr in (("recipe", "picked"), ("door", "pos")):
        game = make(name, batch_size=3, seed=0)
        kept = keep_states(game)
        game.reset()
        for _ in range(3):
            game.step(torch.zeros(3, dtype=torch.long))
        assert len(kept) == 3 and torch.equal(kept[-1], getattr(game, attr))
        assert kept[-1] is not getattr(game, attr)  # copies, not the live tensor
    coin = make("coin", batch_size=2, seed=0)
    kept = keep_states(coin)
    coin.reset()
    coin.step(torch.zeros(2, dtype=torch.long))
    assert kept == []
