"""Playing one batch of B episodes: acting, SOM's online inference, and what the update needs.

Turn structure: at game step ``t`` the acting slot ``a`` acts with ``f_self`` from its own
view; the observing slot ``o = 1 - a`` then (SOM) runs goal inference on ``a``'s action
from ``a``'s view, and advances its ``f_other`` state (exact inference: one state per
candidate goal, and the posterior over the goals; :mod:`somlab.models.inference`).
``f_self`` advances only on a slot's own turns, so each slot's own-turn sequence is what
its learner trains on.

Shapes: per-step buffers are ``[T, B, ...]`` (T = game.max_steps, the acting row of each
episode); :func:`slot_sequences` regroups them per slot into ``[K, B, ...]`` own-turn
sequences (K = ceil(T / 2)), turn ``k`` of slot ``s`` being step ``2k + (first_mover != s)``.

:func:`play_batch` is the pooled backend's rollout: the agents of one kind act and infer
together (:mod:`somlab.models.pool`), their weights stacked once per batch, each step's rows
grouped per agent and every layer one batched matrix product, so Door's pool of 5 costs one
pass per step, not five. :func:`somlab.reference.play_batch` is its per-agent twin (the
same signature and :class:`Rollout`).

A slot may be played by a scripted player instead of an agent (Recipe's ``--opponent
doubled-first``): its agent id is :data:`SCRIPTED_ID`, and ``play_batch(..., scripted=player)``
takes its moves from ``player`` (:mod:`somlab.games.scripted`). A SOM agent facing it infers
its goal as it infers an agent's, from its view and its actions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
import torch.nn.functional as F

from somlab.config import POLICY_ESTIMATES, RunConfig
from somlab.games.base import TurnBasedGame
from somlab.games.scripted import Player
from somlab.models import pool
from somlab.models.agents import Agent
from somlab.models.inference import update_log_posterior
from somlab.models.network import LSTMState
from somlab.models.pool import RowGroups, StackedAgent, group_by_kind, group_rows, stack_agents
from somlab.models.sparse import Observations, SparseObserver, SparseRows, stack_rows

SCRIPTED_ID = -1
"""The agent id (``agent_ids``, ``Rollout.agent_ids``) of a slot that a scripted player plays:
no agent acts, infers or learns there."""


@dataclass
class InferenceSettings:
    """SOM's inference (:class:`~somlab.config.InferenceConfig`): the method ("sgd", the
    paper's iterations, or "exact", the posterior over the goals), the SGD iterations'
    settings and whether each iteration runs as a compiled kernel (``train.compile``;
    :mod:`somlab.models.kernels`). ``policy_estimate`` (one of :data:`POLICY_ESTIMATES`) is
    what SOM's policy is fed as the other's goal: "inferred" (the paper's, the default)
    unless an evaluation ablates it (``somlab eval --estimate``); inference runs the same
    either way."""

    num_steps: int = 10
    lr: float = 0.1
    temperature: float = 1.0
    compiled: bool = False
    method: str = "sgd"
    policy_estimate: str = "inferred"

    def __post_init__(self) -> None:
        if self.policy_estimate not in POLICY_ESTIMATES:
            raise ValueError(
                f"policy_estimate must be one of {', '.join(POLICY_ESTIMATES)}, "
                f"got {self.policy_estimate!r}"
            )

    @property
    def exact(self) -> bool:
        return self.method == "exact"

    @classmethod
    def from_config(cls, config: RunConfig, episodes: int | None = None) -> InferenceSettings:
        """The settings of ``config`` for a job of ``episodes`` (default: the whole run)."""
        inf = config.inference
        return cls(
            config.num_inference_steps,
            inf.lr,
            inf.temperature,
            config.compiles(episodes),
            inf.method,
        )


def initial_estimate(
    batch: int, num_goals: int, inference: InferenceSettings, device: torch.device | str
) -> torch.Tensor:
    """Each slot's estimate before any move of the other ``[B, 2, K]``: the paper's ``1/K``
    in every entry (SGD's logits), or the log of the uniform prior (exact). Both are flat:
    softmax gives 1/K and argmax the first goal."""
    value = -math.log(num_goals) if inference.exact else 1.0 / num_goals
    return torch.full((batch, 2, num_goals), value, device=device)


def wrong_goals(game_name: str, goals: torch.Tensor, num_goals: int) -> torch.Tensor:
    """``[B, 2]``: for each slot, a goal the other could have been dealt and was not (the
    ``"wrong"`` input of :func:`som_goal_input`). Coin: the colour neither holds; Recipe: the
    other recipe that shares one type with the slot's own (``own + 1`` when the two hold the
    same recipe); Door: the other's goal + 1 (mod 5). ``goals`` ``[B, 2]``."""
    own, other = goals, goals.flip(1)
    if game_name == "coin":
        return 3 - own - other
    if game_name == "recipe":
        mirror = (2 * own - other) % num_goals
        return torch.where(mirror == other, (own + 1) % num_goals, mirror)
    return (other + 1) % num_goals


def som_goal_input(
    mode: str,
    estimate: torch.Tensor,
    true_goal: torch.Tensor,
    wrong_goal: torch.Tensor,
    before_evidence: bool,
) -> torch.Tensor:
    """What SOM's ``f_self`` is fed as the other's goal, ``[N, K]``, from its estimate
    ``[N, K]`` (SGD's logits or the log posterior) and the one-hots of the other's true and a
    wrong goal ``[N, K]``. ``mode`` (:data:`POLICY_ESTIMATES`):

    - "inferred": the one-hot of the estimate's argmax (Algorithm 1, the paper's). Before any
      move of the other the estimate is flat and its argmax is goal 0, so the first mover's
      first turn is fed goal 0 whatever the other's goal;
    - "true": the other's true goal (what TOG is fed); "wrong": a wrong one (:func:`wrong_goals`);
    - "uniform": ``1/K`` in every entry; "zero": all zeros;
    - "uniform-start": as "inferred", but ``1/K`` before any evidence (``before_evidence``:
      the step is the episode's first, where the first mover has seen no move).
    """
    K = estimate.shape[-1]
    if mode == "inferred" or (mode == "uniform-start" and not before_evidence):
        return F.one_hot(estimate.argmax(-1), K).float()
    if mode == "true":
        return true_goal
    if mode == "wrong":
        return wrong_goal
    if mode in ("uniform", "uniform-start"):
        return torch.full_like(true_goal, 1.0 / K)
    if mode == "zero":
        return torch.zeros_like(true_goal)
    raise ValueError(f"unknown policy estimate {mode!r}; choose one of {POLICY_ESTIMATES}")


class Sequences(NamedTuple):
    """One learner's own-turn data; all shapes ``[K, N, ...]`` (N sequences)."""

    obs: Observations  # [K, N, D], dense or its non-zeros (train.sparse_observations)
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
    obs: torch.Tensor | None  # [T, B, D] acting slot's view; None: in ``obs_rows`` only
    actions: torch.Tensor  # [T, B]
    logp: torch.Tensor  # [T, B]
    values: torch.Tensor  # [T, B]
    rewards: torch.Tensor  # [T, B, 2]
    step_valid: torch.Tensor  # [T, B]
    goals: torch.Tensor  # [B, 2]
    agent_ids: torch.Tensor  # [B, 2] learner index of each slot
    z_other_in: dict[int, torch.Tensor] = field(default_factory=dict)  # slot -> [T, B, G]
    obs_rows: SparseRows | None = None  # [T, B, D] ``obs`` as its non-zeros (sparse_obs)
    estimate: torch.Tensor | None = None  # [T, B] argmax estimate of the observer after step t
    pred_correct: torch.Tensor | None = None  # [T, B] float: predicted other's next action
    stats: dict[str, torch.Tensor] = field(default_factory=dict)

    def dense_obs(self) -> torch.Tensor:
        """``obs``, from ``obs_rows`` when the batch recorded only those (sparse_obs)."""
        return self.obs if self.obs is not None else self.obs_rows.to_dense()


def _sample(logits: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    probs = F.softmax(logits, dim=-1)
    return torch.multinomial(probs, 1, generator=generator).squeeze(1)


def scripted_rows(agent_ids: torch.Tensor, scripted: Player | None) -> torch.Tensor | None:
    """``[B, 2]`` bool: the slots a scripted player plays (agent id :data:`SCRIPTED_ID`), or
    None where there are none. ValueError when there are and no ``scripted`` player is given."""
    by_script = agent_ids == SCRIPTED_ID
    if not bool(by_script.any()):
        return None
    if scripted is None:
        raise ValueError(
            f"agent_ids holds scripted slots ({SCRIPTED_ID}) but no scripted player was given"
        )
    return by_script


def scripted_move(
    game: TurnBasedGame,
    by_script: torch.Tensor,
    scripted: Player,
    actions: torch.Tensor,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The actions ``[B]`` with the scripted player's move where it is the mover (its
    ``[B, 2]`` slots ``by_script``), and those rows ``[B]``. The player draws its tie-breaks
    from ``generator`` after the agents' actions are drawn (both backends alike)."""
    mover = by_script[game._arange, game.acting_agent()]
    return torch.where(mover, scripted(game, generator), actions), mover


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


def prediction_accuracy(ro: Rollout, pred_next: torch.Tensor) -> torch.Tensor:
    """``[T, B]``: 1 where the prediction made at step t (IPP, SPP; ``pred_next`` ``[T, B]``,
    -1 where none) is the other's action at step t+1, 0 where it is not, NaN where either
    is missing (no prediction, or the episode over)."""
    valid_next = torch.zeros_like(ro.step_valid)
    valid_next[:-1] = ro.step_valid[1:]
    target = torch.full_like(pred_next, -1)
    target[:-1] = ro.actions[1:]
    target = torch.where(valid_next, target, torch.full_like(target, -1))
    nan = torch.full_like(ro.logp, float("nan"))
    correct = torch.where(target >= 0, (pred_next == target).float(), nan)
    return torch.where(pred_next >= 0, correct, nan)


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
) -> Rollout:
    """Plays B episodes of ``game`` (reset here) with ``agents``; ``agent_ids`` ``[B, 2]``
    maps each episode's slots to agents (Coin/Recipe: slot s -> agent s; Door: the pool),
    or to the ``scripted`` player where it is :data:`SCRIPTED_ID` (:func:`scripted_move`;
    its rows' ``logp`` and ``values`` are 0).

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
                pred_next[t, rows] = rg.scatter(opp_out.logits).argmax(-1)
            if z_b is not None:
                z_b_g = rg.gather(z_b)
            state = LSTMState(rg.gather(self_h[rows, slot]), rg.gather(self_c[rows, slot]))
            out, new = pool.step(stack.net, obs_g, z_self, z_b_g, state)
            self_h[rows, slot], self_c[rows, slot] = rg.scatter(new.h), rg.scatter(new.c)
            logits[rows] = rg.scatter(out.logits)
            values[rows] = rg.scatter(out.value)
            if out.pred_logits is not None:
                pred_next[t, rows] = rg.scatter(out.pred_logits).argmax(-1)
            if z_other_in is not None and stack.kind in ("som", "tog"):
                z_other_in[slot, t, rows] = z_b
        actions = logits.argmax(-1) if greedy else _sample(logits, generator)
        ro.logp[t] = F.log_softmax(logits, -1).gather(1, actions[:, None]).squeeze(1)
        ro.values[t] = values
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
    groups, exact = _Groups(agents, dev, basis, scripted), InferenceSettings(method="exact")
    with torch.no_grad():
        for t in range(T):
            observer = 1 - ro.acting[t]
            obs = ro.obs_rows[t] if ro.obs_rows is not None else ro.obs[t]
            args = (obs, goal_onehot, ro.actions[t], ro.step_valid[t], exact, None)
            infer_other_goals(
                groups, ro.agent_ids[ar, observer], observer, *args, log_post, h, c, estimate[t]
            )
    return estimate


def slot_sequences(ro: Rollout, slot: int, num_goals: int, sparse: bool = False) -> Sequences:
    """Slot ``slot``'s own turns as ``[K, B, ...]`` sequences (see module docstring); with
    ``sparse`` (and ``ro.obs_rows`` recorded) ``obs`` is :class:`SparseRows`."""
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
        obs=pick(ro.obs_rows if sparse and ro.obs_rows is not None else ro.dense_obs()),
        z_self=z_self,
        z_other=pick(z_other) if z_other is not None else None,
        actions=pick(ro.actions),
        logp=pick(ro.logp),
        values=pick(ro.values),
        rewards=rewards,
        valid=valid,
        pred_target=pred_target,
    )


def _index(seq: Sequences, cols: torch.Tensor) -> Sequences:
    return Sequences(*[x[:, cols] if x is not None else None for x in seq])


def learner_sequences(ro: Rollout, learner: int, num_goals: int) -> Sequences | None:
    """The own-turn sequences of the episodes ``learner`` (an index into ``ro.agent_ids``)
    played, over both slots: slot 0's episodes first, then slot 1's; None if it played
    none."""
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
