"""Batched synchronous actor-critic training of the five models (SPEC §1).

``act`` (:func:`somlab.rollout.play_batch`) fills the buffers, :func:`update_agent` takes
the optimisation steps of one batch and returns a stats dict, :class:`Trainer` orchestrates
phases, logging and checkpoints. The loss terms are the paper's (policy gradient, value
0.5, entropy 0.01, plus IPP/SPP's action-prediction cross-entropy); ``train.algorithm``
chooses one gradient step per batch ("a2c") or the clipped PPO objective over several
epochs ("ppo"); both are applied to every model alike.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

from somlab.config import RunConfig
from somlab.games import make
from somlab.games.base import TurnBasedGame
from somlab.metrics import batch_metrics
from somlab.models.agents import Agent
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


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.float()
    return (x * m).sum() / m.sum().clamp_min(1.0)


def policy_loss(
    logp: torch.Tensor,
    logp_old: torch.Tensor,
    adv: torch.Tensor,
    valid: torch.Tensor,
    clip: float | None,
) -> torch.Tensor:
    """``-A log π`` (A2C) or the clipped surrogate (PPO, Schulman et al. 2017)."""
    if clip is None:
        return -masked_mean(adv * logp, valid)
    ratio = torch.exp(logp - logp_old)
    surrogate = torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv)
    return -masked_mean(surrogate, valid)


def value_loss(values: torch.Tensor, returns: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    return masked_mean((values - returns) ** 2, valid)


def entropy(logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    logp = F.log_softmax(logits, -1)
    return masked_mean(-(logp.exp() * logp).sum(-1), valid)


def action_prediction_loss(
    logits: torch.Tensor, target: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-entropy of the predicted other's next action; targets ``-1`` are ignored."""
    mask = target >= 0
    ce = F.cross_entropy(logits.flatten(0, 1), target.clamp_min(0).flatten(), reduction="none")
    acc = (logits.argmax(-1) == target).float()
    return masked_mean(ce.view_as(target.float()), mask), masked_mean(acc, mask)


# ----------------------------------------------------------------------------- update


def agent_outputs(agent: Agent, seq: Sequences, detach_opponent: bool = True):
    """Re-runs the agent's networks over its own-turn sequences (with gradients)."""
    aux_logits = None
    if agent.kind == "spp":
        opp_out, h_opp = agent.opponent_net.unroll(seq.obs, seq.z_self, None)
        aux_logits = opp_out.logits
        z_b = h_opp.detach() if detach_opponent else h_opp
    elif agent.kind in ("som", "tog"):
        z_b = seq.z_other
    else:
        z_b = None
    out, _ = agent.net.unroll(seq.obs, seq.z_self, z_b)
    if agent.kind == "ipp":
        aux_logits = out.pred_logits
    return out, aux_logits


def _index(seq: Sequences, cols: torch.Tensor) -> Sequences:
    return Sequences(*[x[:, cols] if x is not None else None for x in seq])


def update_agent(
    agent: Agent,
    optimizer: torch.optim.Optimizer,
    seq: Sequences,
    config: RunConfig,
    generator: torch.Generator,
) -> dict[str, float]:
    """The optimisation steps for one batch of ``agent``'s sequences; returns loss stats."""
    tc = config.train
    rewards = seq.rewards * tc.reward_scale
    adv, returns = gae(rewards, seq.values, seq.valid, tc.gamma, tc.gae_lambda)
    if tc.normalize_advantages:
        m = seq.valid
        mean = masked_mean(adv, m)
        std = masked_mean((adv - mean) ** 2, m).sqrt()
        adv = torch.where(m, (adv - mean) / (std + 1e-8), torch.zeros_like(adv))
    N = seq.actions.shape[1]
    ppo = tc.algorithm == "ppo"
    epochs = tc.ppo_epochs if ppo else 1
    n_mb = min(tc.ppo_minibatches, N) if ppo else 1
    stats: dict[str, list[float]] = defaultdict(list)
    params = [p for p in agent.parameters() if p.requires_grad]
    for _ in range(epochs):
        perm = torch.randperm(N, generator=generator, device=seq.actions.device)
        for cols in perm.chunk(n_mb):
            mb = _index(seq, cols)
            out, aux_logits = agent_outputs(agent, mb, config.net.spp_detach_opponent)
            logp = F.log_softmax(out.logits, -1).gather(-1, mb.actions[..., None]).squeeze(-1)
            pl = policy_loss(logp, mb.logp, adv[:, cols], mb.valid, tc.ppo_clip if ppo else None)
            vl = value_loss(out.value, returns[:, cols], mb.valid)
            ent = entropy(out.logits, mb.valid)
            loss = pl + tc.value_coef * vl - tc.entropy_coef * ent
            if aux_logits is not None:
                al, acc = action_prediction_loss(aux_logits, mb.pred_target)
                loss = loss + config.net.action_pred_coef * al
                stats["losses/action_pred"].append(al.item())
            if not math.isfinite(loss.item()):  # stop before a bad step reaches θ
                raise FloatingPointError(f"non-finite loss {loss.item()} for {agent.kind}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if tc.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(params, tc.max_grad_norm)
            optimizer.step()
            stats["losses/policy"].append(pl.item())
            stats["losses/value"].append(vl.item())
            stats["losses/entropy"].append(ent.item())
    return {k: sum(v) / len(v) for k, v in stats.items()}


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
        }
    if config.game == "coin":
        options["reward_timing"] = config.game_options.coin_reward_timing
    return make(
        config.game,
        batch_size=batch_size or config.train.batch_size,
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


def make_generator(config: RunConfig) -> torch.Generator:
    g = torch.Generator(device=config.train.device)
    g.manual_seed(config.seed)
    return g


# ----------------------------------------------------------------------------- trainer

Logger = Callable[[dict[str, float], int], None]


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
        self.inference = InferenceSettings(
            config.inference.num_steps, config.inference.lr, config.inference.temperature
        )
        game = build_game(config, self.generator)
        self.obs_dim = game.obs_dim
        pre = [("nom" if k == "som" else k) for k in self.kinds]
        start = (
            pre
            if (config.game == "recipe" and config.train.recipe_pretrain_episodes)
            else self.kinds
        )
        self.agents = build_agents(config, game, start)
        self.optimizers = [make_optimizer(a, config) for a in self.agents]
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
        return sum(p[1] for p in self.phases())

    def _enter_adversarial(self) -> None:
        """After pre-training: SOM agents start from their pre-trained NOM networks."""
        game = build_game(self.config, self.generator, batch_size=1)
        for i, kind in enumerate(self.kinds):
            if kind != self.agents[i].kind:
                som = build_agents(self.config, game, [kind])[0]
                som.load_from_nom(self.agents[i])
                self.agents[i] = som
                self.optimizers[i] = make_optimizer(som, self.config)

    def run(self) -> dict[str, float]:
        """Runs every phase; returns the last logged metrics."""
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
            ids = draw_agent_ids(self.config, game.batch_size, self.generator, self.device)
            for a in self.agents:
                a.eval()
            ro = play_batch(game, self.agents, ids, self.generator, self.inference)
            metrics = batch_metrics(self.config.game, ro, [a.kind for a in self.agents])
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
        if self.stopped_early:
            if window:
                flush()
            else:  # the last interval was already logged at this episode count
                self.log({namespace + "perf/stopped_early": 1.0}, step_offset + done)
                self.last_metrics[namespace + "perf/stopped_early"] = 1.0
            if self.save is not None and learn:
                self.save(self.state_dict())

    def _learn(self, ro: Rollout, num_goals: int) -> dict[str, float]:
        """One update of every learner on the episodes it played; mean loss stats."""
        stats: dict[str, float] = defaultdict(float)
        for a in self.agents:
            a.train()
        for i, (agent, opt) in enumerate(zip(self.agents, self.optimizers, strict=True)):
            seq = learner_sequences(ro, i, num_goals)
            if seq is None:
                continue
            for k, v in update_agent(agent, opt, seq, self.config, self.generator).items():
                stats[k] += v / len(self.agents)
        return dict(stats)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the agents and continue: weights, optimisers, RNGs."""
        return {
            "config": self.config.to_json(),
            "agent_kinds": [a.kind for a in self.agents],
            "agents": [a.state_dict() for a in self.agents],
            "optimizers": [o.state_dict() for o in self.optimizers],
            "episodes_done": dict(self.episodes_done),
            "generator_state": self.generator.get_state(),
            "torch_rng_state": torch.get_rng_state(),
            "window": {k: list(v) for k, v in self.window.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continues from a checkpoint: agents (of the kinds saved, e.g. a Recipe SOM still
        pre-training as NOM), optimisers, every RNG, episode counts, the open interval."""
        self.agents = load_agents(state, self.config)
        self.optimizers = [make_optimizer(a, self.config) for a in self.agents]
        for opt, sd in zip(self.optimizers, state["optimizers"], strict=True):
            opt.load_state_dict(sd)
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
    game = build_game(config, generator, batch_size=min(config.train.batch_size, config.episodes))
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
