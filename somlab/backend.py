"""What the trainer asks of a backend (``train.backend``): play a batch, learn from it, and
hand over the optimiser states for a checkpoint.

A backend is a way of playing (a ``play_batch`` function with the signature of
:func:`somlab.rollout.play_batch`) and a way of learning. The two that exist compute the
same numbers: the reference backend (:class:`somlab.reference.ReferenceBackend`, Algorithm 1
per agent) and the pooled one (:class:`somlab.learner.PooledBackend`, the agents of one kind
stacked); tests/test_backends.py checks them against each other through this interface.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import torch

from somlab.config import RunConfig
from somlab.games.base import TurnBasedGame
from somlab.models.agents import Agent
from somlab.rollout import InferenceSettings, Rollout

OptimizerStates = list[dict[str, Any] | None]
"""One ``torch.optim.Adam`` state dict per agent (None: a fresh optimiser), the checkpoint
format of every backend."""


class Backend(ABC):
    """A backend for the trainer's ``agents``, built as ``backend(agents, config,
    optimizer_states)`` and rebuilt when the agents change."""

    def __init__(
        self,
        agents: list[Agent],
        config: RunConfig,
        optimizer_states: OptimizerStates | None = None,
    ) -> None:
        self.agents, self.config = agents, config
        self.restore([None] * len(agents) if optimizer_states is None else optimizer_states)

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
        """One batch of ``game`` (reset here); ``agent_ids`` ``[B, 2]`` each slot's agent."""
        return self.play_batch(game, self.agents, agent_ids, generator, inference)

    @abstractmethod
    def restore(self, optimizer_states: OptimizerStates) -> None:
        """Builds the optimisers, from the given states where they are not None."""

    @abstractmethod
    def learn(self, ro: Rollout, num_goals: int, generator: torch.Generator) -> dict[str, float]:
        """One update of every learner on the episodes it played; mean loss terms."""

    @abstractmethod
    def optimizer_state_dicts(self) -> list[dict[str, Any]]:
        """Each agent's optimiser state as a ``torch.optim.Adam`` state dict."""
