"""Can the paper's network represent a goal-conditioned Coin policy? A behaviour-cloning check.

Trains a TOG network (same architecture, frame and inputs as in training) by cross-entropy
on the actions of the scripted greedy-both player, then plays it greedily (argmax) and
prints its mean reward beside the scripted player's. Used in docs/DECISIONS.md to separate
"the network/observation cannot express it" from "reinforcement learning is slow to find it".

    .venv/bin/python experiments/coin_bc_check.py --updates 1500
"""

from __future__ import annotations

import argparse
import sys
import time

import torch
import torch.nn.functional as F

from somlab.games import make
from somlab.games.scripted import play_scripted, scripted_action
from somlab.models.agents import Agent
from somlab.models.network import LSTMState


def own_turn_batch(batch: int, frame: str, player: str, generator: torch.Generator):
    """Own-turn sequences ``[K, 2B, ...]`` (obs, z_self, z_other, action) of both slots."""
    game = make("coin", batch_size=batch, generator=generator, frame=frame)
    game.reset()
    obs, acts, acting = [], [], []
    for _ in range(game.max_steps):
        slot = game.acting_agent()
        obs.append(game.observe(slot))
        action = scripted_action(player, game, generator)
        acts.append(action)
        acting.append(slot)
        game.step(action)
    obs_t, acts_t, acting_t = torch.stack(obs), torch.stack(acts), torch.stack(acting)
    parts = []
    for s in (0, 1):
        mine = (acting_t == s).T  # [B, T]; every episode has 10 turns per slot
        o = obs_t.transpose(0, 1)[mine].view(batch, -1, obs_t.shape[-1]).transpose(0, 1)
        a = acts_t.T[mine].view(batch, -1).T
        z = F.one_hot(game.goals[:, s], 3).float().expand(o.shape[0], batch, 3)
        zo = F.one_hot(game.goals[:, 1 - s], 3).float().expand(o.shape[0], batch, 3)
        parts.append((o, z, zo, a))
    return [torch.cat(xs, dim=1) for xs in zip(*parts, strict=True)]


@torch.no_grad()
def greedy_reward(agent: Agent, frame: str, episodes: int, seed: int) -> float:
    game = make("coin", batch_size=episodes, seed=seed, frame=frame)
    game.reset()
    goals = F.one_hot(game.goals, 3).float()
    rows = torch.arange(episodes)
    h = torch.zeros(episodes, 2, agent.net.hidden)
    c = torch.zeros_like(h)
    total = torch.zeros(episodes)
    for _ in range(game.max_steps):
        s = game.acting_agent()
        out, st = agent.net.step(
            game.observe(s), goals[rows, s], goals[rows, 1 - s], LSTMState(h[rows, s], c[rows, s])
        )
        h[rows, s], c[rows, s] = st.h, st.c
        total += game.step(out.logits.argmax(-1)).rewards[:, 0]
    return total.mean().item()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--updates", type=int, default=1500)
    p.add_argument("--batch", type=int, default=128, help="episodes per update")
    p.add_argument("--frame", default="egocentric", choices=["egocentric", "absolute"])
    p.add_argument("--player", default="greedy-both")
    args = p.parse_args()
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)
    probe = make("coin", frame=args.frame)
    agent = Agent("tog", probe.obs_dim, 3, 5, 64)
    opt = torch.optim.Adam(agent.parameters(), lr=1e-3)
    t0 = time.perf_counter()
    for it in range(args.updates + 1):
        obs, z, zo, act = own_turn_batch(args.batch, args.frame, args.player, gen)
        out, _ = agent.net.unroll(obs, z, zo)
        loss = F.cross_entropy(out.logits.flatten(0, 1), act.flatten())
        opt.zero_grad()
        loss.backward()
        opt.step()
        if it % 250 == 0:
            acc = (out.logits.argmax(-1) == act).float().mean().item()
            print(
                f"update {it} loss {loss.item():.3f} action accuracy {acc:.3f} "
                f"({time.perf_counter() - t0:.0f}s)",
                flush=True,
            )
    scripted = (
        play_scripted(
            make("coin", batch_size=2000, seed=1, frame=args.frame),
            (args.player, args.player),
            torch.Generator().manual_seed(1),
        )["reward"]
        .mean()
        .item()
    )
    cloned = greedy_reward(agent, args.frame, 2000, seed=1)
    print(f"cloned policy reward {cloned:.2f}; scripted {args.player} {scripted:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
