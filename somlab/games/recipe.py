"""Recipe game (SPEC §3, paper §4.2): adversarial, symmetric roles.

4×6 grid, item types {sun, star, moon, lightning}, 8 items (2 of each). Recipes:
{sun, sun, star}, {star, star, moon}, {moon, moon, lightning}, {lightning, lightning, sun}.
One agent gets a random recipe, the other a random recipe sharing an item type with it, so
the shared type is scarce (3 needed, 2 exist). Mirror-symmetric layout: agents in the
leftmost and rightmost columns at the same random row (side random); one item of each type
at random in columns 2–3 (1-based) and its mirror image of the same type in columns 4–5.
Actions: pass, up, down, left, right, pick. An agent holding all items of its recipe crafts
it. Reward at the end: +1 for crafting, −0.1 per picked item its recipe does not need. 50 steps.
``reward_timing="incremental"`` pays the same rewards on the picks that earn them.

``overlap=False`` is the pre-training variant: the two recipes share no item type.

Choices the paper leaves open (docs/DECISIONS.md): the adversarial partner recipe is one of
the two recipes that share exactly one type (``allow_same_recipe=True`` also admits the same
recipe); "not needed" counts every picked item beyond the recipe's requirement; crafting is
permanent and the episode still runs its 50 steps; agents may share a cell.
Observation: planes [sun, star, moon, lightning, self, other, empty] × 4 × 6 = 168, then per
agent (viewer first) a thermometer of held items (type × {≥1, ≥2}) = 8 + 8 → 184.
"""

from __future__ import annotations

import torch

from somlab.games.base import DOWN, LEFT, RIGHT, UP, TurnBasedGame

ITEM_NAMES = ("sun", "star", "moon", "lightning")
RECIPE_NEEDS = torch.tensor(
    [
        [2, 1, 0, 0],  # sun, sun, star
        [0, 2, 1, 0],  # star, star, moon
        [0, 0, 2, 1],  # moon, moon, lightning
        [1, 0, 0, 2],  # lightning, lightning, sun
    ]
)
RECIPE_DELTAS = torch.tensor([(0, 0), UP, DOWN, LEFT, RIGHT, (0, 0)])
PICK = 5
REWARD_TIMINGS = ("end", "incremental", "per_item")


def recipe_reward(
    picked: torch.Tensor, crafted: torch.Tensor, recipes: torch.Tensor, penalty: float = 0.1
) -> torch.Tensor:
    """End-of-episode Recipe reward ``[B, 2]``.

    picked: ``[B, 2, 4]`` items of each type picked by each slot; crafted: ``[B, 2]`` bool;
    recipes: ``[B, 2]`` recipe index of each slot. ``+1`` for crafting, ``-penalty`` per picked
    item beyond what the slot's recipe needs.
    """
    needs = RECIPE_NEEDS.to(recipes.device)[recipes]
    unneeded = (picked - needs).clamp(min=0).sum(dim=2).float()
    return crafted.float() - penalty * unneeded


class RecipeGame(TurnBasedGame):
    name = "recipe"
    height = 4
    width = 6
    num_goals = 4
    num_actions = 6
    max_steps = 50
    num_object_planes = 4
    num_agent_features = 8
    action_names = ("pass", "up", "down", "left", "right", "pick")
    symbols = "SRML"  # Sun, staR, Moon, Lightning, in render_text

    def __init__(
        self,
        *args,
        overlap: bool = True,
        allow_same_recipe: bool = False,
        unneeded_penalty: float = 0.1,
        reward_timing: str = "end",
        **kwargs,
    ) -> None:
        """The base's arguments (batch size, device, seed, generator, frame), then Recipe's.
        ``reward_timing`` (every timing's rewards sum to exactly the paper's per episode;
        docs/DECISIONS.md):

        - "end": the paper, the reward once at the end of the episode;
        - "incremental": each pick pays the picking agent the change it makes to its reward
          (−penalty for an unneeded item, +1 on the pick that crafts);
        - "per_item": the +1 accrues by item: each needed pick pays 1/3 of it (an unneeded
          one −penalty), and an agent that has not crafted by the end pays back what its
          needed picks earned.
        """
        if reward_timing not in REWARD_TIMINGS:
            raise ValueError(
                f"reward_timing must be one of {REWARD_TIMINGS}, got {reward_timing!r}"
            )
        super().__init__(*args, **kwargs)
        self.reward_timing = reward_timing
        self.overlap = overlap
        self.allow_same_recipe = allow_same_recipe
        self.unneeded_penalty = unneeded_penalty

    def _reset(self) -> None:
        B = self.batch_size
        first = self._randint(4, B)
        if self.overlap:
            # recipes r and r±1 (mod 4) share one type; the same recipe shares both.
            choices = torch.tensor(
                [-1, 1, 0] if self.allow_same_recipe else [-1, 1], device=self.device
            )
            shift = choices[self._randint(len(choices), B)]
        else:
            shift = torch.full((B,), 2, device=self.device)
        second = (first + shift) % 4
        swap = self._randint(2, B).bool()  # which slot draws first is random too
        self.goals = torch.where(
            swap[:, None], torch.stack([second, first], 1), torch.stack([first, second], 1)
        )
        # Mirror-symmetric layout. Agents: same random row, columns 0 and 5, side random.
        row = self._randint(self.height, B)
        left_slot = self._randint(2, B)
        cols = torch.stack([torch.zeros_like(row), torch.full_like(row, self.width - 1)], 1)
        cols = torch.where(left_slot[:, None] == 0, cols, cols.flip(1))
        self.pos = torch.stack([row[:, None].expand(-1, 2), cols], dim=2).contiguous()
        # One item of each type at random in columns 1-2 (0-based), mirrored into 4-3.
        left_cells = self._random_cells(
            torch.ones(self.height * 2, dtype=torch.bool, device=self.device), 4
        )  # [B, 4 types]
        r, c = left_cells // 2, 1 + left_cells % 2
        self.items = torch.full(
            (B, self.height, self.width), -1, dtype=torch.long, device=self.device
        )
        types = torch.arange(4, device=self.device).expand(B, -1)
        bidx = self._arange[:, None].expand(-1, 4)
        self.items[bidx, r, c] = types
        self.items[bidx, r, self.width - 1 - c] = types
        self.picked = torch.zeros(B, 2, 4, dtype=torch.long, device=self.device)
        self.crafted = torch.zeros(B, 2, dtype=torch.bool, device=self.device)

    def _move(self, actor, actions, live, rewards) -> None:
        pos = self.pos[self._arange, actor]
        new = pos + self._deltas(actions, RECIPE_DELTAS)
        new = torch.where((self._inside(new) & live)[:, None], new, pos)
        self.pos[self._arange, actor] = new
        item = self.items[self._arange, new[:, 0], new[:, 1]]
        got = (actions == PICK) & (item >= 0) & live
        before = self._accrued() if self.reward_timing != "end" else None
        self.picked[self._arange[got], actor[got], item[got]] += 1
        self.items[self._arange[got], new[got, 0], new[got, 1]] = -1
        needs = RECIPE_NEEDS.to(self.device)[self.goals]
        self.crafted |= (self.picked >= needs).all(dim=2)
        if before is not None:  # only the picking slot's reward can change
            rewards += self._accrued() - before

    def _reward(self) -> torch.Tensor:
        return recipe_reward(self.picked, self.crafted, self.goals, self.unneeded_penalty)

    def _accrued(self) -> torch.Tensor:
        """``[B, 2]`` reward paid so far under ``reward_timing`` (before the last step)."""
        if self.reward_timing == "incremental":
            return self._reward()
        needs = RECIPE_NEEDS.to(self.device)[self.goals]
        needed = torch.minimum(self.picked, needs).sum(2).float()  # 3 = crafted
        unneeded = (self.picked - needs).clamp(min=0).sum(2).float()
        if self.reward_timing == "per_item":
            return needed / 3 - self.unneeded_penalty * unneeded
        return torch.zeros_like(needed)

    def _finish(self, rewards, live) -> None:
        r = self._reward() - self._accrued()  # what the timing has not paid yet
        rewards += torch.where(live[:, None], r, torch.zeros_like(r))

    def _object_planes(self) -> torch.Tensor:
        return torch.stack([(self.items == k) for k in range(4)], dim=1).float()

    def _agent_features(self) -> torch.Tensor:
        levels = torch.stack([self.picked >= 1, self.picked >= 2], dim=3)  # [B, 2, 4, 2]
        return levels.flatten(2).float()

    def episode_stats(self) -> dict[str, torch.Tensor]:
        """``crafted`` ``[B, 2]`` (a slot's win); ``unneeded`` ``[B, 2]`` picked items not needed;
        ``reward`` ``[B, 2]``."""
        needs = RECIPE_NEEDS.to(self.device)[self.goals]
        return {
            "crafted": self.crafted.float(),
            "unneeded": (self.picked - needs).clamp(min=0).sum(2).float(),
            "reward": self._reward(),
        }

    def _object_grid(self, index: int) -> list[list[int]]:
        return self.items[index].tolist()

    def _status_line(self, index: int) -> str:
        g = self.goals[index].tolist()
        return (
            f"t={self.t} recipes: 0->{g[0]} 1->{g[1]} picked={self.picked[index].tolist()}"
            f" crafted={self.crafted[index].tolist()}"
        )
