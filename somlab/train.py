"""Batched synchronous actor-critic training of the five models (SPEC §1).

``act`` (:func:`somlab.rollout.play_batch`) fills the buffers, :func:`update_pool` takes
the optimisation steps of one batch for all learners of one kind at once (Door's pool of 5,
Coin's pair) and returns their stats, :class:`Trainer` orchestrates phases, logging and
checkpoints. :func:`update_agent` is the same update written for one learner with its own
``torch.optim.Adam``; tests/models/test_pool.py checks that the two agree. The loss terms
are the paper's (policy gradient, value 0.5, entropy 0.01, plus IPP/SPP's action-prediction
cross-entropy); ``train.algorithm`` chooses one gradient step per batch ("a2c") or the
clipped PPO objective over several epochs ("ppo"); both are applied to every model alike.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch.nn.utils.rnn import pad_sequence
from torch.optim.adam import adam

from somlab.config import RunConfig
from somlab.games import make
from somlab.games.base import TurnBasedGame
from somlab.metrics import batch_metrics
from somlab.models.agents import Agent
from somlab.models.network import NetOutput
from somlab.models.pool import (
    StackedAgent,
    group_by_kind,
    group_rows,
    stack_parameters,
    stacked_agent,
    unroll,
    unstack,
    write_back,
)
from somlab.models.sparse import SparseRows, cat_rows, sparse_rows
from somlab.rollout import InferenceSettings, Rollout, Sequences, play_batch, slot_sequences

# ----------------------------------------------------------------------------- losses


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


# ----------------------------------------------------------------------------- update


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


def agent_outputs(agent: Agent, seq: Sequences, detach_opponent: bool = True):
    """Re-runs the agent's networks over its own-turn sequences (with gradients)."""
    opponent = agent.opponent_net.unroll if agent.opponent_net is not None else None
    return model_outputs(agent.kind, agent.net.unroll, opponent, seq, detach_opponent)


def _index(seq: Sequences, cols: torch.Tensor) -> Sequences:
    return Sequences(*[x[:, cols] if x is not None else None for x in seq])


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


def update_agent(
    agent: Agent,
    optimizer: torch.optim.Optimizer,
    seq: Sequences,
    config: RunConfig,
    generator: torch.Generator,
) -> dict[str, float]:
    """The optimisation steps for one batch of one ``agent``'s sequences; returns loss stats.

    The per-agent formulation of :func:`update_pool` (which the trainer uses): the tests
    check that the two agree.
    """
    tc = config.train
    adv, returns = advantages(seq, config)
    stats: dict[str, list[float]] = defaultdict(list)
    params = [p for p in agent.parameters() if p.requires_grad]
    for epoch in draw_minibatches(seq.actions.shape[1], config, generator, seq.actions.device):
        for cols in epoch:
            mb = _index(seq, cols)
            out, aux_logits = agent_outputs(agent, mb, config.net.spp_detach_opponent)
            loss, terms = actor_critic_loss(
                out, aux_logits, mb, adv[:, cols], returns[:, cols], config
            )
            if not math.isfinite(loss.item()):  # stop before a bad step reaches θ
                raise FloatingPointError(f"non-finite loss {loss.item()} for {agent.kind}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if tc.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(params, tc.max_grad_norm)
            optimizer.step()
            for k, v in terms.items():
                stats[k].append(v.item())
    return {k: sum(v) / len(v) for k, v in stats.items()}


# ----------------------------------------------------------------------------- pooled update


class Minibatch(NamedTuple):
    """One optimisation step of a pool: ``cols`` ``[P, M]`` each agent's sequence columns
    (padding: column 0), ``mask`` ``[P, M]`` the real ones, ``active`` the agents that step."""

    cols: torch.Tensor
    mask: torch.Tensor
    active: tuple[bool, ...]


def pool_minibatches(plans: list[list[list[torch.Tensor]]]) -> list[Minibatch]:
    """The pool's steps from each agent's :func:`draw_minibatches` plan (``[]`` for an agent
    without sequences): step j of epoch e holds every agent's j-th minibatch of epoch e, so
    each agent takes exactly its own steps, in its own order; an agent with fewer chunks
    (few sequences) sits out the rest of the epoch."""
    steps = []
    for e in range(max(len(p) for p in plans)):
        chunks = [p[e] if e < len(p) else [] for p in plans]
        for j in range(max(len(c) for c in chunks)):
            parts = [c[j] if j < len(c) else None for c in chunks]
            some = next(x for x in parts if x is not None)
            parts = [x if x is not None else some[:0] for x in parts]
            cols = pad_sequence(parts, batch_first=True)
            mask = pad_sequence([torch.ones_like(x, dtype=torch.bool) for x in parts], True)
            steps.append(Minibatch(cols, mask, tuple(x.numel() > 0 for x in parts)))
    return steps


def pool_sequences(
    ro: Rollout, members: list[int], num_goals: int
) -> tuple[Sequences, torch.Tensor]:
    """The own-turn sequences of the agents ``members`` (their indices in ``ro.agent_ids``),
    padded: every field ``[K, P, N, ...]`` (N = most sequences of any member; padding columns
    invalid), and the number of sequences of each member ``[P]``. Member p's columns are
    those of :func:`learner_sequences` for it, in the same order."""
    per_slot = [slot_sequences(ro, slot, num_goals, sparse=True) for slot in (0, 1)]
    fields = []
    for a, b in zip(*per_slot, strict=True):
        if a is None and b is None:
            fields.append(None)
            continue
        if isinstance(a, SparseRows):  # the observations, as their non-zeros
            fields.append(cat_rows([a, b], dim=1))
            continue
        a = a if a is not None else torch.zeros_like(b)  # a slot whose kind has no z_other
        b = b if b is not None else torch.zeros_like(a)
        fields.append(torch.cat([a, b], dim=1))  # [K, 2B, ...]: slot 0's episodes, slot 1's
    both = Sequences(*fields)
    learner = torch.cat([ro.agent_ids[:, 0], ro.agent_ids[:, 1]])  # [2B]
    dev = learner.device
    position = torch.full((max(int(learner.max()), *members) + 1,), -1, device=dev)
    position[torch.tensor(members, device=dev)] = torch.arange(len(members), device=dev)
    member = position[learner]  # each column's member position, -1 for other agents
    cols = (member >= 0).nonzero().squeeze(1)
    rg = group_rows(member[cols], len(members))
    index = cols[rg.index]  # [P, N]
    seq = Sequences(*[x[:, index] if x is not None else None for x in both])
    return _mask_columns(seq, rg.mask), rg.mask.sum(1)


def pool_outputs(
    pool: StackedAgent, seq: Sequences, detach_opponent: bool = True, compiled: bool = False
):
    """:func:`agent_outputs` for P stacked agents over pooled ``[K, P, N, ...]`` sequences
    (``compiled``: the recurrence's compiled kernels, :func:`somlab.models.pool.unroll`)."""
    net = partial(unroll, pool.net, compiled=compiled)
    opponent = (
        partial(unroll, pool.opponent, compiled=compiled) if pool.opponent is not None else None
    )
    return model_outputs(pool.kind, net, opponent, seq, detach_opponent)


def clip_grad_norm_per_agent_(grads: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """``clip_grad_norm_`` for each agent of a pool on its own: ``grads`` are ``[P, ...]``;
    returns the per-agent norms ``[P]`` before clipping."""
    norms = torch.stack([torch.linalg.vector_norm(g.flatten(1), dim=1) for g in grads], 1)
    total = torch.linalg.vector_norm(norms, dim=1)
    coef = (max_norm / (total + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(coef.view(-1, *[1] * (g.dim() - 1)))
    return total


class StackedAdam:
    """Adam (L2 weight decay, as ``torch.optim.Adam``) over a pool's stacked parameters
    ``{name: [P, ...]}``, with a step count per agent.

    Adam is elementwise, so one Adam over the stack is P Adams; :meth:`step` takes ``active``
    so that an agent without a minibatch keeps its parameters, moments and step count, as if
    its own optimiser had not been called. The arithmetic is torch's fused Adam kernel
    (``torch.optim.adam.adam(fused=True)``: one pass over the parameters instead of seven,
    the same update up to float rounding). :meth:`agent_state_dict` /
    :meth:`load_agent_state_dict` convert to and from one agent's ``torch.optim.Adam`` state
    (the checkpoint format).
    """

    def __init__(self, size: int, config: RunConfig) -> None:
        tc = config.train
        self.size = size
        self.lr, self.betas, self.eps = tc.lr, (tc.adam_beta1, tc.adam_beta2), tc.adam_eps
        self.weight_decay = tc.weight_decay
        self.config = config
        self.steps = [0] * size
        self.exp_avg: dict[str, torch.Tensor] = {}
        self.exp_avg_sq: dict[str, torch.Tensor] = {}

    @torch.no_grad()
    def step(self, params: dict[str, torch.Tensor], active: tuple[bool, ...]) -> None:
        """One Adam step of the ``active`` agents, from the gradients in ``params``."""
        by_count: dict[int, list[int]] = defaultdict(list)  # agents by their step count
        for i, a in enumerate(active):
            if a:
                self.steps[i] += 1
                by_count[self.steps[i]].append(i)
        lists: tuple[list[torch.Tensor], ...] = ([], [], [], [], [])
        for name, p in params.items():
            if p.grad is None:  # not on the loss's path (SPP's unused opponent value head)
                continue
            if name not in self.exp_avg:
                self.exp_avg[name] = torch.zeros_like(p)
                self.exp_avg_sq[name] = torch.zeros_like(p)
            m, v = self.exp_avg[name], self.exp_avg_sq[name]
            for count, members in by_count.items():
                # the whole stack when every agent is at this count (the usual case), else
                # each agent's own slice; the kernel adds 1 to the step it is given
                rows = [slice(None)] if len(members) == self.size else members
                for r in rows:
                    step = torch.tensor(float(count - 1), dtype=torch.float32, device=p.device)
                    for out, x in zip(lists, (p[r], p.grad[r], m[r], v[r], step), strict=True):
                        out.append(x)
        if not lists[0]:
            return
        adam(
            *lists[:4],
            [],
            lists[4],
            fused=True,
            amsgrad=False,
            beta1=self.betas[0],
            beta2=self.betas[1],
            lr=self.lr,
            weight_decay=self.weight_decay,
            eps=self.eps,
            maximize=False,
        )

    def agent_state_dict(self, index: int, agent: Agent) -> dict[str, Any]:
        """Agent ``index``'s part as the state dict of a ``torch.optim.Adam`` over
        ``agent.parameters()`` (what :func:`make_optimizer` builds)."""
        opt = make_optimizer(agent, self.config)
        if self.steps[index]:
            for name, p in agent.named_parameters():
                if name in self.exp_avg:
                    opt.state[p] = {
                        "step": torch.tensor(float(self.steps[index])),
                        "exp_avg": unstack(self.exp_avg[name], index),
                        "exp_avg_sq": unstack(self.exp_avg_sq[name], index),
                    }
        return opt.state_dict()

    def load_agent_state_dict(self, index: int, agent: Agent, state: dict[str, Any]) -> None:
        """Loads a ``torch.optim.Adam`` state dict of ``agent`` into position ``index``
        (as ``Optimizer.load_state_dict``, its hyperparameters included)."""
        opt = make_optimizer(agent, self.config)
        opt.load_state_dict(state)
        group = opt.param_groups[0]
        self.lr, self.betas, self.eps = group["lr"], tuple(group["betas"]), group["eps"]
        self.weight_decay = group["weight_decay"]
        steps = set()
        for name, p in agent.named_parameters():
            st = opt.state.get(p)
            if not st:
                continue
            steps.add(int(st["step"]))
            if name not in self.exp_avg:
                shape = (self.size, *(p.shape[::-1] if p.dim() == 2 else p.shape))
                self.exp_avg[name] = p.new_zeros(shape)
                self.exp_avg_sq[name] = p.new_zeros(shape)
            for stacked, x in ((self.exp_avg, st["exp_avg"]), (self.exp_avg_sq, st["exp_avg_sq"])):
                stacked[name][index] = x.t() if x.dim() == 2 else x
        if len(steps) > 1:
            raise ValueError(f"an agent's Adam state has several step counts: {sorted(steps)}")
        self.steps[index] = steps.pop() if steps else 0


def _take(x: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """Columns ``cols`` ``[P, M]`` of each agent: ``[K, P, N, ...]`` -> ``[K, P, M, ...]``."""
    return x[:, torch.arange(cols.shape[0], device=cols.device)[:, None], cols]


def _columns(seq: Sequences, cols: torch.Tensor, mask: torch.Tensor) -> Sequences:
    """Columns ``cols`` of pooled sequences; padding (``~mask``) invalid, without targets."""
    part = Sequences(*[_take(x, cols) if x is not None else None for x in seq])
    return _mask_columns(part, mask)


def _mask_columns(seq: Sequences, mask: torch.Tensor) -> Sequences:
    """``seq`` with the columns where ``mask`` ``[P, N]`` is False made invalid: no valid
    turn, no reward, no prediction target (so that no loss term sees them)."""
    mask = mask[None]
    return seq._replace(
        valid=seq.valid & mask,
        rewards=torch.where(mask, seq.rewards, torch.zeros_like(seq.rewards)),
        pred_target=torch.where(mask, seq.pred_target, torch.full_like(seq.pred_target, -1)),
    )


def update_pool(
    agents: list[Agent],
    optimizer: StackedAdam,
    seq: Sequences,
    minibatches: list[Minibatch],
    config: RunConfig,
) -> dict[str, torch.Tensor]:
    """:func:`update_agent` for P agents of one kind at once, on their pooled ``[K, P, N]``
    sequences (:func:`pool_sequences`): one loss whose term p is agent p's loss
    (masked means per agent), one backward, gradient-norm clipping per agent, one
    :class:`StackedAdam` step. The agents' parameters are stacked, updated and written back.
    Returns each loss term's mean over each agent's steps, ``[P]`` (NaN: no step).
    """
    tc = config.train
    compiled = config.compiles()
    first = agents[0]
    params = stack_parameters(agents, requires_grad=True)
    adv, returns = advantages(seq, config, dim=(0, 2))
    if tc.sparse_observations and not isinstance(seq.obs, SparseRows):
        seq = seq._replace(obs=sparse_rows(seq.obs))
    P = len(agents)
    sums: dict[str, torch.Tensor] = {}
    taken = seq.actions.new_zeros(P, dtype=torch.float64)
    for mb in minibatches:
        part = _columns(seq, mb.cols, mb.mask)
        pool = stacked_agent(first.kind, params, first.net.obs_dim, first.net.goal_dim)
        out, aux_logits = pool_outputs(pool, part, config.net.spp_detach_opponent, compiled)
        loss, terms = actor_critic_loss(
            out, aux_logits, part, _take(adv, mb.cols), _take(returns, mb.cols), config, dim=(0, 2)
        )
        active = torch.tensor(mb.active, device=loss.device)
        bad = ~torch.isfinite(loss) & active
        if bad.any():  # stop before a bad step reaches θ
            raise FloatingPointError(f"non-finite loss {loss[bad][0].item()} for {first.kind}")
        for p in params.values():
            p.grad = None
        loss.sum().backward()
        grads = [p.grad for p in params.values() if p.grad is not None]
        if tc.max_grad_norm > 0:
            clip_grad_norm_per_agent_(grads, tc.max_grad_norm)
        optimizer.step(params, mb.active)
        act = active.to(torch.float64)
        taken += act
        for k, v in terms.items():
            sums[k] = sums.get(k, 0) + v.detach().to(torch.float64) * act
    write_back(params, agents)
    return {k: v / taken for k, v in sums.items()}


@dataclass
class PoolLearner:
    """Learners of one kind updated together (:func:`update_pool`): Door's pool, Coin's
    pair, one or two Recipe agents."""

    members: list[int]  # indices into the list of agents
    optimizer: StackedAdam


def build_learners(
    agents: list[Agent],
    config: RunConfig,
    optimizer_states: list[dict[str, Any] | None] | None = None,
) -> list[PoolLearner]:
    """One :class:`PoolLearner` per group of same-kind agents (:func:`group_by_kind`), its
    Adam state from ``optimizer_states`` (per agent, ``torch.optim.Adam`` format; ``None``:
    fresh)."""
    learners = []
    for members in group_by_kind(agents):
        optimizer = StackedAdam(len(members), config)
        for j, i in enumerate(members):
            if optimizer_states is not None and optimizer_states[i] is not None:
                optimizer.load_agent_state_dict(j, agents[i], optimizer_states[i])
        learners.append(PoolLearner(members, optimizer))
    return learners


def optimizer_state_dicts(agents: list[Agent], learners: list[PoolLearner]) -> list[dict[str, Any]]:
    """Each agent's Adam state as a ``torch.optim.Adam`` state dict (checkpoint format)."""
    states: list[dict[str, Any]] = [{} for _ in agents]
    for learner in learners:
        for j, i in enumerate(learner.members):
            states[i] = learner.optimizer.agent_state_dict(j, agents[i])
    return states


def update_learners(
    agents: list[Agent],
    learners: list[PoolLearner],
    ro: Rollout,
    num_goals: int,
    config: RunConfig,
    generator: torch.Generator,
) -> dict[str, float]:
    """One update of every learner on the episodes it played; loss stats averaged over the
    learners (as one :func:`update_agent` per learner would give them).

    Each group of same-kind learners (Door: the whole pool) is updated at once by
    :func:`update_pool`. Minibatches are drawn learner by learner, in learner order, exactly
    as :func:`update_agent` draws them; learners without episodes draw nothing and do not
    step.
    """
    stats: dict[str, float] = defaultdict(float)
    device = ro.actions.device
    counts = torch.bincount(ro.agent_ids.flatten(), minlength=len(agents)).tolist()
    plans = [draw_minibatches(n, config, generator, device) if n else [] for n in counts]
    for learner in learners:
        members = learner.members
        minibatches = pool_minibatches([plans[i] for i in members])
        if not minibatches:
            continue
        seq, _ = pool_sequences(ro, members, num_goals)
        group = [agents[i] for i in members]
        terms = update_pool(group, learner.optimizer, seq, minibatches, config)
        played = torch.tensor([counts[i] > 0 for i in members], device=device)
        for k, v in terms.items():
            stats[k] += v[played].sum().item() / len(agents)
    return dict(stats)


def learner_sequences(ro: Rollout, learner: int, num_goals: int) -> Sequences | None:
    """Concatenates, over both slots, the sequences of the episodes ``learner`` played."""
    parts = []
    for slot in (0, 1):
        cols = (ro.agent_ids[:, slot] == learner).nonzero().squeeze(1)
        if cols.numel():
            parts.append(_index(slot_sequences(ro, slot, num_goals), cols))
    if not parts:
        return None
    if len(parts) == 1:
        return parts[0]
    return Sequences(
        *[torch.cat(xs, dim=1) if xs[0] is not None else None for xs in zip(*parts, strict=True)]
    )


# ----------------------------------------------------------------------------- building


def build_game(
    config: RunConfig,
    generator: torch.Generator,
    overlap: bool = True,
    batch_size: int | None = None,
) -> TurnBasedGame:
    options: dict[str, Any] = {"frame": config.game_options.frame}
    if config.game == "recipe":
        options |= {
            "overlap": overlap,
            "allow_same_recipe": config.game_options.recipe_allow_same_recipe,
            "reward_timing": config.game_options.recipe_reward_timing,
        }
    if config.game == "coin":
        options["reward_timing"] = config.game_options.coin_reward_timing
    return make(
        config.game,
        batch_size=batch_size or config.batch_size,
        device=config.train.device,
        generator=generator,
        **options,
    )


def build_agents(config: RunConfig, game: TurnBasedGame, kinds: list[str]) -> list[Agent]:
    return [
        Agent(kind, game.obs_dim, game.num_goals, game.num_actions, config.hidden_size).to(
            config.train.device
        )
        for kind in kinds
    ]


def learner_kinds(config: RunConfig) -> list[str]:
    """Coin: two agents of the model; Recipe: model vs opponent; Door: a pool of the model."""
    if config.game == "door":
        return [config.model] * config.game_options.door_pool_size
    if config.game == "recipe":
        return [config.model, config.opponent_model]
    return [config.model, config.model]


def make_optimizer(agent: Agent, config: RunConfig) -> torch.optim.Optimizer:
    tc = config.train
    return torch.optim.Adam(
        agent.parameters(),
        lr=tc.lr,
        betas=(tc.adam_beta1, tc.adam_beta2),
        eps=tc.adam_eps,
        weight_decay=tc.weight_decay,
    )


def draw_agent_ids(
    config: RunConfig, batch: int, generator: torch.Generator, device: torch.device
) -> torch.Tensor:
    """``[B, 2]`` learner of each slot; Door draws two distinct pool members per episode."""
    if config.game != "door":
        return torch.tensor([0, 1], device=device).expand(batch, 2).contiguous()
    P = config.game_options.door_pool_size
    first = torch.randint(P, (batch,), generator=generator, device=device)
    second = (first + 1 + torch.randint(P - 1, (batch,), generator=generator, device=device)) % P
    return torch.stack([first, second], 1)


def play_training_batch(
    config: RunConfig,
    game: TurnBasedGame,
    agents: list[Agent],
    generator: torch.Generator,
    inference: InferenceSettings,
) -> tuple[Rollout, dict[str, float]]:
    """One batch as the trainer plays it (before any update): each episode's agents drawn,
    the agents in eval mode, the batch played, its metrics."""
    ids = draw_agent_ids(config, game.batch_size, generator, game.device)
    for a in agents:
        a.eval()
    ro = play_batch(
        game, agents, ids, generator, inference, sparse_obs=config.train.sparse_observations
    )
    return ro, batch_metrics(config.game, ro, [a.kind for a in agents])


def make_generator(config: RunConfig) -> torch.Generator:
    g = torch.Generator(device=config.train.device)
    g.manual_seed(config.seed)
    return g


# ----------------------------------------------------------------------------- trainer

Logger = Callable[[dict[str, float], int], None]


_stop_requested = False
_running = 0  # Trainer.run calls in progress in this process


def request_stop() -> bool:
    """Asks the running trainer to stop after its current batch (the CLI's SIGINT/SIGTERM
    handler calls this). Stopping on a batch boundary makes the checkpoint written then
    exactly one a periodic checkpoint could have been, so the resumed run is bitwise the
    uninterrupted one. Returns False when no trainer is running (stop at once instead)."""
    global _stop_requested
    if not _running:
        return False
    _stop_requested = True
    return True


def clear_stop() -> None:
    global _stop_requested
    _stop_requested = False


class Trainer:
    """Runs the phases of one training run and reports metrics through ``log``.

    Phases: Recipe ``pretrain`` (no-overlap variant; SOM pre-trains as NOM), ``frozen``
    (adversarial episodes without learning) and ``train``; other games only ``train``.
    """

    def __init__(
        self,
        config: RunConfig,
        log: Logger | None = None,
        checkpoint: Callable[[dict[str, Any]], None] | None = None,
        progress: Any = None,
    ) -> None:
        self.config = config
        if config.train.threads:
            torch.set_num_threads(config.train.threads)
        torch.manual_seed(config.seed)
        self.generator = make_generator(config)
        self.device = torch.device(config.train.device)
        self.log = log or (lambda metrics, step: None)
        self.save = checkpoint
        self.progress = progress
        self.kinds = learner_kinds(config)
        self.inference = InferenceSettings.from_config(config)
        game = build_game(config, self.generator)
        self.obs_dim = game.obs_dim
        pre = [("nom" if k == "som" else k) for k in self.kinds]
        start = (
            pre
            if (config.game == "recipe" and config.train.recipe_pretrain_episodes)
            else self.kinds
        )
        self.agents = build_agents(config, game, start)
        self.learners = self._build_learners()
        self.episodes_done: dict[str, int] = defaultdict(int)
        self.window: dict[str, list[float]] = defaultdict(list)
        self.started = time.perf_counter()
        self.stopped_early = False
        self.last_metrics: dict[str, float] = {}

    def phases(self) -> list[tuple[str, int, bool, bool]]:
        """``(name, episodes, overlap, learn)`` in order."""
        tc = self.config.train
        if self.config.game == "recipe":
            out = []
            if tc.recipe_pretrain_episodes:
                out.append(("pretrain", tc.recipe_pretrain_episodes, False, True))
            if tc.recipe_frozen_episodes:
                out.append(("frozen", tc.recipe_frozen_episodes, True, False))
            out.append(("train", self.config.episodes, True, True))
            return out
        return [("train", self.config.episodes, True, True)]

    def total_episodes(self) -> int:
        """The episodes of all phases (:attr:`RunConfig.played_episodes`)."""
        return self.config.played_episodes

    def _enter_adversarial(self) -> None:
        """After pre-training: SOM agents start from their pre-trained NOM networks."""
        game = build_game(self.config, self.generator, batch_size=1)
        optimizer_states: list[dict[str, Any] | None] = list(self.optimizer_state_dicts())
        for i, kind in enumerate(self.kinds):
            if kind != self.agents[i].kind:
                som = build_agents(self.config, game, [kind])[0]
                som.load_from_nom(self.agents[i])
                self.agents[i] = som
                optimizer_states[i] = None  # a fresh Adam; the other learners keep theirs
        self.learners = self._build_learners(optimizer_states)

    def run(self) -> dict[str, float]:
        """Runs every phase; returns the last logged metrics. After :func:`request_stop` it
        raises KeyboardInterrupt at the end of the current batch."""
        global _running
        _running += 1
        try:
            return self._run()
        finally:
            _running -= 1

    def _run(self) -> dict[str, float]:
        phases = self.phases()
        frozen_offset = sum(p[1] for p in phases if p[0] == "frozen")
        for name, episodes, overlap, learn in phases:
            if self.stopped_early:
                break
            if self.episodes_done.get(name, 0) >= episodes:
                continue  # finished before a resume
            if name != "pretrain" and any(
                a.kind != k for a, k in zip(self.agents, self.kinds, strict=True)
            ):
                self._enter_adversarial()
            game = build_game(self.config, self.generator, overlap=overlap)
            namespace = "pretrain/" if name == "pretrain" else ""
            offset = frozen_offset if name == "train" else 0
            self._run_phase(name, game, episodes, learn, namespace, offset)
        return self.last_metrics

    def _run_phase(
        self,
        phase: str,
        game: TurnBasedGame,
        episodes: int,
        learn: bool,
        namespace: str,
        step_offset: int,
    ) -> None:
        tc = self.config.train
        done = start = self.episodes_done.get(phase, 0)
        if done == 0:
            self.window.clear()
        window = self.window  # metrics since the last log point (kept in checkpoints)
        next_log = (done // tc.log_every + 1) * tc.log_every
        next_ckpt = (done // tc.checkpoint_every + 1) * tc.checkpoint_every
        t0 = time.perf_counter()

        def flush() -> None:
            elapsed = time.perf_counter() - t0
            logged = {namespace + k: sum(v) / len(v) for k, v in window.items()}
            logged[namespace + "perf/episodes_per_s"] = (done - start) / max(elapsed, 1e-9)
            logged[namespace + "perf/wall_s"] = elapsed
            if self.stopped_early:
                logged[namespace + "perf/stopped_early"] = 1.0
            self.log(logged, step_offset + done)
            self.last_metrics = logged
            window.clear()

        while done < episodes:
            if tc.time_limit_s and time.perf_counter() - self.started > tc.time_limit_s:
                self.stopped_early = True
                break
            ro, metrics = play_training_batch(
                self.config, game, self.agents, self.generator, self.inference
            )
            if learn:
                metrics.update(self._learn(ro, game.num_goals))
            for k, v in metrics.items():
                if not math.isnan(v):
                    window[k].append(v)
            done += game.batch_size
            self.episodes_done[phase] = done
            if self.progress is not None:
                self.progress.update(game.batch_size)
                if "train/reward" in metrics:
                    self.progress.set_postfix(phase=phase, reward=f"{metrics['train/reward']:.2f}")
            if done >= next_log or done >= episodes:
                flush()
                next_log += tc.log_every
            if self.save is not None and learn and (done >= next_ckpt or done >= episodes):
                self.save(self.state_dict())
                next_ckpt += tc.checkpoint_every
            if _stop_requested:  # a batch boundary: the caller checkpoints this state
                raise KeyboardInterrupt("stop requested")
        if self.stopped_early:
            if window:
                flush()
            else:  # the last interval was already logged at this episode count
                self.log({namespace + "perf/stopped_early": 1.0}, step_offset + done)
                self.last_metrics[namespace + "perf/stopped_early"] = 1.0
            if self.save is not None and learn:
                self.save(self.state_dict())

    def _build_learners(
        self, optimizer_states: list[dict[str, Any] | None] | None = None
    ) -> list[PoolLearner]:
        return build_learners(self.agents, self.config, optimizer_states)

    def optimizer_state_dicts(self) -> list[dict[str, Any]]:
        """Each agent's Adam state as a ``torch.optim.Adam`` state dict (checkpoint format)."""
        return optimizer_state_dicts(self.agents, self.learners)

    def _learn(self, ro: Rollout, num_goals: int) -> dict[str, float]:
        """One update of every learner on the episodes it played; mean loss stats."""
        for a in self.agents:
            a.train()
        return update_learners(
            self.agents, self.learners, ro, num_goals, self.config, self.generator
        )

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the agents and continue: weights, optimisers, RNGs."""
        return {
            "config": self.config.to_json(),
            "agent_kinds": [a.kind for a in self.agents],
            "agents": [a.state_dict() for a in self.agents],
            "optimizers": self.optimizer_state_dicts(),
            "episodes_done": dict(self.episodes_done),
            "generator_state": self.generator.get_state(),
            "torch_rng_state": torch.get_rng_state(),
            "window": {k: list(v) for k, v in self.window.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continues from a checkpoint: agents (of the kinds saved, e.g. a Recipe SOM still
        pre-training as NOM), optimisers, every RNG, episode counts, the open interval."""
        self.agents = load_agents(state, self.config)
        self.learners = self._build_learners(list(state["optimizers"]))
        self.generator.set_state(state["generator_state"])
        torch.set_rng_state(state["torch_rng_state"])
        self.episodes_done = defaultdict(int, state["episodes_done"])
        self.window = defaultdict(list, {k: list(v) for k, v in state.get("window", {}).items()})


def load_agents(state: dict[str, Any], config: RunConfig) -> list[Agent]:
    """Agents rebuilt from a checkpoint ``state`` (as saved by :meth:`Trainer.state_dict`)."""
    game = build_game(config, make_generator(config), batch_size=1)
    agents = build_agents(config, game, list(state["agent_kinds"]))
    for agent, sd in zip(agents, state["agents"], strict=True):
        agent.load_state_dict(sd)
    return agents


def run_scripted(config: RunConfig, log: Logger, progress: Any = None) -> dict[str, float]:
    """Plays ``config.episodes`` with a scripted player in both slots (SPEC §4 yardsticks)
    and logs the same metrics as training runs."""
    from somlab.games.scripted import play_scripted

    generator = make_generator(config)
    game = build_game(config, generator, batch_size=min(config.batch_size, config.episodes))
    done = 0
    window: dict[str, list[float]] = defaultdict(list)
    next_log = config.train.log_every
    last: dict[str, float] = {}
    while done < config.episodes:
        stats = play_scripted(game, (config.model, config.opponent_model), generator)
        ret = stats.pop("return")
        metrics = _stats_metrics(config.game, stats, ret)
        for k, v in metrics.items():
            window[k].append(v)
        done += game.batch_size
        if progress is not None:
            progress.update(game.batch_size)
        if done >= next_log or done >= config.episodes:
            last = {k: sum(v) / len(v) for k, v in window.items()}
            log(last, done)
            window.clear()
            next_log += config.train.log_every
    return last


def _stats_metrics(
    game: str, stats: dict[str, torch.Tensor], returns: torch.Tensor
) -> dict[str, float]:
    if game == "coin":
        out = {"train/reward": stats["reward"].mean().item()}
        out.update({f"coin/{k}": stats[k].mean().item() for k in ("self", "other", "neither")})
        return out
    if game == "recipe":
        return {
            "train/reward": returns[:, 0].mean().item(),
            "recipe/win": stats["crafted"][:, 0].mean().item(),
            "recipe/win_opponent": stats["crafted"][:, 1].mean().item(),
        }
    return {"train/reward": returns.mean().item(), "door/success": stats["success"].mean().item()}
