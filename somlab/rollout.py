"""Playing one batch of B episodes: acting, SOM's online inference, and what the update needs.

Turn structure: at game step ``t`` the acting slot ``a`` acts with ``f_self`` from its own
view; the observing slot ``o = 1 - a`` then (SOM) runs goal inference on ``a``'s action
from ``a``'s view, and advances its ``f_other`` state. ``f_self`` advances only on a slot's
own turns, so each slot's own-turn sequence is what its learner trains on.

Shapes: per-step buffers are ``[T, B, ...]`` (T = game.max_steps, the acting row of each
episode); :func:`slot_sequences` regroups them per slot into ``[K, B, ...]`` own-turn
sequences (K = ceil(T / 2)), turn ``k`` of slot ``s`` being step ``2k + (first_mover != s)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import torch
import torch.nn.functional as F

from somlab.games.base import TurnBasedGame
from somlab.models.agents import Agent
from somlab.models.inference import advance_other_state, infer_other_goal
from somlab.models.network import LSTMState


@dataclass
class InferenceSettings:
    num_steps: int = 10
    lr: float = 0.1
    temperature: float = 1.0


class Sequences(NamedTuple):
    """One learner's own-turn data; all shapes ``[K, N, ...]`` (N sequences)."""

    obs: torch.Tensor  # [K, N, D]
    z_self: torch.Tensor  # [K, N, G]
    z_other: torch.Tensor | None  # [K, N, G] one-hot fed to f_self (SOM, TOG) or None
    actions: torch.Tensor  # [K, N] long
    logp: torch.Tensor  # [K, N] log-prob under the acting policy
    values: torch.Tensor  # [K, N]
    rewards: torch.Tensor  # [K, N] reward earned from this turn up to the next
    valid: torch.Tensor  # [K, N] bool: the turn was played (episode still running)
    pred_target: torch.Tensor  # [K, N] long: the other's next action, -1 if none


@dataclass
class Rollout:
    """Everything recorded while playing one batch."""

    first_mover: torch.Tensor  # [B]
    acting: torch.Tensor  # [T, B]
    obs: torch.Tensor  # [T, B, D] acting slot's view
    actions: torch.Tensor  # [T, B]
    logp: torch.Tensor  # [T, B]
    values: torch.Tensor  # [T, B]
    rewards: torch.Tensor  # [T, B, 2]
    step_valid: torch.Tensor  # [T, B]
    goals: torch.Tensor  # [B, 2]
    agent_ids: torch.Tensor  # [B, 2] learner index of each slot
    z_other_in: dict[int, torch.Tensor] = field(default_factory=dict)  # slot -> [T, B, G]
    estimate: torch.Tensor | None = None  # [T, B] argmax estimate of the observer after step t
    pred_correct: torch.Tensor | None = None  # [T, B] float: predicted other's next action
    stats: dict[str, torch.Tensor] = field(default_factory=dict)


def _sample(logits: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    probs = F.softmax(logits, dim=-1)
    return torch.multinomial(probs, 1, generator=generator).squeeze(1)


@torch.no_grad()
def play_batch(
    game: TurnBasedGame,
    agents: list[Agent],
    agent_ids: torch.Tensor,
    generator: torch.Generator,
    inference: InferenceSettings,
    greedy: bool = False,
) -> Rollout:
    """Plays B episodes of ``game`` (reset here) with ``agents``; ``agent_ids`` ``[B, 2]``
    maps each episode's slots to agents (Coin/Recipe: slot s -> agent s; Door: the pool)."""
    game.reset()
    B, T, dev = game.batch_size, game.max_steps, game.device
    K_goals = game.num_goals
    ar = torch.arange(B, device=dev)
    hidden = agents[0].net.hidden
    zeros = torch.zeros(B, 2, hidden, device=dev)
    self_h, self_c = zeros.clone(), zeros.clone()
    other_h, other_c = zeros.clone(), zeros.clone()
    opp_h, opp_c = zeros.clone(), zeros.clone()
    z_est = torch.full((B, 2, K_goals), 1.0 / K_goals, device=dev)  # paper: 1/K
    goal_onehot = F.one_hot(game.goals, K_goals).float()  # [B, 2, G]

    ro = Rollout(
        first_mover=game.first_mover.clone(),
        acting=torch.zeros(T, B, dtype=torch.long, device=dev),
        obs=torch.zeros(T, B, game.obs_dim, device=dev),
        actions=torch.zeros(T, B, dtype=torch.long, device=dev),
        logp=torch.zeros(T, B, device=dev),
        values=torch.zeros(T, B, device=dev),
        rewards=torch.zeros(T, B, 2, device=dev),
        step_valid=torch.zeros(T, B, dtype=torch.bool, device=dev),
        goals=game.goals.clone(),
        agent_ids=agent_ids.clone(),
    )
    kinds = {agents[int(i)].kind for i in agent_ids.unique()}
    has_som = "som" in kinds
    if has_som:
        ro.estimate = torch.full((T, B), -1, dtype=torch.long, device=dev)
    pred_next = torch.full((T, B), -1, dtype=torch.long, device=dev)
    for slot in (0, 1):
        dim = agents[int(agent_ids[0, slot])].net.other_dim
        if agents[int(agent_ids[0, slot])].kind in ("som", "tog"):
            ro.z_other_in[slot] = torch.zeros(T, B, dim, device=dev)

    for t in range(T):
        acting = game.acting_agent()
        observer = 1 - acting
        live = ~game.done
        obs = game.observe(acting)
        actions = torch.zeros(B, dtype=torch.long, device=dev)
        acting_ids = agent_ids[ar, acting]
        for index, agent in enumerate(agents):
            rows = (acting_ids == index).nonzero().squeeze(1)
            if rows.numel() == 0:
                continue
            slot = acting[rows]
            z_self = goal_onehot[rows, slot]
            z_b = None
            if agent.kind == "som":
                z_b = F.one_hot(z_est[rows, slot].argmax(-1), K_goals).float()
            elif agent.kind == "tog":
                z_b = goal_onehot[rows, 1 - slot]
            elif agent.kind == "spp":
                opp_state = LSTMState(opp_h[rows, slot], opp_c[rows, slot])
                opp_out, opp_new = agent.opponent_net.step(obs[rows], z_self, None, opp_state)
                opp_h[rows, slot], opp_c[rows, slot] = opp_new.h, opp_new.c
                z_b = opp_new.h
                pred_next[t, rows] = opp_out.logits.argmax(-1)
            out, new = agent.net.step(
                obs[rows], z_self, z_b, LSTMState(self_h[rows, slot], self_c[rows, slot])
            )
            self_h[rows, slot], self_c[rows, slot] = new.h, new.c
            a = out.logits.argmax(-1) if greedy else _sample(out.logits, generator)
            actions[rows] = a
            ro.logp[t, rows] = F.log_softmax(out.logits, -1).gather(1, a[:, None]).squeeze(1)
            ro.values[t, rows] = out.value
            if out.pred_logits is not None:
                pred_next[t, rows] = out.pred_logits.argmax(-1)
            if z_b is not None and agent.kind in ("som", "tog"):
                for s in (0, 1):
                    mine = slot == s
                    if mine.any():
                        ro.z_other_in[s][t, rows[mine]] = z_b[mine]
        # SOM observers infer the acting agent's goal from its action (Algorithm 1, l.13-18).
        if has_som:
            observer_ids = agent_ids[ar, observer]
            for index, agent in enumerate(agents):
                if agent.kind != "som":
                    continue
                rows = (observer_ids == index).nonzero().squeeze(1)
                if rows.numel() == 0:
                    continue
                slot = observer[rows]
                saved = LSTMState(other_h[rows, slot], other_c[rows, slot])
                z_self = goal_onehot[rows, slot]
                z_new = infer_other_goal(
                    agent.net,
                    obs[rows],
                    z_self,
                    z_est[rows, slot],
                    saved,
                    actions[rows],
                    inference.num_steps,
                    inference.lr,
                    inference.temperature,
                    generator,
                    live=live[rows].float(),
                )
                keep = live[rows, None]
                z_new = torch.where(keep, z_new, z_est[rows, slot])
                z_est[rows, slot] = z_new
                adv = advance_other_state(agent.net, obs[rows], z_self, z_new, saved)
                other_h[rows, slot] = torch.where(keep, adv.h, saved.h)
                other_c[rows, slot] = torch.where(keep, adv.c, saved.c)
                ro.estimate[t, rows] = z_new.argmax(-1)
        ro.acting[t] = acting
        ro.obs[t] = obs
        ro.actions[t] = actions
        ro.step_valid[t] = live
        ro.rewards[t] = game.step(actions).rewards

    # Prediction accuracy of the other's next action (IPP, SPP): made at step t, the
    # other's action is at step t+1.
    valid_next = torch.zeros_like(ro.step_valid)
    valid_next[:-1] = ro.step_valid[1:]
    target = torch.full_like(pred_next, -1)
    target[:-1] = ro.actions[1:]
    target = torch.where(valid_next, target, torch.full_like(target, -1))
    ro.pred_correct = torch.where(
        target >= 0, (pred_next == target).float(), torch.full_like(ro.logp, float("nan"))
    )
    ro.pred_correct = torch.where(
        pred_next >= 0, ro.pred_correct, torch.full_like(ro.logp, float("nan"))
    )
    ro.stats = game.episode_stats()
    ro.stats["ended_at"] = game.ended_at.clone()
    return ro


def slot_sequences(ro: Rollout, slot: int, num_goals: int) -> Sequences:
    """Slot ``slot``'s own turns as ``[K, B, ...]`` sequences (see module docstring)."""
    T, B = ro.actions.shape
    K = (T + 1) // 2
    offset = (ro.first_mover != slot).long()  # [B] 0 if this slot moves first
    k = torch.arange(K, device=ro.actions.device)[:, None]
    steps = 2 * k + offset[None, :]  # [K, B]
    in_range = steps < T
    steps_c = steps.clamp(max=T - 1)
    cols = torch.arange(B, device=ro.actions.device)[None, :].expand(K, -1)

    def pick(x: torch.Tensor) -> torch.Tensor:
        return x[steps_c, cols]

    valid = in_range & pick(ro.step_valid)
    # Reward earned from this turn up to (not including) the slot's next turn; the
    # second mover's first turn also collects step 0's reward.
    r = ro.rewards[:, :, slot]  # [T, B]
    r_next = torch.zeros_like(r)
    r_next[:-1] = r[1:]
    rewards = torch.where(in_range, pick(r) + pick(r_next), torch.zeros_like(pick(r)))
    rewards[0] += torch.where(offset == 1, r[0], torch.zeros_like(r[0]))
    target = torch.full_like(ro.actions, -1)
    target[:-1] = torch.where(
        ro.step_valid[1:], ro.actions[1:], torch.full_like(ro.actions[1:], -1)
    )
    pred_target = torch.where(valid, pick(target), torch.full_like(pick(target), -1))
    z_self = F.one_hot(ro.goals[:, slot], num_goals).float()[None].expand(K, -1, -1)
    z_other = ro.z_other_in.get(slot)
    return Sequences(
        obs=pick(ro.obs),
        z_self=z_self,
        z_other=pick(z_other) if z_other is not None else None,
        actions=pick(ro.actions),
        logp=pick(ro.logp),
        values=pick(ro.values),
        rewards=rewards,
        valid=valid,
        pred_target=pred_target,
    )
