"""The paper's actor-critic loss (SPEC §1) as pure functions, shared by both backends.

Policy gradient (A2C) or the clipped PPO surrogate, value loss 0.5, entropy 0.01, plus
IPP/SPP's action-prediction cross-entropy, over own-turn sequences ``[K, N]``
(:class:`~somlab.backend.records.Sequences`). Every term is a masked mean over the valid
turns: over all of them for one learner (the reference backend, :mod:`somlab.reference`),
or one mean per agent with ``dim=(0, 2)`` over a pool's ``[K, P, N]`` sequences (the pooled
backend, :mod:`somlab.learner`). :func:`draw_minibatches` is the update's plan of minibatches,
drawn the same way by both.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from somlab.backend.records import Sequences
from somlab.config import RunConfig
from somlab.models.network import NetOutput


def gae(
    rewards: torch.Tensor, values: torch.Tensor, valid: torch.Tensor, gamma: float, lam: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimates and returns, ``[K, N]`` each, over own turns.

    Sequences end with the episode (no bootstrap after the last valid turn); invalid turns
    (after an early end) have zero advantage.
    """
    K = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    next_adv = torch.zeros_like(rewards[0])
    next_value = torch.zeros_like(rewards[0])
    v = valid.float()
    for k in reversed(range(K)):
        delta = rewards[k] + gamma * next_value - values[k]
        next_adv = (delta + gamma * lam * next_adv) * v[k]
        adv[k] = next_adv
        next_value = values[k] * v[k]
    return adv, adv + values


def masked_mean(
    x: torch.Tensor,
    mask: torch.Tensor,
    dim: tuple[int, ...] | None = None,
    keepdim: bool = False,
) -> torch.Tensor:
    """Mean of ``x`` where ``mask``; over everything, or over ``dim`` (a pool's sequences
    ``[K, P, N]`` with ``dim=(0, 2)`` give one mean per agent, ``[P]``)."""
    m = mask.to(x.dtype)
    if dim is None:
        return (x * m).sum() / m.sum().clamp_min(1.0)
    return (x * m).sum(dim, keepdim) / m.sum(dim, keepdim).clamp_min(1.0)


def policy_loss(
    logp: torch.Tensor,
    logp_old: torch.Tensor,
    adv: torch.Tensor,
    valid: torch.Tensor,
    clip: float | None,
    dim: tuple[int, ...] | None = None,
) -> torch.Tensor:
    """``-A log π`` (A2C) or the clipped surrogate (PPO, Schulman et al. 2017)."""
    if clip is None:
        return -masked_mean(adv * logp, valid, dim)
    ratio = torch.exp(logp - logp_old)
    surrogate = torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv)
    return -masked_mean(surrogate, valid, dim)


def value_loss(
    values: torch.Tensor,
    returns: torch.Tensor,
    valid: torch.Tensor,
    dim: tuple[int, ...] | None = None,
) -> torch.Tensor:
    return masked_mean((values - returns) ** 2, valid, dim)


def entropy(
    logits: torch.Tensor, valid: torch.Tensor, dim: tuple[int, ...] | None = None
) -> torch.Tensor:
    logp = F.log_softmax(logits, -1)
    return masked_mean(-(logp.exp() * logp).sum(-1), valid, dim)


def action_prediction_loss(
    logits: torch.Tensor, target: torch.Tensor, dim: tuple[int, ...] | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-entropy of the predicted other's next action; targets ``-1`` are ignored."""
    mask = target >= 0
    ce = F.cross_entropy(
        logits.reshape(-1, logits.shape[-1]), target.clamp_min(0).reshape(-1), reduction="none"
    )
    acc = (logits.argmax(-1) == target).to(logits.dtype)
    return masked_mean(ce.view(target.shape), mask, dim), masked_mean(acc, mask, dim)


def advantages(
    seq: Sequences, config: RunConfig, dim: tuple[int, ...] | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE advantages (normalised over each learner's valid turns if configured) and returns."""
    tc = config.train
    adv, returns = gae(
        seq.rewards * tc.reward_scale, seq.values, seq.valid, tc.gamma, tc.gae_lambda
    )
    if tc.normalize_advantages:
        m = seq.valid
        mean = masked_mean(adv, m, dim, keepdim=True)
        std = masked_mean((adv - mean) ** 2, m, dim, keepdim=True).sqrt()
        adv = torch.where(m, (adv - mean) / (std + 1e-8), torch.zeros_like(adv))
    return adv, returns


def actor_critic_loss(
    out: NetOutput,
    aux_logits: torch.Tensor | None,
    mb: Sequences,
    adv: torch.Tensor,
    returns: torch.Tensor,
    config: RunConfig,
    dim: tuple[int, ...] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The paper's loss on a minibatch: policy (A2C or clipped PPO) + value_coef · value −
    entropy_coef · entropy (+ action_pred_coef · cross-entropy for IPP/SPP).

    Returns the loss and its terms: scalars for one learner (``[K, N]`` sequences), or one
    per agent ``[P]`` for a pool (``[K, P, N]`` sequences, ``dim=(0, 2)``).
    """
    tc = config.train
    clip = tc.ppo_clip if tc.algorithm == "ppo" else None
    logp = F.log_softmax(out.logits, -1).gather(-1, mb.actions[..., None]).squeeze(-1)
    pl = policy_loss(logp, mb.logp, adv, mb.valid, clip, dim)
    vl = value_loss(out.value, returns, mb.valid, dim)
    ent = entropy(out.logits, mb.valid, dim)
    loss = pl + tc.value_coef * vl - tc.entropy_coef * ent
    terms = {"losses/policy": pl, "losses/value": vl, "losses/entropy": ent}
    if aux_logits is not None:
        al, _ = action_prediction_loss(aux_logits, mb.pred_target, dim)
        loss = loss + config.net.action_pred_coef * al
        terms["losses/action_pred"] = al
    return loss, terms


def model_outputs(
    kind: str,
    unroll_net: Callable,
    unroll_opponent: Callable | None,
    seq: Sequences,
    detach_opponent: bool = True,
):
    """The policy outputs and (IPP, SPP) the other's-action logits of one model kind over
    own-turn sequences, given how to unroll its policy and opponent networks."""
    aux_logits = None
    if kind == "spp":
        opp_out, h_opp = unroll_opponent(seq.obs, seq.z_self, None)
        aux_logits = opp_out.logits
        z_b = h_opp.detach() if detach_opponent else h_opp
    elif kind in ("som", "tog"):
        z_b = seq.z_other
    else:
        z_b = None
    out, _ = unroll_net(seq.obs, seq.z_self, z_b)
    if kind == "ipp":
        aux_logits = out.pred_logits
    return out, aux_logits


def draw_minibatches(
    num_sequences: int, config: RunConfig, generator: torch.Generator, device: torch.device
) -> list[list[torch.Tensor]]:
    """Per epoch, the minibatches (column indices) of one learner's ``num_sequences``
    sequences: a fresh ``randperm`` per epoch cut into ``min(ppo_minibatches, N)`` chunks
    (PPO), or the whole permuted batch once (A2C)."""
    tc = config.train
    ppo = tc.algorithm == "ppo"
    epochs = tc.ppo_epochs if ppo else 1
    n_mb = min(tc.ppo_minibatches, num_sequences) if ppo else 1
    return [
        list(torch.randperm(num_sequences, generator=generator, device=device).chunk(n_mb))
        for _ in range(epochs)
    ]
