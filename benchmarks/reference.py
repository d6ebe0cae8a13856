"""Per-episode reference: SOM on Coin the way one A3C worker runs it (SPEC §1, Algorithm 1).

Batch 1, a plain Python loop over the 20 steps of one episode, updating both agents at the
end of the episode. It uses the same game code (a Coin game of batch size 1), the same
:class:`PolicyNetwork` and agents, the same default config (inference: 10 iterations, SGD lr
0.1, temperature 1; loss: GAE advantages, policy gradient + 0.5 value − 0.01 entropy,
reward scale, advantage normalisation, gradient clipping, Adam) — but written the plain way:

- acting: ``net.step`` on ``(s_self, z_self, onehot(argmax z̃_other))``, keeping the
  autograd graph for the end-of-episode update (as pytorch A3C workers do);
- inference: each of the 10 iterations runs the *full* network forward from the saved
  ``f_other`` state, and ``torch.optim.SGD`` on ``z̃_other`` takes one step on the
  cross-entropy of the observed action (``backward(inputs=[z])``, so θ gets no gradient);
  then ``f_other`` advances one step with the one-hot of the new estimate;
- update: one A2C step per agent and episode (no PPO epochs: one A3C update per episode).

:func:`check_inference` verifies that this plain loop gives the estimate of the batched
fast path (:func:`somlab.models.inference.infer_other_goal`) from the same random numbers.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from benchmarks.throughput import timed_repeat
from somlab.config import RunConfig
from somlab.models.inference import gumbel_softmax, infer_other_goal
from somlab.models.network import LSTMState, PolicyNetwork
from somlab.train import (
    build_agents,
    build_game,
    entropy,
    gae,
    make_generator,
    make_optimizer,
    masked_mean,
    policy_loss,
    value_loss,
)


def plain_inference(
    net: PolicyNetwork,
    obs: torch.Tensor,
    z_self: torch.Tensor,
    z_est: torch.Tensor,
    saved: LSTMState,
    action: torch.Tensor,
    num_steps: int,
    lr: float,
    temperature: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """Algorithm 1, lines 13–18, batch 1: SGD on ``z̃_other`` through the full network."""
    z = z_est.detach().clone().requires_grad_(True)
    opt = torch.optim.SGD([z], lr=lr)
    for _ in range(num_steps):
        opt.zero_grad(set_to_none=True)
        g = gumbel_softmax(z, temperature, generator)
        out, _ = net.step(obs, g, z_self, saved)
        F.cross_entropy(out.logits, action).backward(inputs=[z])
        opt.step()
    return z.detach()


@dataclass
class EpisodeTiming:
    env_s: float
    act_s: float
    infer_s: float
    update_s: float
    steps: int

    @property
    def seconds(self) -> float:
        return self.env_s + self.act_s + self.infer_s + self.update_s


class ReferenceSOMCoin:
    """Two SOM agents on Coin, one episode at a time (one A3C worker)."""

    def __init__(self, config: RunConfig | None = None) -> None:
        self.config = config = config or RunConfig(game="coin", model="som")
        torch.manual_seed(config.seed)
        self.generator = make_generator(config)
        self.game = build_game(config, self.generator, batch_size=1)
        self.agents = build_agents(config, self.game, ["som", "som"])
        self.optimizers = [make_optimizer(a, config) for a in self.agents]

    def episode(self) -> EpisodeTiming:
        cfg, game, gen = self.config, self.game, self.generator
        inf = cfg.inference
        clock = time.perf_counter
        env_s = act_s = infer_s = 0.0
        t = clock()
        game.reset()
        K = game.num_goals
        goals = [int(game.goals[0, s]) for s in (0, 1)]
        z_self = [F.one_hot(torch.tensor([g]), K).float() for g in goals]
        nets = [a.net for a in self.agents]
        self_state = [n.initial_state(1) for n in nets]
        other_state = [n.initial_state(1) for n in nets]
        z_est = [torch.full((1, K), 1.0 / K) for _ in nets]
        logits: list[list[torch.Tensor]] = [[], []]
        logps: list[list[torch.Tensor]] = [[], []]
        values: list[list[torch.Tensor]] = [[], []]
        rewards: list[list[float]] = [[], []]
        pending = [0.0, 0.0]  # reward earned before a slot's first turn
        env_s += clock() - t
        for _ in range(game.max_steps):
            t0 = clock()
            actor = game.acting_agent()
            a, o = int(actor[0]), 1 - int(actor[0])
            obs = game.observe(actor)
            t1 = clock()
            # acting: f_self with the one-hot of the current estimate (graph kept)
            z_b = F.one_hot(z_est[a].argmax(-1), K).float()
            out, self_state[a] = nets[a].step(obs, z_self[a], z_b, self_state[a])
            with torch.no_grad():
                action = torch.multinomial(F.softmax(out.logits, -1), 1, generator=gen)[:, 0]
            logits[a].append(out.logits)
            logps[a].append(F.log_softmax(out.logits, -1)[0, action])
            values[a].append(out.value)
            rewards[a].append(pending[a])
            t2 = clock()
            # inference by the observer o on a's action, from a's view
            saved = other_state[o]
            z_est[o] = plain_inference(
                nets[o],
                obs,
                z_self[o],
                z_est[o],
                saved,
                action,
                inf.num_steps,
                inf.lr,
                inf.temperature,
                gen,
            )
            with torch.no_grad():
                onehot = F.one_hot(z_est[o].argmax(-1), K).float()
                other_state[o] = nets[o].cell(nets[o].input_gates(obs, onehot, z_self[o]), saved)
            t3 = clock()
            r = game.step(action).rewards[0]
            for s in (0, 1):
                if rewards[s]:
                    rewards[s][-1] += float(r[s])
                else:
                    pending[s] += float(r[s])
            t4 = clock()
            env_s += (t1 - t0) + (t4 - t3)
            act_s += t2 - t1
            infer_s += t3 - t2
        t5 = clock()
        for s in (0, 1):
            self._update(s, logits[s], logps[s], values[s], rewards[s])
        return EpisodeTiming(env_s, act_s, infer_s, clock() - t5, game.max_steps)

    def _update(self, slot, logits, logps, values, rewards) -> None:
        """One A2C step on the slot's own turns of the episode (the batched loss, A2C form)."""
        tc = self.config.train
        value = torch.stack(values)  # [K, 1]
        logp = torch.stack(logps)  # [K, 1]
        logit = torch.stack(logits)  # [K, 1, A]
        r = torch.tensor(rewards)[:, None] * tc.reward_scale
        valid = torch.ones_like(r, dtype=torch.bool)
        adv, returns = gae(r, value.detach(), valid, tc.gamma, tc.gae_lambda)
        if tc.normalize_advantages:
            mean = masked_mean(adv, valid)
            adv = (adv - mean) / (masked_mean((adv - mean) ** 2, valid).sqrt() + 1e-8)
        loss = (
            policy_loss(logp, logp.detach(), adv, valid, None)
            + tc.value_coef * value_loss(value, returns, valid)
            - tc.entropy_coef * entropy(logit, valid)
        )
        agent, opt = self.agents[slot], self.optimizers[slot]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if tc.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(agent.parameters(), tc.max_grad_norm)
        opt.step()


@dataclass
class ReferenceResult:
    repeats: list[list[EpisodeTiming]]
    busy: list[float]  # other processes' CPU share per repeat

    def steps_per_s(self) -> list[float]:
        return [sum(e.steps for e in r) / sum(e.seconds for e in r) for r in self.repeats]

    def median_steps_per_s(self) -> float:
        return statistics.median(self.steps_per_s())

    def shares(self) -> dict[str, float]:
        """Median share of the time per part (env, act, infer, update) over repeats."""
        out = {}
        for part in ("env_s", "act_s", "infer_s", "update_s"):
            out[part[:-2]] = statistics.median(
                sum(getattr(e, part) for e in r) / sum(e.seconds for e in r) for r in self.repeats
            )
        return out


def measure_reference(
    warmup: int, repeats: int, episodes: int, retries: int = 1
) -> ReferenceResult:
    ref = ReferenceSOMCoin()
    for _ in range(warmup):
        ref.episode()
    result = ReferenceResult([], [])
    for _ in range(repeats):
        timings, share, _ = timed_repeat(lambda: [ref.episode() for _ in range(episodes)], retries)
        result.repeats.append(timings)
        result.busy.append(share)
    return result


def check_inference(seed: int = 0) -> float:
    """Max |Δz̃| between :func:`plain_inference` and the fast path, same random numbers."""
    config = RunConfig(game="coin", model="som")
    torch.manual_seed(seed)
    gen = make_generator(config)
    game = build_game(config, gen, batch_size=1)
    net = build_agents(config, game, ["som"])[0].net
    game.reset()
    K = game.num_goals
    obs = game.observe(game.acting_agent())
    z_self = F.one_hot(game.goals[:, 1], K).float()
    z0 = torch.randn(1, K, generator=gen)
    saved = LSTMState(torch.randn(1, net.hidden, generator=gen), torch.randn(1, net.hidden))
    action = torch.tensor([2])
    inf = config.inference
    state = gen.get_state()
    plain = plain_inference(
        net, obs, z_self, z0, saved, action, inf.num_steps, inf.lr, inf.temperature, gen
    )
    gen.set_state(state)
    fast = infer_other_goal(
        net, obs, z_self, z0, saved, action, inf.num_steps, inf.lr, inf.temperature, gen
    )
    return float((plain - fast).abs().max())
