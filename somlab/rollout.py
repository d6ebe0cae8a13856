"""The pooled backend's rollout (``train.backend = "pooled"``): :func:`play_batch` plays one
batch of B episodes with the agents of one kind acting and inferring together
(:mod:`somlab.models.pool`), their weights stacked once per batch, each step's rows grouped
per agent and every layer one batched matrix product, so Door's pool of 5 costs one pass per
step, not five. :func:`somlab.reference.play_batch` is its per-agent twin (the same
signature and :class:`~somlab.backend.records.Rollout`); the turn structure, the shapes and
the parts of a step both play alike are in :mod:`somlab.backend.records`.

A slot may be played by a scripted player instead of an agent (Recipe's ``--opponent
doubled-first``): its agent id is :data:`~somlab.factories.SCRIPTED_ID`, and
``play_batch(..., scripted=player)`` takes its moves from ``player``
(:mod:`somlab.games.scripted`). A SOM agent facing it infers its goal as it infers an
agent's, from its view and its actions.

:func:`exact_estimates` scores an already played batch with exact inference (the
posterior over the goals), whatever inference played it.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F

from somlab.backend.records import (
    InferenceSettings,
    Rollout,
    StepRecord,
    initial_estimate,
    prediction_accuracy,
    scripted_move,
    scripted_rows,
    som_goal_input,
    step_record,
    wrong_goals,
)
from somlab.factories import SCRIPTED_ID
from somlab.games.base import TurnBasedGame
from somlab.games.scripted import Player
from somlab.models import pool
from somlab.models.agents import Agent
from somlab.models.inference import update_log_posterior
from somlab.models.network import LSTMState
from somlab.models.pool import RowGroups, StackedAgent, group_by_kind, group_rows, stack_agents
from somlab.models.sparse import Observations, SparseObserver, SparseRows, stack_rows


def _sample(logits: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    probs = F.softmax(logits, dim=-1)
    return torch.multinomial(probs, 1, generator=generator).squeeze(1)


class _Groups:
    """The agents of one batch grouped by kind (:func:`group_by_kind`), each group's weights
    stacked once for the batch: Door's pool and Coin's pair are one group, Recipe may pair
    two kinds. ``group_of`` / ``member_of`` ``[num agents]`` map an agent to its group and to
    its position in it."""

    def __init__(
        self,
        agents: list[Agent],
        device: torch.device,
        basis: torch.Tensor | None = None,
        scripted: bool = False,
    ) -> None:
        self.scripted = scripted  # some ids are SCRIPTED_ID: rows of no group
        self.members = group_by_kind(agents)
        self.stacks = [stack_agents([agents[i] for i in m], basis) for m in self.members]
        group_of, member_of = [0] * len(agents), [0] * len(agents)
        for g, members in enumerate(self.members):
            for j, i in enumerate(members):
                group_of[i], member_of[i] = g, j
        self.group_of = torch.tensor(group_of, device=device)
        self.member_of = torch.tensor(member_of, device=device)
        self._recent: list[tuple[torch.Tensor, list]] = []

    def rows(self, ids: torch.Tensor) -> list[tuple[StackedAgent, torch.Tensor, RowGroups]]:
        """For episode rows played by agents ``ids`` ``[B]``: per group with rows, its stack,
        its rows ``[N]`` and their grouping per agent. The last few answers are kept: the
        acting and observing agents of a step repeat every two steps (Coin, Recipe)."""
        for seen, answer in self._recent:
            if torch.equal(seen, ids):
                return answer
        answer = self._rows(ids)
        self._recent = [(ids, answer), *self._recent[:3]]
        return answer

    def _rows(self, ids: torch.Tensor) -> list[tuple[StackedAgent, torch.Tensor, RowGroups]]:
        out = []
        for g, stack in enumerate(self.stacks):
            if len(self.stacks) == 1 and not self.scripted:
                rows = torch.arange(ids.shape[0], device=ids.device)
            elif self.scripted:
                mine = (ids != SCRIPTED_ID) & (self.group_of[ids.clamp(min=0)] == g)
                rows = mine.nonzero().squeeze(1)
                if rows.numel() == 0:
                    continue
            else:
                rows = (self.group_of[ids] == g).nonzero().squeeze(1)
                if rows.numel() == 0:
                    continue
            out.append((stack, rows, group_rows(self.member_of[ids[rows]], stack.net.size)))
        return out


@torch.no_grad()
def play_batch(
    game: TurnBasedGame,
    agents: list[Agent],
    agent_ids: torch.Tensor,
    generator: torch.Generator,
    inference: InferenceSettings,
    greedy: bool = False,
    sparse_obs: bool = True,
    scripted: Player | None = None,
    recorder: Callable[[StepRecord], None] | None = None,
) -> Rollout:
    """Plays B episodes of ``game`` (reset here) with ``agents``; ``agent_ids`` ``[B, 2]``
    maps each episode's slots to agents (Coin/Recipe: slot s -> agent s; Door: the pool),
    or to the ``scripted`` player where it is :data:`SCRIPTED_ID` (:func:`scripted_move`;
    its rows' ``logp`` and ``values`` are 0). ``recorder``, if given, sees a
    :class:`~somlab.backend.records.StepRecord` after every step (it draws no random numbers
    and changes nothing of the rollout).

    The agents of one kind act (and infer) together on stacked weights
    (:mod:`somlab.models.pool`). Random numbers per step: one ``multinomial`` over the B
    episodes for the actions (unless ``greedy``), then per inference iteration one
    ``[N, K]`` Gumbel draw over the N episodes whose observer is a SOM agent (exact
    inference, ``inference.method = "exact"``, draws none). With
    ``sparse_obs`` the networks read each step's observation as the viewer's empty-board
    row and the non-zero features beyond it (:mod:`somlab.models.sparse`; the same sums),
    built without the dense rows, and the rollout keeps only those (``obs_rows``;
    ``dense_obs()`` gives the dense ``[T, B, D]``).
    """
    game.reset()
    B, T, dev = game.batch_size, game.max_steps, game.device
    K_goals = game.num_goals
    ar = torch.arange(B, device=dev)
    hidden = agents[0].net.hidden
    zeros = torch.zeros(B, 2, hidden, device=dev)
    self_h, self_c = zeros.clone(), zeros.clone()
    # f_other's state; exact inference keeps one per candidate goal, [B, 2, K, H]
    other = torch.zeros(B, 2, K_goals, hidden, device=dev) if inference.exact else zeros
    other_h, other_c = other.clone(), other.clone()
    opp_h, opp_c = zeros.clone(), zeros.clone()
    z_est = initial_estimate(B, K_goals, inference, dev)
    goal_onehot = F.one_hot(game.goals, K_goals).float()  # [B, 2, G]
    wrong_onehot = F.one_hot(wrong_goals(game.name, game.goals, K_goals), K_goals).float()
    logits = torch.zeros(B, game.num_actions, device=dev)  # the acting rows' policy logits
    values = torch.zeros(B, device=dev)

    ro = Rollout(
        first_mover=game.first_mover.clone(),
        acting=torch.zeros(T, B, dtype=torch.long, device=dev),
        obs=None if sparse_obs else torch.zeros(T, B, game.obs_dim, device=dev),
        actions=torch.zeros(T, B, dtype=torch.long, device=dev),
        logp=torch.zeros(T, B, device=dev),
        values=torch.zeros(T, B, device=dev),
        rewards=torch.zeros(T, B, 2, device=dev),
        step_valid=torch.zeros(T, B, dtype=torch.bool, device=dev),
        goals=game.goals.clone(),
        agent_ids=agent_ids.clone(),
    )
    by_script = scripted_rows(agent_ids, scripted)
    sparse = SparseObserver(game) if sparse_obs else None
    groups = _Groups(agents, dev, sparse.basis if sparse else None, by_script is not None)
    kinds = {agents[int(i)].kind for i in agent_ids.unique() if i != SCRIPTED_ID}
    has_som = "som" in kinds
    if has_som:
        ro.estimate = torch.full((T, B), -1, dtype=torch.long, device=dev)
    pred_next = torch.full((T, B), -1, dtype=torch.long, device=dev)
    z_other_slots = [
        s
        for s in (0, 1)
        if agent_ids[0, s] != SCRIPTED_ID and agents[int(agent_ids[0, s])].kind in ("som", "tog")
    ]  # the kind of a slot is the same in every episode of a batch
    z_other_in = torch.zeros(2, T, B, K_goals, device=dev) if z_other_slots else None
    obs_rows: list[SparseRows] = []

    for t in range(T):
        acting = game.acting_agent()
        observer = 1 - acting
        live = ~game.done
        if sparse:  # the viewer's empty-board base row and the non-zeros beyond it
            obs_in = sparse.observe(acting)
            obs_rows.append(obs_in)
        else:
            obs_in = game.observe(acting)
        # the predictions' logits, for a recorder only: NaN in rows of other kinds
        pred_logits = None if recorder is None else torch.full_like(logits, float("nan"))
        for stack, rows, rg in groups.rows(agent_ids[ar, acting]):
            slot = acting[rows]
            obs_g = rg.gather(obs_in[rows])
            z_self = rg.gather(goal_onehot[rows, slot])
            z_b = None  # [N, ·] in row order
            z_b_g = None  # [P, M, ·] per agent
            if stack.kind == "som":
                z_b = som_goal_input(
                    inference.policy_estimate,
                    z_est[rows, slot],
                    goal_onehot[rows, 1 - slot],
                    wrong_onehot[rows, slot],
                    before_evidence=t == 0,
                )
            elif stack.kind == "tog":
                z_b = goal_onehot[rows, 1 - slot]
            elif stack.kind == "spp":
                opp = LSTMState(rg.gather(opp_h[rows, slot]), rg.gather(opp_c[rows, slot]))
                opp_out, opp = pool.step(stack.opponent, obs_g, z_self, None, opp)
                opp_h[rows, slot], opp_c[rows, slot] = rg.scatter(opp.h), rg.scatter(opp.c)
                z_b_g = opp.h
                opp_logits = rg.scatter(opp_out.logits)
                pred_next[t, rows] = opp_logits.argmax(-1)
                if pred_logits is not None:
                    pred_logits[rows] = opp_logits
            if z_b is not None:
                z_b_g = rg.gather(z_b)
            state = LSTMState(rg.gather(self_h[rows, slot]), rg.gather(self_c[rows, slot]))
            out, new = pool.step(stack.net, obs_g, z_self, z_b_g, state)
            self_h[rows, slot], self_c[rows, slot] = rg.scatter(new.h), rg.scatter(new.c)
            logits[rows] = rg.scatter(out.logits)
            values[rows] = rg.scatter(out.value)
            if out.pred_logits is not None:
                own_logits = rg.scatter(out.pred_logits)
                pred_next[t, rows] = own_logits.argmax(-1)
                if pred_logits is not None:
                    pred_logits[rows] = own_logits
            if z_other_in is not None and stack.kind in ("som", "tog"):
                z_other_in[slot, t, rows] = z_b
        actions = logits.argmax(-1) if greedy else _sample(logits, generator)
        ro.logp[t] = F.log_softmax(logits, -1).gather(1, actions[:, None]).squeeze(1)
        ro.values[t] = values
        mover = None  # the rows a scripted player moves
        if by_script is not None:
            actions, mover = scripted_move(game, by_script, scripted, actions, generator)
            ro.logp[t, mover] = 0.0
            ro.values[t, mover] = 0.0
        # SOM observers infer the acting agent's goal from its action (Algorithm 1, l.13-18;
        # or exactly, the posterior over the goals: inference.method).
        if has_som:
            ids = agent_ids[ar, observer]
            z = (z_est, other_h, other_c)
            args = (obs_in, goal_onehot, actions, live, inference, generator)
            infer_other_goals(groups, ids, observer, *args, *z, ro.estimate[t])
        ro.acting[t] = acting
        if not sparse_obs:
            ro.obs[t] = obs_in
        ro.actions[t] = actions
        ro.step_valid[t] = live
        ro.rewards[t] = game.step(actions).rewards
        if recorder is not None:
            rec = step_record(t, game, acting, actions, live, logits, pred_logits, z_est, mover)
            recorder(rec)
    if z_other_in is not None:
        ro.z_other_in = {s: z_other_in[s] for s in z_other_slots}

    ro.pred_correct = prediction_accuracy(ro, pred_next)
    if sparse_obs:
        ro.obs_rows = stack_rows(obs_rows)
    ro.stats = game.episode_stats()
    ro.stats["ended_at"] = game.ended_at.clone()
    return ro


def infer_other_goals(
    groups: _Groups,
    ids: torch.Tensor,
    observer: torch.Tensor,
    obs: Observations,
    goal_onehot: torch.Tensor,
    actions: torch.Tensor,
    live: torch.Tensor,
    inference: InferenceSettings,
    generator: torch.Generator | None,
    belief: torch.Tensor,
    h: torch.Tensor,
    c: torch.Tensor,
    estimate: torch.Tensor,
) -> None:
    """One step of every SOM observer's inference of the acting agent's goal from its
    ``actions`` ``[B]`` (Algorithm 1, l.13-18), in place: the observers' ``belief``
    ``[B, 2, K]`` (SGD's estimate, or the log posterior: ``inference.method``), their
    ``f_other`` states ``h``, ``c`` (``[B, 2, H]``; exact: ``[B, 2, K, H]``, one per
    candidate goal) and ``estimate`` ``[B]``, the argmax. ``ids`` ``[B]``: the observer's
    agent; ``observer`` ``[B]``: its slot. Episodes that are not ``live`` keep all three."""
    for stack, rows, rg in groups.rows(ids):
        if stack.kind != "som":
            continue
        slot = observer[rows]
        saved = LSTMState(h[rows, slot], c[rows, slot])
        z_old = belief[rows, slot]
        goal = goal_onehot[rows, slot]
        if inference.exact:
            log_lik, advanced = pool.goal_log_likelihoods(
                stack.net, rg, obs[rows], goal, saved, actions[rows]
            )
            z_new = update_log_posterior(z_old, log_lik)
        else:
            z_new, advanced = pool.infer_and_advance(
                stack.net,
                rg,
                obs[rows],
                goal,
                z_old,
                saved,
                actions[rows],
                inference.num_steps,
                inference.lr,
                inference.temperature,
                generator,
                live=live[rows].float(),
                compiled=inference.compiled,
            )
        keep = live[rows, None]
        keep_state = keep.view(-1, *[1] * (advanced.h.dim() - 1))  # [N, 1] or [N, 1, 1]
        z_new = torch.where(keep, z_new, z_old)
        belief[rows, slot] = z_new
        h[rows, slot] = torch.where(keep_state, advanced.h, saved.h)
        c[rows, slot] = torch.where(keep_state, advanced.c, saved.c)
        estimate[rows] = z_new.argmax(-1)


def exact_estimates(
    ro: Rollout,
    agents: list[Agent],
    num_goals: int,
    distinct_goals: bool = False,
) -> torch.Tensor:
    """What exact inference would have estimated on an already played batch: for every SOM
    observer, the argmax of the posterior over the other's goal after each of the other's
    actions, ``[T, B]`` as ``ro.estimate`` (−1 where no SOM observer updated). The actions
    stay those played, whatever inference played them, so SGD's estimates and the exact
    posterior are scored on the same rollouts (:func:`somlab.metrics.inference_outcome`).

    The recurrences are :func:`play_batch`'s under ``inference.method = "exact"``: one
    ``f_other`` state per candidate goal, a uniform prior; ``distinct_goals`` gives the
    observer's own goal prior 0 instead (Coin draws two different goals).
    """
    T, B = ro.actions.shape
    dev = ro.actions.device
    ar = torch.arange(B, device=dev)
    hidden = agents[0].net.hidden
    h = torch.zeros(B, 2, num_goals, hidden, device=dev)
    c = torch.zeros_like(h)
    goal_onehot = F.one_hot(ro.goals, num_goals).float()  # [B, 2, K]
    log_post = torch.full((B, 2, num_goals), -math.log(num_goals), device=dev)
    if distinct_goals:
        log_post = F.log_softmax(log_post.masked_fill(goal_onehot.bool(), -math.inf), -1)
    estimate = torch.full((T, B), -1, dtype=torch.long, device=dev)
    basis = ro.obs_rows.basis if ro.obs_rows is not None else None
    scripted = bool((ro.agent_ids == SCRIPTED_ID).any())
    groups, exact = _Groups(agents, dev, basis, scripted), InferenceSettings.of(method="exact")
    with torch.no_grad():
        for t in range(T):
            observer = 1 - ro.acting[t]
            obs = ro.obs_rows[t] if ro.obs_rows is not None else ro.obs[t]
            args = (obs, goal_onehot, ro.actions[t], ro.step_valid[t], exact, None)
            infer_other_goals(
                groups, ro.agent_ids[ar, observer], observer, *args, log_post, h, c, estimate[t]
            )
    return estimate
