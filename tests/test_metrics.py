"""SPEC §4 inference metrics on hand-made rollouts."""

from __future__ import annotations

import math

import pytest
import torch

from somlab.backend.records import Rollout
from somlab.metrics import batch_metrics, inference_outcome, som_slots
from tests.models import single_thread  # noqa: F401 (autouse fixture)

T = 8
OTHER = 2  # slot 1's goal, to be inferred by the observer in slot 0
W = 0  # a wrong estimate


def rollout(estimates_at_odd_steps: list[list[int]], ended_at: list[int]) -> Rollout:
    """Slot 0 moves first in every episode, so slot 0 observes at steps 1, 3, 5, 7.

    The estimate at even steps (slot 1 observing) is set wrong for slot 0's goal question
    and must be ignored when slot 0 is the observer.
    """
    B = len(estimates_at_odd_steps)
    estimate = torch.full((T, B), 1, dtype=torch.long)  # slot 1's estimates: goal 1 = wrong
    for b, row in enumerate(estimates_at_odd_steps):
        estimate[1::2, b] = torch.tensor(row)
    t = torch.arange(T)[:, None].expand(T, B)
    return Rollout(
        first_mover=torch.zeros(B, dtype=torch.long),
        acting=t % 2,
        obs=torch.zeros(T, B, 1),
        actions=torch.zeros(T, B, dtype=torch.long),
        logp=torch.zeros(T, B),
        values=torch.zeros(T, B),
        rewards=torch.zeros(T, B, 2),
        step_valid=t < torch.tensor(ended_at)[None],
        goals=torch.tensor([[0, OTHER]] * B),
        agent_ids=torch.tensor([[0, 1]] * B),
        estimate=estimate,
        stats={"success": torch.zeros(B), "length": torch.tensor(ended_at).float()},
    )


CASES = [
    # (estimates at steps 1, 3, 5, 7), ended_at, inferred, t_inf (1-based game step)
    ([OTHER, OTHER, OTHER, OTHER], 8, True, 2),  # right from the first observation
    ([W, OTHER, W, OTHER], 8, True, 8),  # only the last stretch counts
    ([W, OTHER, OTHER, OTHER], 8, True, 4),
    ([OTHER, OTHER, OTHER, W], 8, False, -1),  # wrong at the end
    ([1, OTHER, W, W], 4, True, 4),  # early end: estimates after step 3 do not count
    ([W, W, W, W], 8, False, -1),
]


def test_inference_outcome_hand_cases():
    ro = rollout([c[0] for c in CASES], [c[1] for c in CASES])
    has, inferred, t_inf = inference_outcome(ro, observer_slot=0)
    assert has.all()
    assert inferred.tolist() == [c[2] for c in CASES]
    assert t_inf.tolist() == [c[3] for c in CASES]
    assert t_inf.dtype == torch.long


def test_inference_outcome_for_the_other_slot():
    # slot 1 observes at even steps 0, 2, 4, 6 and must infer slot 0's goal (0)
    ro = rollout([[OTHER] * 4] * 3, [8, 8, 3])
    ro.estimate[0::2, 0] = torch.tensor([1, 0, 0, 0])
    ro.estimate[0::2, 1] = torch.tensor([0, 0, 0, 1])
    ro.estimate[0::2, 2] = torch.tensor([0, 1, 1, 1])  # ends at step 3: only steps 0, 2 count
    has, inferred, t_inf = inference_outcome(ro, observer_slot=1)
    assert has.all()
    assert inferred.tolist() == [True, False, False]
    assert t_inf.tolist() == [3, -1, -1]


def test_no_estimates_means_nothing_to_score():
    ro = rollout([[OTHER] * 4, [OTHER] * 4], [8, 1])  # episode 1 ends before slot 0 observes
    ro.estimate[:, 0] = -1  # a slot with no SOM observer
    has, inferred, t_inf = inference_outcome(ro, observer_slot=0)
    assert has.tolist() == [False, False]
    assert inferred.tolist() == [False, False]
    assert t_inf.tolist() == [-1, -1]


def test_batch_metrics_inference_accuracy_over_som_slots():
    ro = rollout([c[0] for c in CASES], [c[1] for c in CASES])
    assert som_slots(ro, ["som", "nom"]) == [0]
    assert som_slots(ro, ["nom", "som"]) == [1]
    out = batch_metrics("door", ro, ["som", "nom"])
    inferred = [c for c in CASES if c[2]]
    assert out["som/inference_acc"] == pytest.approx(len(inferred) / len(CASES))
    assert out["som/t_inf_mean"] == pytest.approx(sum(c[3] for c in inferred) / len(inferred))
    assert "som/inference_acc" not in batch_metrics("door", ro, ["nom", "nom"])
    # slot 1 (estimates 1, wrong for goal 0) never infers
    out = batch_metrics("door", ro, ["nom", "som"])
    assert out["som/inference_acc"] == 0.0 and math.isnan(out["som/t_inf_mean"])
