"""What the trainer asks of a backend (``train.backend``): play a batch, learn from it, and
hand over the optimiser states for a checkpoint.

A backend is a way of playing (a ``play_batch`` function with the signature of
:func:`somlab.rollout.play_batch`) and a way of learning. The two that exist compute the
same numbers: the reference backend (:class:`somlab.reference.ReferenceBackend`, Algorithm 1
per agent) and the pooled one (:class:`somlab.learner.PooledBackend`, the agents of one kind
stacked); tests/test_backends.py checks them against each other through this interface.

Two things a run may hold besides learning agents (Recipe, issue #29; not the paper's): a
scripted opponent in slot 1 (``--opponent doubled-first``;
:func:`somlab.factories.scripted_opponent`), which both backends play, and agents that play
without learning (``frozen``: the opponent's network with ``train.opponent_learns`` false),
which take no update and keep their optimiser state as it was.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Collection
from typing import Any

import torch

from somlab.config import RunConfig
from somlab.factories import scripted_opponent
from somlab.games.base import TurnBasedGame
from somlab.models.agents import Agent
from somlab.rollout import InferenceSettings, Rollout

OptimizerStates = list[dict[str, Any] | None]
"""One ``torch.optim.Adam`` state dict per agent (None: a fresh optimiser), the checkpoint
format of every backend."""


class Backend(ABC):
    """A backend for the trainer's ``agents``, built as ``backend(agents, config,
    optimizer_states, frozen)`` and rebuilt when the agents, or those frozen, change.
    ``frozen``: the indices of the agents that play but do not learn."""

    def __init__(
        self,
        agents: list[Agent],
        config: RunConfig,
        optimizer_states: OptimizerStates | None = None,
        frozen: Collection[int] = (),
    ) -> None:
        self.agents, self.config = agents, config
        self.frozen = frozenset(frozen)
        self.scripted = scripted_opponent(config)  # the scripted slot's player, or None
        self.restore([None] * len(agents) if optimizer_states is None else optimizer_states)

    @property
    def num_learners(self) -> int:
        """The agents that learn: the loss terms :meth:`learn` returns average over them."""
        return len(self.agents) - len(self.frozen)

    @property
    @abstractmethod
    def play_batch(self) -> Callable[..., Rollout]:
        """The rollout: ``play_batch(game, agents, agent_ids, generator, inference)``."""

    def play(
        self,
        game: TurnBasedGame,
        agent_ids: torch.Tensor,
        generator: torch.Generator,
        inference: InferenceSettings,
    ) -> Rollout:
        """One batch of ``game`` (reset here); ``agent_ids`` ``[B, 2]`` each slot's agent
        (:data:`~somlab.rollout.SCRIPTED_ID`: the scripted opponent)."""
        if self.scripted is None:
            return self.play_batch(game, self.agents, agent_ids, generator, inference)
        return self.play_batch(
            game, self.agents, agent_ids, generator, inference, scripted=self.scripted
        )

    @abstractmethod
    def restore(self, optimizer_states: OptimizerStates) -> None:
        """Builds the optimisers, from the given states where they are not None."""

    @abstractmethod
    def learn(self, ro: Rollout, num_goals: int, generator: torch.Generator) -> dict[str, float]:
        """One update of every learner (every agent not ``frozen``) on the episodes it
        played; the loss terms' means over the learners."""

    @abstractmethod
    def optimizer_state_dicts(self) -> list[dict[str, Any]]:
        """Each agent's optimiser state as a ``torch.optim.Adam`` state dict."""
