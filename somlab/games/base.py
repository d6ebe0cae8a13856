"""Shared machinery of the three turn-based games.

Every game steps a batch of ``B`` independent episodes at once as torch tensors. Two agents
(slots 0 and 1) alternate; which slot moves first is drawn per episode. Observations are
few-hot vectors built for a given *viewer* slot: the viewer's location goes in the "self"
channel and the other agent's in the "other" channel. That swap happens here, in
:meth:`TurnBasedGame.board`, and nowhere else: ``observe`` lays that board out
(:meth:`TurnBasedGame.layout`), and :class:`somlab.models.sparse.SparseObserver` reads the same
board for the sparse observations.

Observation layout (all games, ``frame="absolute"``, the paper's): ``[C, H, W]`` planes
flattened channel-major, i.e. feature ``c * H * W + row * W + col``; the planes are the
game's object planes, then "self", "other" and "empty" (no object and no agent in the cell);
then any per-agent features (viewer's first, then the other's). ``frame="egocentric"`` (a
config option, SPEC §3) re-centres the same planes on the viewer in a ``(2H-1) × (2W-1)``
window, with the "self" plane replaced by an "inside the grid" plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

# Move deltas (row, col) for the movement actions; row 0 is the top of the grid.
UP, DOWN, LEFT, RIGHT = (-1, 0), (1, 0), (0, -1), (0, 1)


@dataclass
class StepResult:
    """What one call to :meth:`TurnBasedGame.step` returns. Shapes are ``[B, ...]``."""

    rewards: torch.Tensor  # [B, 2] float: reward to each slot for this step
    done: torch.Tensor  # [B] bool: the episode has ended (at this step or before)


class TurnBasedGame:
    """Base class: a batch of two-player, turn-based, fully observed grid games.

    Subclasses define the grid, the object planes, the rules of one move and the rewards.
    """

    name: str = ""
    height: int = 0
    width: int = 0
    num_goals: int = 0
    num_actions: int = 0
    max_steps: int = 0
    num_object_planes: int = 0
    num_agent_features: int = 0
    action_names: tuple[str, ...] = ()
    numbered_rows: bool = False  # render_text starts each row with its number
    symbols: str = ""  # render_text's letter per kind of object

    def __init__(
        self,
        batch_size: int,
        device: str | torch.device = "cpu",
        seed: int | None = 0,
        generator: torch.Generator | None = None,
        frame: str = "absolute",
    ) -> None:
        if frame not in ("absolute", "egocentric"):
            raise ValueError(f"frame must be 'absolute' or 'egocentric', got {frame!r}")
        self.frame = frame
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = batch_size
        self.device = torch.device(device)
        if generator is None:
            generator = torch.Generator(device=self.device)
            generator.manual_seed(0 if seed is None else int(seed))
        self.generator = generator
        self.t = 0
        self._arange = torch.arange(batch_size, device=self.device)

    # ----------------------------------------------------------------- sizes
    @property
    def obs_dim(self) -> int:
        cells = self.height * self.width
        if self.frame == "egocentric":
            cells = (2 * self.height - 1) * (2 * self.width - 1)
        return (self.num_object_planes + 3) * cells + 2 * self.num_agent_features

    # ----------------------------------------------------------------- random helpers
    def _rand(self, *shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=self.generator, device=self.device)

    def _randint(self, high: int, *shape: int) -> torch.Tensor:
        return torch.randint(high, shape, generator=self.generator, device=self.device)

    def _random_cells(self, allowed: torch.Tensor, count: int) -> torch.Tensor:
        """``count`` distinct random cells per episode among the ``allowed`` cells.

        ``allowed`` is ``[H*W]`` or ``[B, H*W]`` bool; returns flat cell indices ``[B, count]``,
        a uniformly random ordered choice without replacement.
        """
        allowed = allowed.expand(self.batch_size, -1)
        keys = self._rand(self.batch_size, allowed.shape[1]).masked_fill(~allowed, 2.0)
        return keys.argsort(dim=1)[:, :count]

    # ----------------------------------------------------------------- episode
    def reset(self) -> None:
        """Starts B new episodes: the game's layout, goals, positions and a random first mover."""
        self.t = 0
        self.first_mover = self._randint(2, self.batch_size)
        self.done = torch.zeros(self.batch_size, dtype=torch.bool, device=self.device)
        self.ended_at = torch.full(
            (self.batch_size,), self.max_steps, dtype=torch.long, device=self.device
        )
        self._reset()

    def _reset(self) -> None:
        raise NotImplementedError

    def acting_agent(self) -> torch.Tensor:
        """Slot (0 or 1) that moves at the current step, ``[B]`` long."""
        return (self.first_mover + self.t) % 2

    def step(self, actions: torch.Tensor) -> StepResult:
        """Applies the acting agent's ``actions`` ``[B]`` in every episode still running."""
        if self.t >= self.max_steps:
            raise RuntimeError("step() called after the last step; call reset()")
        actor = self.acting_agent()
        live = ~self.done
        rewards = torch.zeros(self.batch_size, 2, device=self.device)
        self._move(actor, actions.to(self.device).long(), live, rewards)
        self.t += 1
        if self.t >= self.max_steps:
            self._finish(rewards, ~self.done)
            self.done = torch.ones_like(self.done)
        return StepResult(rewards=rewards, done=self.done.clone())

    def _move(
        self, actor: torch.Tensor, actions: torch.Tensor, live: torch.Tensor, rewards: torch.Tensor
    ) -> None:
        """Game rules of one move; may add to ``rewards`` and end episodes via ``_end``."""
        raise NotImplementedError

    def _finish(self, rewards: torch.Tensor, live: torch.Tensor) -> None:
        """Terminal rewards of the episodes still running at the step limit."""

    def _end(self, which: torch.Tensor) -> None:
        """Marks the episodes in the bool mask ``which`` as ended at the current step."""
        which = which & ~self.done
        self.ended_at = torch.where(
            which, torch.full_like(self.ended_at, self.t + 1), self.ended_at
        )
        self.done = self.done | which

    # ----------------------------------------------------------------- observation
    def _object_planes(self) -> torch.Tensor:
        """``[B, num_object_planes, H, W]`` float planes of everything but the agents."""
        raise NotImplementedError

    def _agent_features(self) -> torch.Tensor:
        """``[B, 2, num_agent_features]`` per-slot features (e.g. inventories)."""
        return torch.zeros(self.batch_size, 2, 0, device=self.device)

    def observe(self, viewer: torch.Tensor) -> torch.Tensor:
        """Observation ``[B, obs_dim]`` from the point of view of slot ``viewer`` ``[B]``.

        "Self" and "other" are assigned in :meth:`board` only, which this and
        :class:`somlab.models.sparse.SparseObserver` read.
        """
        return self.layout(*self.board(viewer))

    def board(
        self, viewer: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """What ``viewer`` ``[B]`` sees, before the layout: the object planes, its cell
        ``[B, 2]``, the other's plane ``[B, H, W]`` and the agent features (its own first)."""
        viewer = viewer.to(self.device).long()
        other = 1 - viewer
        feats = self._agent_features()
        per_agent = torch.cat([feats[self._arange, viewer], feats[self._arange, other]], dim=1)
        other_plane = self.location_plane(self.pos[self._arange, other])
        return self._object_planes(), self.pos[self._arange, viewer], other_plane, per_agent

    def layout(
        self,
        planes: torch.Tensor,
        self_pos: torch.Tensor,
        other_plane: torch.Tensor,
        per_agent: torch.Tensor,
    ) -> torch.Tensor:
        """The observation of ``n`` boards: object planes ``[n, C, H, W]``, the viewer's cell
        ``[n, 2]``, the other's plane ``[n, H, W]`` and the agent features ``[n, ·]``."""
        self_plane = self.location_plane(self_pos)
        occupied = planes.amax(dim=1) + self_plane + other_plane
        empty = (occupied == 0).float()
        if self.frame == "egocentric":
            # the "self" plane becomes "inside the grid"; the view is re-centred on self
            self_plane = torch.ones_like(self_plane)
        grid = torch.cat([planes, self_plane[:, None], other_plane[:, None], empty[:, None]], dim=1)
        if self.frame == "egocentric":
            grid = self._recentre(grid, self_pos)
        return torch.cat([grid.flatten(1), per_agent], dim=1)

    def _recentre(self, grid: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
        """``[n, C, H, W]`` -> ``[n, C, 2H-1, 2W-1]`` with ``centre`` ``[n, 2]`` in the middle;
        cells beyond the grid are zero in every plane (so "inside" tells them apart)."""
        H, W = self.height, self.width
        n, C = grid.shape[:2]
        padded = grid.new_zeros(n, C, 3 * H - 2, 3 * W - 2)
        padded[:, :, H - 1 : 2 * H - 1, W - 1 : 2 * W - 1] = grid
        # the window's cells as flat indices into each padded plane, gathered in one pass
        rows = centre[:, 0, None] + torch.arange(2 * H - 1, device=self.device)  # [n, 2H-1]
        cols = centre[:, 1, None] + torch.arange(2 * W - 1, device=self.device)  # [n, 2W-1]
        flat = (rows[:, :, None] * (3 * W - 2) + cols[:, None, :]).view(n, 1, -1)
        view = padded.view(n, C, -1).gather(2, flat.expand(n, C, -1))
        return view.view(n, C, 2 * H - 1, 2 * W - 1)

    def location_plane(self, pos: torch.Tensor) -> torch.Tensor:
        """``[n, H, W]``: 1 on each row's cell ``pos`` ``[n, 2]`` (an agent's plane)."""
        n = pos.shape[0]
        plane = torch.zeros(n, self.height * self.width, device=self.device)
        plane[torch.arange(n, device=self.device), pos[:, 0] * self.width + pos[:, 1]] = 1.0
        return plane.view(n, self.height, self.width)

    # ----------------------------------------------------------------- helpers for rules
    def _deltas(self, actions: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        """Row/col move ``[B, 2]`` for ``actions`` from a per-game ``[A, 2]`` delta table."""
        return table.to(self.device)[actions]

    def _inside(self, pos: torch.Tensor) -> torch.Tensor:
        return (
            (pos[:, 0] >= 0)
            & (pos[:, 0] < self.height)
            & (pos[:, 1] >= 0)
            & (pos[:, 1] < self.width)
        )

    def episode_stats(self) -> dict[str, torch.Tensor]:
        """Per-episode outcome tensors ``[B, ...]`` used for metrics (game-specific)."""
        return {}

    def render_text(self, index: int = 0) -> str:
        """A text grid of episode ``index`` (for the PettingZoo ``ansi`` render mode): the
        agents as 0 and 1 (X: both on one cell) over the game's :meth:`_cell_symbols`,
        then its :meth:`_status_line`."""
        rows = []
        for r, symbols in enumerate(self._cell_symbols(index)):
            line = ""
            for col, symbol in enumerate(symbols):
                here = [s for s in (0, 1) if self.pos[index, s].tolist() == [r, col]]
                line += ("X" if len(here) == 2 else str(here[0])) if here else symbol
            rows.append(f"{r} {line}" if self.numbered_rows else line)
        return "\n".join([*rows, self._status_line(index)])

    def _cell_symbols(self, index: int) -> list[list[str]]:
        """``[height][width]`` one character per cell of episode ``index``, agents aside: by
        default the object on each cell (:meth:`_object_grid`) as the game's ``symbols``."""
        grid = self._object_grid(index)
        return [[self.symbols[i] if i >= 0 else "." for i in row] for row in grid]

    def _object_grid(self, index: int) -> list[list[int]]:
        """``[height][width]`` the kind of object on each cell of episode ``index`` (-1: none)."""
        raise NotImplementedError

    def _status_line(self, index: int) -> str:
        """The line under :meth:`render_text`'s grid: the time, the goals, the outcome."""
        raise NotImplementedError
