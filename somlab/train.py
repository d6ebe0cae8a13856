"""Batched synchronous actor-critic training of the five models (SPEC §1).

:class:`Trainer` orchestrates phases, logging and checkpoints, and plays and learns through
a :class:`Backend` chosen once from ``train.backend``: the reference backend
(:mod:`somlab.reference`, Algorithm 1 per agent with one ``torch.optim.Adam`` each) or the
pooled one here (:class:`PooledBackend`, the default): :func:`somlab.rollout.play_batch`
fills the buffers, :func:`update_pool` takes the optimisation steps of one batch for all
learners of one kind at once (Door's pool of 5, Coin's pair) on their stacked parameters,
with :class:`StackedAdam`. The two give the same numbers (tests/test_backends.py). The loss
terms are the paper's (:mod:`somlab.losses`); ``train.algorithm`` chooses one gradient step
per batch ("a2c") or the clipped PPO objective over several epochs ("ppo"); both are applied
to every model alike.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple, Protocol

import torch
from torch.nn.utils.rnn import pad_sequence
from torch.optim.adam import adam

from somlab.config import RunConfig
from somlab.games import make
from somlab.games.base import TurnBasedGame
from somlab.losses import actor_critic_loss, advantages, draw_minibatches, model_outputs
from somlab.metrics import batch_metrics
from somlab.models.agents import Agent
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
from somlab.reference import ReferenceBackend, make_optimizer
from somlab.rollout import InferenceSettings, Rollout, Sequences, play_batch, slot_sequences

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
    those of :func:`~somlab.rollout.learner_sequences` for it, in the same order."""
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
    learners (as one :func:`~somlab.reference.update_agent` per learner gives them).

    Each group of same-kind learners (Door: the whole pool) is updated at once by
    :func:`update_pool`. Minibatches are drawn learner by learner, in learner order, exactly
    as :func:`~somlab.reference.update_agent` draws them; learners without episodes draw
    nothing and do not step.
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


# ----------------------------------------------------------------------------- backends


class Backend(Protocol):
    """What the trainer asks of a backend (``train.backend``). A backend is built for the
    trainer's ``agents`` and their optimiser states (one ``torch.optim.Adam`` state dict per
    agent, None: fresh, the checkpoint format of every backend) as
    ``backend(agents, config, optimizer_states)``, and rebuilt when the agents change."""

    agents: list[Agent]

    def play(
        self,
        game: TurnBasedGame,
        agent_ids: torch.Tensor,
        generator: torch.Generator,
        inference: InferenceSettings,
    ) -> Rollout:
        """One batch of ``game`` (reset here); ``agent_ids`` ``[B, 2]`` each slot's agent."""
        ...

    def learn(self, ro: Rollout, num_goals: int, generator: torch.Generator) -> dict[str, float]:
        """One update of every learner on the episodes it played; mean loss terms."""
        ...

    def optimizer_state_dicts(self) -> list[dict[str, Any]]:
        """Each agent's optimiser state as a ``torch.optim.Adam`` state dict."""
        ...


class PooledBackend:
    """``train.backend = "pooled"``: the agents of one kind act, infer and learn together on
    stacked weights (:func:`somlab.rollout.play_batch`, :func:`update_learners`)."""

    def __init__(
        self,
        agents: list[Agent],
        config: RunConfig,
        optimizer_states: list[dict[str, Any] | None] | None = None,
    ) -> None:
        self.agents, self.config = agents, config
        self.learners = build_learners(agents, config, optimizer_states)

    def play(
        self,
        game: TurnBasedGame,
        agent_ids: torch.Tensor,
        generator: torch.Generator,
        inference: InferenceSettings,
    ) -> Rollout:
        sparse = self.config.train.sparse_observations
        return play_batch(game, self.agents, agent_ids, generator, inference, sparse_obs=sparse)

    def learn(self, ro: Rollout, num_goals: int, generator: torch.Generator) -> dict[str, float]:
        return update_learners(self.agents, self.learners, ro, num_goals, self.config, generator)

    def optimizer_state_dicts(self) -> list[dict[str, Any]]:
        return optimizer_state_dicts(self.agents, self.learners)


BACKENDS: dict[str, Callable[..., Backend]] = {
    "pooled": PooledBackend,
    "reference": ReferenceBackend,
}


def make_backend(
    agents: list[Agent],
    config: RunConfig,
    optimizer_states: list[dict[str, Any] | None] | None = None,
) -> Backend:
    """The backend ``train.backend`` names, for ``agents``."""
    return BACKENDS[config.train.backend](agents, config, optimizer_states)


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
    backend: Backend,
    generator: torch.Generator,
    inference: InferenceSettings,
) -> tuple[Rollout, dict[str, float]]:
    """One batch as the trainer plays it (before any update): each episode's agents drawn,
    the agents in eval mode, the batch played by ``backend``, its metrics."""
    ids = draw_agent_ids(config, game.batch_size, generator, game.device)
    for a in backend.agents:
        a.eval()
    ro = backend.play(game, ids, generator, inference)
    return ro, batch_metrics(config.game, ro, [a.kind for a in backend.agents])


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
        self.backend = make_backend(self.agents, config)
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
        self.backend = make_backend(self.agents, self.config, optimizer_states)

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
                self.config, game, self.backend, self.generator, self.inference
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

    def optimizer_state_dicts(self) -> list[dict[str, Any]]:
        """Each agent's Adam state as a ``torch.optim.Adam`` state dict (checkpoint format)."""
        return self.backend.optimizer_state_dicts()

    def _learn(self, ro: Rollout, num_goals: int) -> dict[str, float]:
        """One update of every learner on the episodes it played; mean loss stats."""
        for a in self.agents:
            a.train()
        return self.backend.learn(ro, num_goals, self.generator)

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
        self.backend = make_backend(self.agents, self.config, list(state["optimizers"]))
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
