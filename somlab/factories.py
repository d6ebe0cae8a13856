"""What a run is built from, given its config: the game, the agents and their generator, each
episode's agents, and the agents of a checkpoint.

The trainer, evaluation, replays and the benchmarks all build through these, so that a
config gives the same game, the same networks and the same random numbers wherever it is
played.
"""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import torch

from somlab.config import LEARNED_MODELS, RunConfig
from somlab.games import make
from somlab.games.base import TurnBasedGame
from somlab.games.scripted import Player, scripted_action
from somlab.models.agents import Agent

SCRIPTED_ID = -1
"""The agent id (``agent_ids``, ``Rollout.agent_ids``) of a slot that a scripted player plays:
no agent acts, infers or learns there (:func:`draw_agent_ids`, :func:`scripted_opponent`)."""


class NetworkDims(NamedTuple):
    """The sizes an agent's networks are built with (stored in checkpoints as ``net_dims``,
    so that loading needs no game)."""

    obs_dim: int
    num_goals: int
    num_actions: int
    hidden_size: int

    @classmethod
    def of(cls, game: TurnBasedGame, config: RunConfig) -> NetworkDims:
        """The dimensions of ``game``'s agents, with ``config``'s hidden size."""
        return cls(game.obs_dim, game.num_goals, game.num_actions, config.hidden_size)


def make_generator(config: RunConfig) -> torch.Generator:
    """The run's generator on its device, seeded with ``config.seed``."""
    g = torch.Generator(device=config.train.device)
    g.manual_seed(config.seed)
    return g


def build_game(
    config: RunConfig,
    generator: torch.Generator,
    overlap: bool = True,
    batch_size: int | None = None,
) -> TurnBasedGame:
    """``config``'s game with its options, ``batch_size`` episodes (default the config's);
    ``overlap=False`` is Recipe's pre-training variant."""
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


def build_agents(
    config: RunConfig, dims: NetworkDims | TurnBasedGame, kinds: list[str]
) -> list[Agent]:
    """Fresh agents of ``kinds`` on the config's device, of the dimensions ``dims`` (or those
    of the game ``dims``, with the config's hidden size). Their initial weights come from
    torch's global generator, in the order of ``kinds``."""
    if isinstance(dims, TurnBasedGame):
        dims = NetworkDims.of(dims, config)
    return [
        Agent(kind, dims.obs_dim, dims.num_goals, dims.num_actions, dims.hidden_size).to(
            config.train.device
        )
        for kind in kinds
    ]


def has_scripted_opponent(config: RunConfig) -> bool:
    """Whether a learned model faces a scripted player in slot 1 (Recipe, ``--opponent
    doubled-first``; not the paper's)."""
    return not config.is_scripted and config.opponent_model not in LEARNED_MODELS


def scripted_opponent(config: RunConfig) -> Player | None:
    """The scripted player of slot 1 where a learned model faces one (it plays as agent id
    :data:`SCRIPTED_ID`), else None."""
    if not has_scripted_opponent(config):
        return None
    return partial(scripted_action, config.opponent_model)


def player_kind(config: RunConfig, kinds: list[str], agent_id: int) -> str:
    """The model that plays as ``agent_id`` (an entry of ``agent_ids``): ``kinds[agent_id]``
    for an agent of the run (``kinds``, one per agent), the scripted opponent's name
    (``config.opponent_model``, e.g. "doubled-first") for :data:`SCRIPTED_ID`, which indexes
    no agent (``kinds[-1]`` would be the last agent's)."""
    if agent_id == SCRIPTED_ID:
        return config.opponent_model
    if not 0 <= agent_id < len(kinds):
        raise IndexError(f"agent id {agent_id} of a run with {len(kinds)} agents")
    return kinds[agent_id]


def learner_kinds(config: RunConfig) -> list[str]:
    """Coin: two agents of the model; Recipe: model vs opponent (the model alone against a
    scripted opponent); Door: a pool of the model."""
    if config.game == "door":
        return [config.model] * config.game_options.door_pool_size
    if config.game == "recipe":
        if has_scripted_opponent(config):
            return [config.model]
        return [config.model, config.opponent_model]
    return [config.model, config.model]


def draw_agent_ids(
    config: RunConfig, batch: int, generator: torch.Generator, device: torch.device
) -> torch.Tensor:
    """``[B, 2]`` learner of each slot (:data:`SCRIPTED_ID` for a scripted
    opponent); Door draws two distinct pool members per episode."""
    if config.game != "door":
        second = SCRIPTED_ID if has_scripted_opponent(config) else 1
        return torch.tensor([0, second], device=device).expand(batch, 2).contiguous()
    P = config.game_options.door_pool_size
    first = torch.randint(P, (batch,), generator=generator, device=device)
    second = (first + 1 + torch.randint(P - 1, (batch,), generator=generator, device=device)) % P
    return torch.stack([first, second], 1)


def load_agents(state: dict[str, Any], config: RunConfig) -> list[Agent]:
    """Agents rebuilt from a checkpoint ``state`` (as saved by
    :meth:`somlab.train.Trainer.state_dict`), of the kinds and dimensions it stores. A
    checkpoint written before the dimensions were stored gets them from a game built from
    ``config``."""
    if "net_dims" in state:
        dims = NetworkDims(**state["net_dims"])
    else:
        dims = NetworkDims.of(build_game(config, make_generator(config), batch_size=1), config)
    agents = build_agents(config, dims, list(state["agent_kinds"]))
    for agent, sd in zip(agents, state["agents"], strict=True):
        agent.load_state_dict(sd)
    return agents
