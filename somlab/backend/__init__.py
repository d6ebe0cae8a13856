"""What the trainer, the evaluation and the replays ask of a backend (``train.backend``):
play a batch (:meth:`Backend.play`), learn from it, and hand over the optimiser states for a
checkpoint.

A backend is a way of playing (a ``play_batch`` function with the signature
``play_batch(game, agents, agent_ids, generator, inference, *, recorder, scripted)``) and a
way of learning. The two that exist compute the same numbers: the reference backend
(:class:`somlab.reference.ReferenceBackend`, Algorithm 1 per agent) and the pooled one
(:class:`somlab.learner.PooledBackend` on :func:`somlab.rollout.play_batch`, the agents of one
kind stacked); tests/test_backends.py checks them against each other through this
interface. What they play with and record, and the parts of a step they play alike, are in
:mod:`somlab.backend.records`, which imports neither; neither backend imports the other.

``somlab train``, ``somlab eval`` and ``somlab replay`` all play through :meth:`Backend.play`
of the backend their run's ``train.backend`` names (:func:`make_backend`; each backend
enters :data:`BACKENDS` under its name where its class is defined). A replay passes a
``recorder``, which sees a :class:`~somlab.backend.records.StepRecord` after
every step (the estimate logits and the predicted distributions); it draws no random
numbers and changes nothing of the rollout, on either backend.

Two things a run may hold besides learning agents (Recipe, issue #29; not the paper's): a
scripted opponent in slot 1 (``--opponent doubled-first``;
:func:`somlab.factories.scripted_opponent`), which both backends play, and agents that play
without learning (``frozen``: the opponent's network with ``train.opponent_learns`` false),
which take no update and keep their optimiser state as it was.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Collection
from typing import Any, ClassVar

import torch

from somlab.backend.records import InferenceSettings, Rollout, StepRecord
from somlab.config import RunConfig
from somlab.factories import scripted_opponent
from somlab.games.base import TurnBasedGame
from somlab.models.agents import Agent

OptimizerStates = list[dict[str, Any] | None]
"""One ``torch.optim.Adam`` state dict per agent (None: a fresh optimiser), the checkpoint
format of every backend."""

Recorder = Callable[[StepRecord], None]
"""Sees each step of a played batch (:meth:`Backend.play`'s ``recorder``)."""


def make_optimizer(agent: Agent, config: RunConfig) -> torch.optim.Optimizer:
    """The agent's Adam (``train.lr``, betas, eps, L2 weight decay): the reference backend's
    optimiser, and its state dict the checkpoint format of both backends (the pooled
    :class:`~somlab.optim.StackedAdam` converts to and from it)."""
    tc = config.train
    return torch.optim.Adam(
        agent.parameters(),
        lr=tc.lr,
        betas=(tc.adam_beta1, tc.adam_beta2),
        eps=tc.adam_eps,
        weight_decay=tc.weight_decay,
    )


class Backend(ABC):
    """A backend for the ``agents`` of a run, built as ``backend(agents, config,
    optimizer_states, frozen)`` (:func:`make_backend`) and rebuilt when the agents, or those
    frozen, change. ``frozen``: the indices of the agents that play but do not learn.

    A subclass names itself, ``class ReferenceBackend(Backend, name="reference")``: the
    ``train.backend`` that chooses it (:data:`BACKENDS`)."""

    name: ClassVar[str] = ""

    def __init_subclass__(cls, name: str = "", **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if name:
            cls.name = name
            BACKENDS[name] = cls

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
        """The rollout: ``play_batch(game, agents, agent_ids, generator, inference, *,
        recorder=None, scripted=None)``."""

    def play(
        self,
        game: TurnBasedGame,
        agent_ids: torch.Tensor,
        generator: torch.Generator,
        inference: InferenceSettings,
        recorder: Recorder | None = None,
    ) -> Rollout:
        """One batch of ``game`` (reset here); ``agent_ids`` ``[B, 2]`` each slot's agent
        (:data:`~somlab.factories.SCRIPTED_ID`: the scripted opponent). ``recorder``, if
        given, sees each step's :class:`~somlab.backend.records.StepRecord`."""
        return self.play_batch(
            game,
            self.agents,
            agent_ids,
            generator,
            inference,
            recorder=recorder,
            scripted=self.scripted,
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


BACKENDS: dict[str, type[Backend]] = {}
"""The backends by their ``train.backend`` name, each entered where its class is defined:
``"pooled"`` (:class:`somlab.learner.PooledBackend`) and ``"reference"``
(:class:`somlab.reference.ReferenceBackend`). The trainer and the evaluation import both."""


def make_backend(
    agents: list[Agent],
    config: RunConfig,
    optimizer_states: OptimizerStates | None = None,
    frozen: Collection[int] = (),
) -> Backend:
    """The backend ``train.backend`` names, for ``agents``, of which ``frozen`` (indices)
    play without learning: the one choice of training, evaluation and replays."""
    name = config.train.backend
    if name not in BACKENDS:  # its module not imported: a caller's bug, not a user's
        raise LookupError(f"backend {name!r} is not loaded (known: {sorted(BACKENDS)})")
    return BACKENDS[name](agents, config, optimizer_states, frozen)
