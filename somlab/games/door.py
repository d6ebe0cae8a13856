"""Door game (SPEC §3, paper §4.3): cooperative, asymmetric roles.

5×9 grid. Goal k (k = 0..4) sits in the leftmost column at row k, behind door k in the
second column; switch k is in the rightmost column at row k. Door k is open only while an
agent stands on switch k. A move off the grid, into a block or into a closed door is invalid
(the agent stays). Each row's door and goal form an alcove entered only from its right: a
vertical move into or out of the two leftmost columns is invalid, so a goal can only be
reached through its own door. Agents start on distinct random free cells (not goals, doors
or switches). Actions: up, down, left, right, pass. Both agents get +3 when either steps on
its own goal; each is charged −0.1 for each turn it takes (a pass included). The episode
ends when an agent reaches its own goal, or after 22 steps. Goals are drawn independently
(the two may coincide).

Observation: planes [goal 0-4, door 0-4, switch 0-4, block, door open, self, other, empty]
× 5 × 9 = 900. The default layout has no block cells (the plane is kept for layouts that do).
"""

from __future__ import annotations

import torch

from somlab.games.base import DOWN, LEFT, RIGHT, UP, TurnBasedGame

DOOR_DELTAS = torch.tensor([UP, DOWN, LEFT, RIGHT, (0, 0)])
GOAL_COL, DOOR_COL = 0, 1


class DoorGame(TurnBasedGame):
    name = "door"
    height = 5
    width = 9
    num_goals = 5
    num_actions = 5
    max_steps = 22
    num_object_planes = 17
    action_names = ("up", "down", "left", "right", "pass")
    numbered_rows = True  # the goals are rows

    def __init__(
        self, *args, goal_reward: float = 3.0, step_penalty: float = 0.1, **kwargs
    ) -> None:
        """The base's arguments (batch size, device, seed, generator, frame), then Door's
        rewards."""
        super().__init__(*args, **kwargs)
        self.goal_reward = goal_reward
        self.step_penalty = step_penalty
        H, W = self.height, self.width
        self.switch_col = W - 1
        self.blocks = torch.zeros(H, W, dtype=torch.bool, device=self.device)
        static = torch.zeros(15, H, W, device=self.device)
        for k in range(5):
            static[k, k, GOAL_COL] = 1
            static[5 + k, k, DOOR_COL] = 1
            static[10 + k, k, self.switch_col] = 1
        self._static = static
        free = torch.ones(H, W, dtype=torch.bool, device=self.device)
        free[:, [GOAL_COL, DOOR_COL, self.switch_col]] = False
        self._start_cells = (free & ~self.blocks).flatten()

    def _reset(self) -> None:
        cells = self._random_cells(self._start_cells, 2)
        self.pos = torch.stack([cells // self.width, cells % self.width], dim=2)
        self.goals = self._randint(5, self.batch_size, 2)
        self.reached = torch.zeros(self.batch_size, dtype=torch.bool, device=self.device)

    def open_doors(self) -> torch.Tensor:
        """``[B, 5]`` bool: door k is open while some agent stands on switch k."""
        on_switch = self.pos[:, :, 1] == self.switch_col  # [B, 2]
        rows = torch.arange(5, device=self.device)
        return ((self.pos[:, :, 0, None] == rows) & on_switch[:, :, None]).any(dim=1)

    def _move(self, actor, actions, live, rewards) -> None:
        pos = self.pos[self._arange, actor]
        delta = self._deltas(actions, DOOR_DELTAS)
        new = pos + delta
        ok = self._inside(new) & live
        new_c = new.clamp(min=0)
        new_c = torch.stack(
            [new_c[:, 0].clamp(max=self.height - 1), new_c[:, 1].clamp(max=self.width - 1)], 1
        )
        ok &= ~self.blocks[new_c[:, 0], new_c[:, 1]]
        is_door = new_c[:, 1] == DOOR_COL
        door_open = self.open_doors()[self._arange, new_c[:, 0]]
        ok &= ~(is_door & ~door_open)
        vertical = delta[:, 0] != 0
        in_alcove = (pos[:, 1] <= DOOR_COL) | (new_c[:, 1] <= DOOR_COL)
        ok &= ~(vertical & in_alcove)
        new = torch.where(ok[:, None], new_c, pos)
        self.pos[self._arange, actor] = new
        # −0.1 for each turn taken (a pass included), to the acting agent only.
        rewards[self._arange, actor] -= self.step_penalty * live.float()
        own_goal = self.goals[self._arange, actor]
        reached = live & (new[:, 1] == GOAL_COL) & (new[:, 0] == own_goal)
        rewards += (self.goal_reward * reached.float())[:, None]
        self.reached |= reached
        self._end(reached)

    def _object_planes(self) -> torch.Tensor:
        B = self.batch_size
        open_plane = torch.zeros(B, self.height, self.width, device=self.device)
        open_plane[:, :, DOOR_COL] = self.open_doors().float()
        return torch.cat(
            [
                self._static.expand(B, -1, -1, -1),
                self.blocks.float().expand(B, 1, -1, -1),
                open_plane[:, None],
            ],
            dim=1,
        )

    def episode_stats(self) -> dict[str, torch.Tensor]:
        """``success`` ``[B]`` (ended on a goal) and ``length`` ``[B]`` steps played."""
        return {"success": self.reached.float(), "length": self.ended_at.float()}

    def _cell_symbols(self, index: int) -> list[list[str]]:
        opened = self.open_doors()[index].tolist()

        def symbol(r: int, col: int) -> str:
            if col == GOAL_COL:
                return "G"
            if col == DOOR_COL:
                return "_" if opened[r] else "|"
            if col == self.switch_col:
                return "s"
            return "#" if self.blocks[r, col] else "."

        return [[symbol(r, col) for col in range(self.width)] for r in range(self.height)]

    def _status_line(self, index: int) -> str:
        g = self.goals[index].tolist()
        return f"t={self.t} goals: 0->{g[0]} 1->{g[1]} reached={bool(self.reached[index])}"
