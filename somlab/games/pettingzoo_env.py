"""PettingZoo AEC adapter over the batched games: one episode at a time.

:class:`SomlabAECEnv` wraps a game built with ``somlab.games.make(name, batch_size=1, ...)``
and exposes it through the PettingZoo AEC API (``pettingzoo.AECEnv``). It adds no rules of
its own; the batched game stays the single source of truth.

- Agents: ``"player_0"`` and ``"player_1"`` are the game's slots 0 and 1. Play is turn
  based: ``agent_selection`` is always the slot given by ``game.acting_agent()`` (the first
  mover is drawn by the game at every reset).
- Observation of an agent: a dict with ``"observation"`` (the few-hot ``float32`` vector
  ``game.observe(viewer)`` from that agent's point of view, shape ``(obs_dim,)``),
  ``"goal"`` (the agent's *own* goal index; the other agent's goal is hidden) and
  ``"action_mask"`` (``int8`` ones: every action is always legal, invalid moves just leave
  the agent in place).
- Action space: ``Discrete(num_actions)`` with the game's ``action_names``.
- Rewards: a step's ``StepResult.rewards`` go to both agents' ``rewards``; following the AEC
  conventions, the reward that :meth:`last` reports for an agent is what it accumulated since
  it last acted (``_cumulative_rewards`` is reset when the agent acts).
- End of episode: the fixed horizon (``game.max_steps``) is part of the game rules, so when
  the game reports ``done`` (at the horizon, or earlier in Door when a goal is reached) both
  agents get ``terminations=True``; ``truncations`` always stay ``False``. Each agent's final
  ``infos`` hold the game's ``episode_stats()`` for its slot (python floats). Finished agents
  must then be stepped with ``None`` and are removed, the standard AEC way.
- Seeding: the env owns the game's ``torch.Generator``; ``reset(seed=s)`` re-seeds it with
  ``s`` (so it matches ``make(name, batch_size=1, seed=s)`` followed by ``reset()``), and
  ``reset()`` without a seed continues the generator's stream.
- Rendering: ``render_mode="ansi"`` makes :meth:`render` return ``game.render_text(0)``.

Use ``somlab.games.make_aec(name, render_mode=None, **options)`` to build one.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import AECEnv

from somlab.games import make
from somlab.games.base import TurnBasedGame

AGENTS: tuple[str, str] = ("player_0", "player_1")


class SomlabAECEnv(AECEnv):
    """A somlab game (``"coin"``, ``"recipe"`` or ``"door"``) as a two-agent AEC env.

    ``seed`` seeds the game's generator at construction (used by ``reset()`` without a
    seed); ``device`` is the torch device of the underlying game; other ``options`` are the
    game's own (e.g. ``overlap=False`` for Recipe).
    """

    metadata = {"render_modes": ["ansi"], "name": "somlab_v0", "is_parallelizable": False}

    def __init__(
        self,
        name: str,
        render_mode: str | None = None,
        seed: int | None = 0,
        device: str | torch.device = "cpu",
        **options: Any,
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        self.game: TurnBasedGame = make(name, batch_size=1, device=device, seed=seed, **options)
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "name": f"somlab_{name}_v0"}

        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self._slot = {agent: slot for slot, agent in enumerate(AGENTS)}
        num_actions = self.game.num_actions
        self._action_mask = np.ones(num_actions, dtype=np.int8)
        self.observation_spaces = {
            agent: spaces.Dict(
                {
                    "observation": spaces.Box(
                        0.0, 1.0, shape=(self.game.obs_dim,), dtype=np.float32
                    ),
                    "goal": spaces.Discrete(self.game.num_goals),
                    "action_mask": spaces.Box(0, 1, shape=(num_actions,), dtype=np.int8),
                }
            )
            for agent in AGENTS
        }
        self.action_spaces = {agent: spaces.Discrete(num_actions) for agent in AGENTS}
        self.rewards: dict[str, float] = {}
        self._cumulative_rewards: dict[str, float] = {}
        self.terminations: dict[str, bool] = {}
        self.truncations: dict[str, bool] = {}
        self.infos: dict[str, dict[str, Any]] = {}
        self.agent_selection = AGENTS[0]
        self._skip_agent_selection = None

    # ----------------------------------------------------------------- spaces
    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    # ----------------------------------------------------------------- episode
    def _acting(self) -> str:
        return AGENTS[int(self.game.acting_agent()[0])]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        if seed is not None:
            self.game.generator.manual_seed(int(seed))
        self.game.reset()
        self.agents = list(AGENTS)
        self.rewards = {agent: 0.0 for agent in AGENTS}
        self._cumulative_rewards = {agent: 0.0 for agent in AGENTS}
        self.terminations = {agent: False for agent in AGENTS}
        self.truncations = {agent: False for agent in AGENTS}
        self.infos = {agent: {} for agent in AGENTS}
        self._skip_agent_selection = None
        self.agent_selection = self._acting()

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        if action is None or not self.action_space(agent).contains(action):
            raise ValueError(f"invalid action {action!r} for {agent}")
        slot = self._slot[agent]
        self._cumulative_rewards[agent] = 0.0
        self._clear_rewards()
        result = self.game.step(torch.tensor([int(action)], dtype=torch.long))
        step_rewards = result.rewards[0].tolist()
        for s, name in enumerate(AGENTS):
            self.rewards[name] = float(step_rewards[s])
        if bool(result.done[0]):
            stats = self.game.episode_stats()
            for s, name in enumerate(AGENTS):
                self.terminations[name] = True
                self.infos[name] = {key: _slot_value(value, s) for key, value in stats.items()}
            # The other agent (next in turn order) collects its final reward first.
            self.agent_selection = AGENTS[1 - slot]
        else:
            self.agent_selection = self._acting()
        self._accumulate_rewards()

    # ----------------------------------------------------------------- views
    def observe(self, agent: str) -> dict[str, Any]:
        slot = self._slot[agent]
        viewer = torch.tensor([slot], dtype=torch.long)
        obs = self.game.observe(viewer)[0].detach().cpu().numpy().astype(np.float32)
        return {
            "observation": obs,
            "goal": np.int64(self.game.goals[0, slot].item()),
            "action_mask": self._action_mask.copy(),
        }

    def render(self) -> str | None:
        if self.render_mode is None:
            gymnasium.logger.warn(
                "You are calling render method without specifying any render mode. "
                "Pass render_mode='ansi' when building the env."
            )
            return None
        return self.game.render_text(0)

    def close(self) -> None:
        pass


def _slot_value(value: torch.Tensor, slot: int) -> float:
    """One episode's statistic for ``slot``: ``[1, 2]`` tensors are per slot, ``[1]`` shared."""
    value = value[0]
    if value.dim() >= 1:
        value = value[slot]
    return float(value)
