"""The evaluation-time ablation of what SOM's policy is fed as the other's goal (issue #29;
``somlab eval --estimate``): each option feeds the input it names, on a hand-built case and
in a played batch of both backends; the default is the paper's."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from somlab.backend.records import InferenceSettings, som_goal_input, wrong_goals
from somlab.config import POLICY_ESTIMATES
from somlab.games import make
from somlab.reference import play_batch as reference_play
from somlab.rollout import play_batch
from tests.models import single_thread  # noqa: F401 (autouse fixture)
from tests.models.test_pool import game_dims, gen, make_agents


def test_each_option_feeds_its_input_on_a_hand_built_case():
    estimate = torch.tensor([[0.1, 0.9, 0.0], [1 / 3, 1 / 3, 1 / 3]])  # goal 1; flat
    true = F.one_hot(torch.tensor([2, 2]), 3).float()
    wrong = F.one_hot(torch.tensor([0, 1]), 3).float()
    fed = {
        m: som_goal_input(m, estimate, true, wrong, before_evidence=False) for m in POLICY_ESTIMATES
    }
    assert fed["inferred"].tolist() == [[0, 1, 0], [1, 0, 0]]  # a flat estimate: goal 0
    assert torch.equal(fed["true"], true) and torch.equal(fed["wrong"], wrong)
    assert torch.equal(fed["uniform"], torch.full((2, 3), 1 / 3))
    assert torch.equal(fed["zero"], torch.zeros(2, 3))
    assert torch.equal(fed["uniform-start"], fed["inferred"])  # after evidence: as inferred
    start = som_goal_input("uniform-start", estimate, true, wrong, before_evidence=True)
    assert torch.equal(start, torch.full((2, 3), 1 / 3))
    assert torch.equal(som_goal_input("inferred", estimate, true, wrong, True), fed["inferred"])
    with pytest.raises(ValueError, match="policy_estimate must be one of"):
        InferenceSettings.of(policy_estimate="oracle")


def test_wrong_goals_are_goals_the_other_could_hold_and_does_not():
    coin = wrong_goals("coin", torch.tensor([[0, 1], [2, 0]]), 3)
    assert coin.tolist() == [[2, 2], [1, 1]]  # the colour neither holds
    # Recipe: r's partner is r+1 or r-1; the wrong one is the other of the two
    recipe = wrong_goals("recipe", torch.tensor([[0, 1], [3, 2], [2, 2]]), 4)
    assert recipe.tolist() == [[3, 2], [0, 1], [3, 3]]
    door = wrong_goals("door", torch.tensor([[4, 1], [2, 2]]), 5)
    assert door.tolist() == [[2, 0], [3, 3]]
    for name, K in (("coin", 3), ("recipe", 4), ("door", 5)):
        game = make(name, batch_size=500, seed=1)
        game.reset()
        wrong = wrong_goals(name, game.goals, K)
        assert (wrong != game.goals.flip(1)).all() and ((wrong >= 0) & (wrong < K)).all()
        if name == "coin":
            assert (wrong != game.goals).all()  # never the observer's own colour either


@pytest.mark.parametrize("mode", POLICY_ESTIMATES)
@pytest.mark.parametrize("play", [play_batch, reference_play], ids=["pooled", "reference"])
def test_a_played_batch_feeds_each_option(mode, play):
    B, K = 12, 3
    agents = make_agents(["som", "som"], game_dims("coin"), seed=3)
    settings = InferenceSettings.of(num_steps=2, lr=0.5, policy_estimate=mode)
    game = make("coin", batch_size=B, seed=4)
    ro = play(game, agents, torch.tensor([[0, 1]] * B), gen(5), settings)
    other = F.one_hot(ro.goals.flip(1), K).float()  # [B, 2, K] the other's goal per slot
    wrong = F.one_hot(wrong_goals("coin", ro.goals, K), K).float()
    for s in (0, 1):
        for t in range(game.max_steps):
            rows = ro.acting[t] == s
            fed = ro.z_other_in[s][t, rows]
            if mode == "true":
                want = other[rows, s]
            elif mode == "wrong":
                want = wrong[rows, s]
            elif mode == "uniform" or (mode == "uniform-start" and t == 0):
                want = torch.full_like(fed, 1 / K)
            elif mode == "zero":
                want = torch.zeros_like(fed)
            elif t == 0:  # inferred, before any evidence: the flat estimate's argmax, goal 0
                want = F.one_hot(torch.zeros(int(rows.sum()), dtype=torch.long), K).float()
            else:  # inferred: the estimate slot s made after the other's move at t - 1
                want = F.one_hot(ro.estimate[t - 1, rows], K).float()
            assert torch.equal(fed, want), (mode, s, t)
    # inference runs the same whatever the policy is fed: estimates are made at every step
    assert (ro.estimate >= 0).all()


def test_the_default_is_the_papers_input_bit_for_bit():
    agents = make_agents(["som", "som"], game_dims("coin"), seed=3)
    ids = torch.tensor([[0, 1]] * 8)
    default = play_batch(
        make("coin", batch_size=8, seed=4),
        agents,
        ids,
        gen(5),
        InferenceSettings.of(num_steps=2, lr=0.5),
    )
    named = InferenceSettings.of(num_steps=2, lr=0.5, policy_estimate="inferred")
    again = play_batch(make("coin", batch_size=8, seed=4), agents, ids, gen(5), named)
    assert torch.equal(default.actions, again.actions) and torch.equal(
        default.estimate, again.estimate
    )
    other = InferenceSettings.of(num_steps=2, lr=0.5, policy_estimate="true")
    ablated = play_batch(make("coin", batch_size=8, seed=4), agents, ids, gen(5), other)
    assert not torch.equal(default.z_other_in[0], ablated.z_other_in[0])
