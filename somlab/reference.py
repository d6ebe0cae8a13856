"""The reference backend (``train.backend = "reference"``): Algorithm 1 in plain per-agent PyTorch.

One batch of B episodes is played step by step. At each step the acting agent of every
episode acts with its own network, on the rows (episodes) it plays; then every SOM agent
observing that move infers the mover's goal with its own network (paper §3, Algorithm 1,
lines 13–18; :func:`~somlab.models.inference.infer_other_goal`: the whole network each
iteration, autograd, SGD on the estimate alone) and advances its ``f_other`` state (with
``inference.method = "exact"`` it updates instead the posterior over the goals, one
``f_other`` state per candidate goal: :func:`~somlab.models.inference.goal_log_likelihoods`).
After the batch, each learner takes its update on its own turns with its own
``torch.optim.Adam`` (:func:`update_agent`; the losses of :mod:`somlab.losses`).

This is the method as the paper writes it, and the place to change it. The default
``"pooled"`` backend (:func:`somlab.rollout.play_batch`, :class:`somlab.learner.PooledBackend`)
computes the same numbers with the agents of one kind stacked; tests/test_backends.py checks
the two against each other through the interface both offer (:class:`ReferenceBackend`,
:class:`somlab.backend.Backend`). What both play with and record (the settings, the
:class:`~somlab.backend.records.Rollout`, the parts of a step they play alike) is
:mod:`somlab.backend.records`; this module imports nothing of the pooled backend.

Random numbers are drawn as the pooled backend draws them, so that one seed gives one run
on either: per step, one ``multinomial`` over the batch for the actions, then one
``[num_steps, N, K]`` uniform draw over the N rows whose observer is a SOM agent (each
observer takes its rows; none for exact inference); per update, each learner's
minibatches, learner by learner. A slot played by a scripted player (agent id
:data:`~somlab.factories.SCRIPTED_ID`) takes its move from it, drawn after the actions; an
agent the trainer freezes (``frozen``: Recipe's opponent with ``train.opponent_learns``
false) plays and takes no update.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

from somlab.backend import Backend, OptimizerStates, make_optimizer
from somlab.backend.records import (
    InferenceSettings,
    Rollout,
    Sequences,
    StepRecord,
    initial_estimate,
    learner_sequences,
    prediction_accuracy,
    scripted_move,
    scripted_rows,
    som_goal_input,
    step_record,
    wrong_goals,
)
from somlab.config import RunConfig
from somlab.factories import SCRIPTED_ID
from somlab.games.base import TurnBasedGame
from somlab.games.scripted import Player
from somlab.losses import actor_critic_loss, advantages, draw_minibatches, model_outputs
from somlab.models.agents import Agent
from somlab.models.inference import (
    advance_other_state,
    goal_log_likelihoods,
    infer_other_goal,
    update_log_posterior,
)
from somlab.models.network import LSTMState

# ----------------------------------------------------------------------------- rollout


@torch.no_grad()
def play_batch(
    game: TurnBasedGame,
    agents: list[Agent],
    agent_ids: torch.Tensor,
    generator: torch.Generator,
    inference: InferenceSettings,
    greedy: bool = False,
    recorder: Callable[[StepRecord], None] | None = None,
    scripted: Player | None = None,
) -> Rollout:
    """Plays B episodes of ``game`` (reset here) with ``agents``; ``agent_ids`` ``[B, 2]``
    maps each episode's slots to agents, or to the ``scripted`` player where it is
    :data:`~somlab.factories.SCRIPTED_ID`. The same signature and :class:`Rollout` as
    :func:`somlab.rollout.play_batch` (observations recorded dense, ``ro.obs``).
    ``recorder``, if given, sees a :class:`StepRecord` after every step (it draws no
    random numbers and changes nothing of the rollout)."""
    game.reset()
    B, T, K, dev = game.batch_size, game.max_steps, game.num_goals, game.device
    everyone = torch.arange(B, device=dev)
    hidden = agents[0].net.hidden
    zeros = torch.zeros(B, 2, hidden, device=dev)  # [episode, slot, H]
    self_h, self_c, opp_h, opp_c = (zeros.clone() for _ in range(4))
    # f_other's state: exact inference keeps one per candidate goal, [episode, slot, K, H]
    other = torch.zeros(B, 2, K, hidden, device=dev) if inference.exact else zeros
    other_h, other_c = other.clone(), other.clone()
    z_est = initial_estimate(B, K, inference, dev)  # each slot's estimate; paper: 1/K
    goal = F.one_hot(game.goals, K).float()  # [B, 2, K]
    wrong_goal = F.one_hot(wrong_goals(game.name, game.goals, K), K).float()  # ablation
    by_script = scripted_rows(agent_ids, scripted)
    # the kind of each agent id; a scripted slot's is its own, no model's
    kinds = {i: agent.kind for i, agent in enumerate(agents)} | {SCRIPTED_ID: "scripted"}
    played = [kinds[i] for i in agent_ids.unique().tolist()]
    z_other_slots = [s for s in (0, 1) if kinds[int(agent_ids[0, s])] in ("som", "tog")]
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
        estimate=torch.full((T, B), -1, dtype=torch.long, device=dev) if "som" in played else None,
    )
    pred_next = torch.full((T, B), -1, dtype=torch.long, device=dev)
    z_other_in = torch.zeros(2, T, B, K, device=dev)  # what f_self was fed as z_b (SOM, TOG)

    for t in range(T):
        acting = game.acting_agent()  # [B] the slot that moves
        observer = 1 - acting
        live = ~game.done
        obs = game.observe(acting)  # [B, D] the mover's view
        logits = torch.zeros(B, game.num_actions, device=dev)
        values = torch.zeros(B, device=dev)
        pred_logits = torch.full((B, game.num_actions), float("nan"), device=dev)
        # Acting: each agent on the rows where it moves, with its own networks.
        for i, agent in enumerate(agents):
            rows = (agent_ids[everyone, acting] == i).nonzero().squeeze(1)
            if rows.numel() == 0:
                continue
            slot = acting[rows]
            z_self = goal[rows, slot]
            z_b = None  # f_self's second goal input
            if agent.kind == "som":  # the paper's unless an evaluation ablates it
                z_b = som_goal_input(
                    inference.policy_estimate,
                    z_est[rows, slot],
                    goal[rows, 1 - slot],
                    wrong_goal[rows, slot],
                    before_evidence=t == 0,
                )
            elif agent.kind == "tog":
                z_b = goal[rows, 1 - slot]
            elif agent.kind == "spp":  # the opponent network's hidden state is z_b
                state = LSTMState(opp_h[rows, slot], opp_c[rows, slot])
                opp_out, state = agent.opponent_net.step(obs[rows], z_self, None, state)
                opp_h[rows, slot], opp_c[rows, slot] = state
                z_b = state.h
                pred_next[t, rows] = opp_out.logits.argmax(-1)
                pred_logits[rows] = opp_out.logits
            state = LSTMState(self_h[rows, slot], self_c[rows, slot])
            out, state = agent.net.step(obs[rows], z_self, z_b, state)
            self_h[rows, slot], self_c[rows, slot] = state
            logits[rows], values[rows] = out.logits, out.value
            if out.pred_logits is not None:  # IPP's prediction head
                pred_next[t, rows] = out.pred_logits.argmax(-1)
                pred_logits[rows] = out.pred_logits
            if agent.kind in ("som", "tog"):
                z_other_in[slot, t, rows] = z_b
        if greedy:
            actions = logits.argmax(-1)
        else:
            probs = F.softmax(logits, dim=-1)
            actions = torch.multinomial(probs, 1, generator=generator).squeeze(1)
        ro.logp[t] = F.log_softmax(logits, -1).gather(1, actions[:, None]).squeeze(1)
        ro.values[t] = values
        mover = None  # the rows a scripted player moves
        if by_script is not None:  # the scripted player's move where it is the mover
            actions, mover = scripted_move(game, by_script, scripted, actions, generator)
            ro.logp[t, mover] = 0.0
            ro.values[t, mover] = 0.0
        # Inference: every SOM observer on the mover's action, from the mover's view.
        inferring = torch.tensor(
            [kinds[i] == "som" for i in agent_ids[everyone, observer].tolist()], device=dev
        )
        som_rows = inferring.nonzero().squeeze(1)
        if som_rows.numel():
            if not inference.exact:  # the Gumbel noise of every SGD iteration, in one draw
                uniforms = torch.rand(
                    (inference.num_steps, som_rows.numel(), K), generator=generator, device=dev
                )
            observer_ids = agent_ids[som_rows, observer[som_rows]]
            for i, agent in enumerate(agents):
                mine = observer_ids == i
                rows = som_rows[mine]
                if rows.numel() == 0:
                    continue
                slot = observer[rows]
                saved = LSTMState(other_h[rows, slot], other_c[rows, slot])
                z_old = z_est[rows, slot]
                if inference.exact:
                    # the posterior over the K goals: f_other once per candidate goal
                    log_lik, advanced = goal_log_likelihoods(
                        agent.net, obs[rows], goal[rows, slot], saved, actions[rows]
                    )
                    z_new = update_log_posterior(z_old, log_lik)
                else:
                    z_new = infer_other_goal(
                        agent.net,
                        obs[rows],
                        goal[rows, slot],
                        z_old,
                        saved,
                        actions[rows],
                        uniforms[:, mine],
                        inference.lr,
                        inference.temperature,
                        live=live[rows].float(),
                    )
                    advanced = advance_other_state(
                        agent.net, obs[rows], goal[rows, slot], z_new, saved
                    )
                keep = live[rows, None]  # a finished episode's estimate and state stay
                keep_state = keep[..., None] if inference.exact else keep
                z_est[rows, slot] = torch.where(keep, z_new, z_old)
                other_h[rows, slot] = torch.where(keep_state, advanced.h, saved.h)
                other_c[rows, slot] = torch.where(keep_state, advanced.c, saved.c)
                ro.estimate[t, rows] = z_est[rows, slot].argmax(-1)
        ro.acting[t] = acting
        ro.obs[t] = obs
        ro.actions[t] = actions
        ro.step_valid[t] = live
        ro.rewards[t] = game.step(actions).rewards
        if recorder is not None:
            recorder(step_record(t, game, acting, actions, live, logits, pred_logits, z_est, mover))

    ro.z_other_in = {s: z_other_in[s] for s in z_other_slots}
    ro.pred_correct = prediction_accuracy(ro, pred_next)
    ro.stats = game.episode_stats()
    ro.stats["ended_at"] = game.ended_at.clone()
    return ro


# ----------------------------------------------------------------------------- update


def agent_outputs(agent: Agent, seq: Sequences, detach_opponent: bool = True):
    """Re-runs the agent's networks over its own-turn sequences (with gradients)."""
    opponent = agent.opponent_net.unroll if agent.opponent_net is not None else None
    return model_outputs(agent.kind, agent.net.unroll, opponent, seq, detach_opponent)


def update_agent(
    agent: Agent,
    optimizer: torch.optim.Optimizer,
    seq: Sequences,
    config: RunConfig,
    generator: torch.Generator,
) -> dict[str, float]:
    """The optimisation steps for one batch of one ``agent``'s sequences ``[K, N]``: per
    epoch and minibatch (:func:`~somlab.losses.draw_minibatches`) the loss, one backward,
    gradient-norm clipping, one Adam step. Returns each loss term's mean over the steps."""
    tc = config.train
    adv, returns = advantages(seq, config)
    stats: dict[str, list[float]] = defaultdict(list)
    params = [p for p in agent.parameters() if p.requires_grad]
    for epoch in draw_minibatches(seq.actions.shape[1], config, generator, seq.actions.device):
        for cols in epoch:
            mb = Sequences(*[x[:, cols] if x is not None else None for x in seq])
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


# ----------------------------------------------------------------------------- backend


class ReferenceBackend(Backend, name="reference"):
    """:func:`play_batch`, then :func:`update_agent` for every learner in turn, each with
    its own ``torch.optim.Adam`` (``optimizer_states``: one ``state_dict`` per agent, None
    for a fresh one). The trainer's interface, :class:`somlab.backend.Backend`."""

    @property
    def play_batch(self) -> Callable[..., Rollout]:
        return play_batch

    def restore(self, optimizer_states: OptimizerStates) -> None:
        self.optimizers = [make_optimizer(agent, self.config) for agent in self.agents]
        for optimizer, state in zip(self.optimizers, optimizer_states, strict=True):
            if state is not None:
                optimizer.load_state_dict(state)

    def learn(self, ro: Rollout, num_goals: int, generator: torch.Generator) -> dict[str, float]:
        """One update of every learner (each agent not ``frozen``) on the episodes it played,
        in learner order; the loss terms averaged over the learners (one that played nothing
        adds nothing)."""
        stats: dict[str, float] = defaultdict(float)
        for i, (agent, optimizer) in enumerate(zip(self.agents, self.optimizers, strict=True)):
            seq = learner_sequences(ro, i, num_goals) if i not in self.frozen else None
            if seq is None:
                continue
            for k, v in update_agent(agent, optimizer, seq, self.config, generator).items():
                stats[k] += v / self.num_learners
        return dict(stats)

    def optimizer_state_dicts(self) -> list[dict[str, Any]]:
        return [optimizer.state_dict() for optimizer in self.optimizers]
