"""Coin game (SPEC §3, paper §4.1): cooperative, symmetric roles.

8×8 grid, 12 coins (4 of each of 3 colours) at random cells, the two agents at random
coin-free cells. Each agent's goal is one colour; the goals differ; the third colour is
"neither". Actions: up, down, left, right, pass; stepping on a coin collects it. 20 steps.
At the end both agents receive ``R = n_self^2 + n_other^2 - n_neither^2`` where each ``n``
counts the coins of that colour collected by both agents together.

Choices the paper leaves open (docs/DECISIONS.md): the agents may share a cell; a move off
the grid leaves the agent in place; the two agents start on distinct cells.
Observation: planes [colour 0, colour 1, colour 2, self, other, empty] × 8 × 8 = 384.
"""

from __future__ import annotations

import torch

from somlab.games.base import DOWN, LEFT, RIGHT, UP, TurnBasedGame

COIN_DELTAS = torch.tensor([UP, DOWN, LEFT, RIGHT, (0, 0)])


def coin_reward(collected: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """The Coin reward of the paper, the same for both agents.

    collected: ``[B, 2, 3]`` coins of each colour collected by each slot.
    goals: ``[B, 2]`` colour index of each slot's goal (distinct).
    Returns ``[B]``: ``(n_g0)^2 + (n_g1)^2 - (n_neither)^2`` with ``n_c`` summed over both slots.
    """
    total = collected.sum(dim=1).float()  # [B, 3]
    neither = 3 - goals[:, 0] - goals[:, 1]
    n_a = total.gather(1, goals[:, :1]).squeeze(1)
    n_b = total.gather(1, goals[:, 1:]).squeeze(1)
    n_n = total.gather(1, neither[:, None]).squeeze(1)
    return n_a**2 + n_b**2 - n_n**2


class CoinGame(TurnBasedGame):
    name = "coin"
    height = 8
    width = 8
    num_goals = 3
    num_actions = 5
    max_steps = 20
    num_object_planes = 3
    action_names = ("up", "down", "left", "right", "pass")
    num_coins_per_colour = 4
    symbols = "abc"  # the coin colours, in render_text

    def __init__(self, *args, reward_timing: str = "end", **kwargs) -> None:
        """``reward_timing``: "end" (the paper: R once, at the end of the episode) or
        "incremental" (each collection pays both agents the change it makes to R, so an
        episode's rewards sum to exactly the paper's R; see docs/DECISIONS.md)."""
        if reward_timing not in ("end", "incremental"):
            raise ValueError(f"reward_timing must be 'end' or 'incremental', got {reward_timing!r}")
        super().__init__(*args, **kwargs)
        self.reward_timing = reward_timing

    def _reset(self) -> None:
        B, cells = self.batch_size, self.height * self.width
        n_coins = 3 * self.num_coins_per_colour
        chosen = self._random_cells(
            torch.ones(cells, dtype=torch.bool, device=self.device), n_coins + 2
        )
        colours = torch.arange(3, device=self.device).repeat_interleave(self.num_coins_per_colour)
        self.coins = torch.full((B, cells), -1, dtype=torch.long, device=self.device)
        self.coins.scatter_(1, chosen[:, :n_coins], colours.expand(B, -1))
        agent_cells = chosen[:, n_coins:]
        self.pos = torch.stack([agent_cells // self.width, agent_cells % self.width], dim=2)
        goal_perm = self._rand(B, 3).argsort(dim=1)
        self.goals = goal_perm[:, :2].contiguous()
        self.collected = torch.zeros(B, 2, 3, dtype=torch.long, device=self.device)

    def _move(self, actor, actions, live, rewards) -> None:
        pos = self.pos[self._arange, actor]
        new = pos + self._deltas(actions, COIN_DELTAS)
        new = torch.where((self._inside(new) & live)[:, None], new, pos)
        self.pos[self._arange, actor] = new
        cell = new[:, 0] * self.width + new[:, 1]
        colour = self.coins[self._arange, cell]
        got = (colour >= 0) & live
        before = coin_reward(self.collected, self.goals) if self.reward_timing != "end" else None
        self.collected[self._arange[got], actor[got], colour[got]] += 1
        self.coins[self._arange[got], cell[got]] = -1
        if before is not None:
            rewards += (coin_reward(self.collected, self.goals) - before)[:, None]

    def _finish(self, rewards, live) -> None:
        if self.reward_timing != "end":
            return
        r = coin_reward(self.collected, self.goals)
        rewards += torch.where(live, r, torch.zeros_like(r))[:, None]

    def _object_planes(self) -> torch.Tensor:
        planes = torch.stack([(self.coins == c) for c in range(3)], dim=1).float()
        return planes.view(self.batch_size, 3, self.height, self.width)

    def episode_stats(self) -> dict[str, torch.Tensor]:
        """``self``/``other``/``neither`` ``[B, 2]``: coins each slot collected of its own
        colour, of the other's colour and of the third colour; ``reward`` ``[B]``."""
        goals = self.goals
        neither = 3 - goals[:, 0] - goals[:, 1]
        own = goals
        other = goals.flip(1)
        c = self.collected
        return {
            "self": c.gather(2, own[:, :, None]).squeeze(2).float(),
            "other": c.gather(2, other[:, :, None]).squeeze(2).float(),
            "neither": c.gather(2, neither[:, None, None].expand(-1, 2, 1)).squeeze(2).float(),
            "reward": coin_reward(c, goals),
        }

    def _object_grid(self, index: int) -> list[list[int]]:
        return self.coins[index].view(self.height, self.width).tolist()

    def _status_line(self, index: int) -> str:
        g = self.goals[index].tolist()
        return (
            f"t={self.t} goals: 0->{self.symbols[g[0]]} 1->{self.symbols[g[1]]} "
            f"collected={self.collected[index].tolist()}"
        )
