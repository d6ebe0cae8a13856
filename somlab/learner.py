"""The pooled backend (``train.backend = "pooled"``, the default): the agents of one kind
act, infer and learn together on stacked weights.

:func:`somlab.rollout.play_batch` plays the batch; :func:`update_learners` takes the
optimisation steps of one batch for all learners of one kind at once (Door's pool of 5,
Coin's pair) on their stacked parameters (:func:`update_pool`, with
:class:`~somlab.optim.StackedAdam`). It computes the numbers of the reference backend
(:mod:`somlab.reference`: each agent on its own, one ``torch.optim.Adam`` each), as
tests/test_backends.py checks; the loss terms are both backends' (:mod:`somlab.losses`).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import torch
from torch.nn.utils.rnn import pad_sequence

from somlab.backend import Backend, OptimizerStates
from somlab.backend.records import Rollout, Sequences, slot_sequences
from somlab.config import RunConfig
from somlab.factories import SCRIPTED_ID
from somlab.losses import actor_critic_loss, advantages, draw_minibatches, model_outputs
from somlab.models.agents import Agent
from somlab.models.pool import (
    StackedAgent,
    group_by_kind,
    group_rows,
    stack_parameters,
    stacked_agent,
    unroll,
    write_back,
)
from somlab.models.sparse import as_sparse, cat_observations, take_columns
from somlab.optim import StackedAdam
from somlab.rollout import play_batch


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
    those of :func:`~somlab.backend.records.learner_sequences` for it, in the same order."""
    per_slot = [slot_sequences(ro, slot, num_goals, sparse=True) for slot in (0, 1)]
    fields = []
    for a, b in zip(*per_slot, strict=True):
        if a is None and b is None:
            fields.append(None)
            continue
        a = a if a is not None else torch.zeros_like(b)  # a slot whose kind has no z_other
        b = b if b is not None else torch.zeros_like(a)
        # [K, 2B, ...]: slot 0's episodes, then slot 1's (the observations may be sparse)
        fields.append(cat_observations([a, b], dim=1))
    both = Sequences(*fields)
    learner = torch.cat([ro.agent_ids[:, 0], ro.agent_ids[:, 1]])  # [2B]
    dev = learner.device
    position = torch.full((max(int(learner.max()), *members) + 1,), -1, device=dev)
    position[torch.tensor(members, device=dev)] = torch.arange(len(members), device=dev)
    member = position[learner]  # each column's member position, -1 for other agents
    member[learner == SCRIPTED_ID] = -1  # a scripted player's columns: no agent's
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


def _take(x: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """Columns ``cols`` ``[P, M]`` of each agent: ``[K, P, N, ...]`` -> ``[K, P, M, ...]``
    (:func:`~somlab.models.sparse.take_columns`)."""
    return take_columns(x, cols)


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
    """:func:`somlab.reference.update_agent` for P agents of one kind at once, on their
    pooled ``[K, P, N]`` sequences (:func:`pool_sequences`): one loss whose term p is agent p's loss
    (masked means per agent), one backward, gradient-norm clipping per agent, one
    :class:`StackedAdam` step. The agents' parameters are stacked, updated and written back.
    Returns each loss term's mean over each agent's steps, ``[P]`` (NaN: no step).
    """
    tc = config.train
    compiled = config.compiles()
    first = agents[0]
    params = stack_parameters(agents, requires_grad=True)
    adv, returns = advantages(seq, config, dim=(0, 2))
    if tc.sparse_observations:
        seq = seq._replace(obs=as_sparse(seq.obs))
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
    pair, one or two Recipe agents. ``learns`` False: frozen agents, which keep their Adam
    state here and take no update."""

    members: list[int]  # indices into the list of agents
    optimizer: StackedAdam
    learns: bool = True


def build_learners(
    agents: list[Agent],
    config: RunConfig,
    optimizer_states: OptimizerStates,
    frozen: frozenset[int] = frozenset(),
) -> list[PoolLearner]:
    """One :class:`PoolLearner` per group of same-kind agents (:func:`group_by_kind`), its
    Adam state from ``optimizer_states`` (per agent, ``torch.optim.Adam`` format; ``None``:
    fresh); the ``frozen`` agents of a group apart, in one that does not learn."""
    learners = []
    for group in group_by_kind(agents):
        for learns in (True, False):
            members = [i for i in group if (i not in frozen) == learns]
            if not members:
                continue
            optimizer = StackedAdam(len(members), config)
            for j, i in enumerate(members):
                if optimizer_states[i] is not None:
                    optimizer.load_agent_state_dict(j, agents[i], optimizer_states[i])
            learners.append(PoolLearner(members, optimizer, learns))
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
    learners (as one :func:`~somlab.reference.update_agent` per learner gives them).

    Each group of same-kind learners (Door: the whole pool) is updated at once by
    :func:`update_pool`. Minibatches are drawn learner by learner, in learner order, exactly
    as :func:`~somlab.reference.update_agent` draws them; learners without episodes, and
    frozen agents (a :class:`PoolLearner` that does not learn), draw nothing and do not step.
    """
    stats: dict[str, float] = defaultdict(float)
    device = ro.actions.device
    ids = ro.agent_ids.flatten()
    counts = torch.bincount(ids[ids != SCRIPTED_ID], minlength=len(agents)).tolist()
    learning = {i for learner in learners if learner.learns for i in learner.members}
    plans = [
        draw_minibatches(n, config, generator, device) if n and i in learning else []
        for i, n in enumerate(counts)
    ]
    for learner in learners:
        if not learner.learns:
            continue
        members = learner.members
        minibatches = pool_minibatches([plans[i] for i in members])
        if not minibatches:
            continue
        seq, _ = pool_sequences(ro, members, num_goals)
        group = [agents[i] for i in members]
        terms = update_pool(group, learner.optimizer, seq, minibatches, config)
        played = torch.tensor([counts[i] > 0 for i in members], device=device)
        for k, v in terms.items():
            stats[k] += v[played].sum().item() / len(learning)
    return dict(stats)


class PooledBackend(Backend, name="pooled"):
    """``train.backend = "pooled"``: the agents of one kind act, infer and learn together on
    stacked weights (:func:`somlab.rollout.play_batch`, :func:`update_learners`)."""

    @property
    def play_batch(self) -> Callable[..., Rollout]:
        return partial(play_batch, sparse_obs=self.config.train.sparse_observations)

    def restore(self, optimizer_states: OptimizerStates) -> None:
        self.learners = build_learners(self.agents, self.config, optimizer_states, self.frozen)

    def learn(self, ro: Rollout, num_goals: int, generator: torch.Generator) -> dict[str, float]:
        return update_learners(self.agents, self.learners, ro, num_goals, self.config, generator)

    def optimizer_state_dicts(self) -> list[dict[str, Any]]:
        return optimizer_state_dicts(self.agents, self.learners)
