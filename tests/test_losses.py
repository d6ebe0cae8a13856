"""The loss terms of somlab.losses against NumPy references and hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from somlab.losses import (
    action_prediction_loss,
    entropy,
    gae,
    masked_mean,
    policy_loss,
    value_loss,
)
from tests.models import single_thread  # noqa: F401 (autouse fixture)

# --------------------------------------------------------------------------- GAE


def numpy_gae(rewards, values, valid, gamma, lam):
    """Per-column GAE over the valid turns; no bootstrap after the last valid one."""
    K, N = rewards.shape
    adv = np.zeros((K, N))
    for n in range(N):
        running = 0.0
        for k in reversed(range(K)):
            if not valid[k, n]:
                running = 0.0
                continue
            nxt = values[k + 1, n] if k + 1 < K and valid[k + 1, n] else 0.0
            delta = rewards[k, n] + gamma * nxt - values[k, n]
            running = delta + gamma * lam * running
            adv[k, n] = running
    return adv, adv + values


def _case(seed: int = 0):
    rng = np.random.default_rng(seed)
    K, N = 7, 5
    rewards = rng.normal(size=(K, N))
    values = rng.normal(size=(K, N))
    lengths = [7, 4, 1, 6, 0]  # full, early ends (Door), a single turn, none
    valid = np.zeros((K, N), dtype=bool)
    for n, L in enumerate(lengths):
        valid[:L, n] = True
    rewards[~valid] = 0.0  # no reward after the end (as the games give)
    return rewards, values, valid


@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 0.0), (0.99, 1.0), (0.5, 0.7)])
def test_gae_matches_numpy_reference(gamma: float, lam: float):
    rewards, values, valid = _case()
    adv, ret = gae(torch.tensor(rewards), torch.tensor(values), torch.tensor(valid), gamma, lam)
    ref_adv, ref_ret = numpy_gae(rewards, values, valid, gamma, lam)
    np.testing.assert_allclose(adv.numpy(), ref_adv, atol=1e-12)
    np.testing.assert_allclose(ret.numpy()[valid], ref_ret[valid], atol=1e-12)
    assert (adv.numpy()[~valid] == 0).all()


def test_gae_with_lambda_one_gives_discounted_returns():
    rewards, values, valid = _case(1)
    gamma = 0.9
    _, ret = gae(torch.tensor(rewards), torch.tensor(values), torch.tensor(valid), gamma, 1.0)
    K, N = rewards.shape
    for n in range(N):
        for k in range(K):
            if valid[k, n]:
                expected = sum(gamma ** (j - k) * rewards[j, n] for j in range(k, K) if valid[j, n])
                assert ret[k, n].item() == pytest.approx(expected, abs=1e-12)


def test_gae_hand_values():
    # two turns then the end: r = (1, 2), V = (0.5, 1.0), γ = 0.5, λ = 0.5
    rewards = torch.tensor([[1.0], [2.0], [9.0]])
    values = torch.tensor([[0.5], [1.0], [7.0]])
    valid = torch.tensor([[True], [True], [False]])
    adv, ret = gae(rewards, values, valid, 0.5, 0.5)
    d1 = 2.0 - 1.0  # last valid turn: no bootstrap
    d0 = 1.0 + 0.5 * 1.0 - 0.5
    torch.testing.assert_close(adv[:, 0], torch.tensor([d0 + 0.25 * d1, d1, 0.0]))
    torch.testing.assert_close(ret[:2, 0], torch.tensor([d0 + 0.25 * d1 + 0.5, 2.0]))


# --------------------------------------------------------------------------- masked means


def test_masked_mean():
    x = torch.tensor([[1.0, 2.0], [3.0, 100.0]])
    mask = torch.tensor([[True, True], [True, False]])
    assert masked_mean(x, mask).item() == pytest.approx(2.0)
    assert masked_mean(x, torch.zeros_like(mask)).item() == 0.0


# --------------------------------------------------------------------------- policy loss


def test_a2c_policy_loss_hand_values():
    logp = torch.tensor([[-1.0, -2.0], [-0.5, -3.0]])
    adv = torch.tensor([[1.0, -2.0], [0.5, 4.0]])
    valid = torch.tensor([[True, True], [True, False]])
    expected = -(1.0 * -1.0 + -2.0 * -2.0 + 0.5 * -0.5) / 3
    got = policy_loss(logp, torch.zeros_like(logp), adv, valid, None)
    assert got.item() == pytest.approx(expected)


def test_ppo_clipped_surrogate_hand_values():
    ratios = torch.tensor([1.5, 0.5, 1.5, 0.5, 1.1, 7.0])
    adv = torch.tensor([2.0, 2.0, -2.0, -2.0, 3.0, 5.0])
    valid = torch.tensor([True, True, True, True, True, False])
    logp_old = torch.tensor([-1.0, -0.3, -2.0, -0.7, -1.2, -0.1])
    logp = (logp_old + torch.log(ratios)).requires_grad_(True)
    clip = 0.2
    # min(r A, clip(r) A): 1.2*2, 0.5*2, 1.5*-2, 0.8*-2, 1.1*3; the invalid entry is ignored
    expected = -(2.4 + 1.0 - 3.0 - 1.6 + 3.3) / 5
    got = policy_loss(logp, logp_old, adv, valid, clip)
    assert got.item() == pytest.approx(expected, abs=1e-6)
    got.backward()
    # clipped terms carry no gradient; unclipped ones -r A / n
    grad = torch.tensor([0.0, -0.5 * 2.0, -1.5 * -2.0, 0.0, -1.1 * 3.0, 0.0]) / 5
    torch.testing.assert_close(logp.grad, grad)


def test_ppo_with_unit_ratio_matches_a2c_value():
    gen = torch.Generator().manual_seed(0)
    logp = torch.randn(4, 3, generator=gen)
    adv = torch.randn(4, 3, generator=gen)
    valid = torch.rand(4, 3, generator=gen) > 0.3
    a2c_grad_free = -masked_mean(adv, valid)  # Σ r A / n with r = 1
    got = policy_loss(logp, logp.clone(), adv, valid, 0.2)
    assert got.item() == pytest.approx(a2c_grad_free.item(), abs=1e-6)


# --------------------------------------------------------------------------- value / entropy


def test_value_loss_hand_values():
    v = torch.tensor([[1.0, 2.0], [0.0, 5.0]])
    r = torch.tensor([[0.0, 4.0], [1.0, -5.0]])
    valid = torch.tensor([[True, True], [True, False]])
    assert value_loss(v, r, valid).item() == pytest.approx((1.0 + 4.0 + 1.0) / 3)


def test_entropy_masked_mean():
    logits = torch.zeros(2, 2, 5)
    logits[0, 1] = torch.tensor([0.0, math.log(3.0), -1e9, -1e9, -1e9])  # p = (1/4, 3/4)
    logits[1, 1] = torch.tensor([50.0, 0, 0, 0, 0])  # invalid, near-deterministic
    valid = torch.tensor([[True, True], [True, False]])
    h2 = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    expected = (math.log(5) + h2 + math.log(5)) / 3
    assert entropy(logits, valid).item() == pytest.approx(expected, abs=1e-6)


# --------------------------------------------------------------------------- action prediction


def test_action_prediction_loss_ignores_missing_targets():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 2, 4, generator=gen, requires_grad=True)
    target = torch.tensor([[1, -1], [3, 0], [-1, -1]])
    loss, acc = action_prediction_loss(logits, target)
    keep = target >= 0
    ce = F.cross_entropy(logits[keep], target[keep])
    torch.testing.assert_close(loss, ce)
    hits = (logits[keep].argmax(-1) == target[keep]).float().mean()
    torch.testing.assert_close(acc, hits)
    loss.backward()
    assert (logits.grad[~keep] == 0).all()
    assert (logits.grad[keep].abs().sum(-1) > 0).all()


def test_action_prediction_loss_hand_values_and_no_targets():
    logits = torch.log(torch.tensor([[[0.5, 0.25, 0.25], [0.1, 0.1, 0.8]]]))
    target = torch.tensor([[0, 1]])
    loss, acc = action_prediction_loss(logits, target)
    assert loss.item() == pytest.approx(-(math.log(0.5) + math.log(0.1)) / 2, abs=1e-6)
    assert acc.item() == pytest.approx(0.5)
    loss, acc = action_prediction_loss(logits, torch.full_like(target, -1))
    assert loss.item() == 0.0 and acc.item() == 0.0
