"""Batched synchronous actor-critic training of the five models (SPEC §1).

:class:`Trainer` orchestrates phases, logging and checkpoints, and plays and learns through
a :class:`Backend` chosen once from ``train.backend``: the reference backend
(:mod:`somlab.reference`, Algorithm 1 per agent with one ``torch.optim.Adam`` each) or the
pooled one (:mod:`somlab.learner`, the default: the agents of one kind stacked). The two
give the same numbers (tests/test_backends.py). The loss terms are the paper's
(:mod:`somlab.losses`); ``train.algorithm`` chooses one gradient step per batch ("a2c") or
the clipped PPO objective over several epochs ("ppo"); both are applied to every model
alike. The game, the agents and the generator are built by :mod:`somlab.factories`.

On Recipe the opponent in slot 1 may leave the learning to slot 0 (issue #29, not the
paper's, which has both learn): a scripted player (``--opponent doubled-first``), which
the backends play in its slot, or its own network frozen from the end of pre-training on
(``train.opponent_learns = false``; :meth:`Trainer.frozen_agents`).
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable, Collection
from typing import Any

import torch

# the backends ``train.backend`` may name, each entered in somlab.backend.BACKENDS as its
# class is defined
import somlab.learner  # noqa: F401
import somlab.reference  # noqa: F401
from somlab.backend import Backend, make_backend
from somlab.backend.records import InferenceSettings, Rollout
from somlab.config import RunConfig
from somlab.factories import (
    NetworkDims,
    build_agents,
    build_game,
    draw_agent_ids,
    learner_kinds,
    load_agents,
    make_generator,
)
from somlab.games.base import TurnBasedGame
from somlab.metrics import batch_metrics
from somlab.stop import StopRequest

# ----------------------------------------------------------------------------- backends


def play_training_batch(
    config: RunConfig,
    game: TurnBasedGame,
    backend: Backend,
    generator: torch.Generator,
    inference: InferenceSettings,
) -> tuple[Rollout, dict[str, float]]:
    """One batch as the trainer plays it (before any update): each episode's agents drawn,
    the agents in eval mode, the batch played by ``backend``, its metrics."""
    ids = draw_agent_ids(config, game.batch_size, generator, game.device)
    for a in backend.agents:
        a.eval()
    ro = backend.play(game, ids, generator, inference)
    return ro, batch_metrics(config.game, ro, [a.kind for a in backend.agents])


# ----------------------------------------------------------------------------- trainer

Logger = Callable[[dict[str, float], int], None]


class Trainer:
    """Runs the phases of one training run and reports metrics through ``log``.

    Phases: Recipe ``pretrain`` (no-overlap variant; SOM pre-trains as NOM), ``frozen``
    (adversarial episodes without learning) and ``train``; other games only ``train``. An
    agent of :meth:`frozen_agents` plays a phase without learning.
    ``checkpoint(state)`` receives :meth:`state_dict` every ``train.checkpoint_every``
    episodes; once ``stop`` is requested (the CLI's SIGINT/SIGTERM handler), :meth:`run`
    raises KeyboardInterrupt after the current batch, which the caller checkpoints.
    """

    def __init__(
        self,
        config: RunConfig,
        log: Logger | None = None,
        checkpoint: Callable[[dict[str, Any]], None] | None = None,
        progress: Any = None,
        stop: StopRequest | None = None,
    ) -> None:
        self.config = config
        if config.train.threads:
            torch.set_num_threads(config.train.threads)
        torch.manual_seed(config.seed)
        self.generator = make_generator(config)
        self.device = torch.device(config.train.device)
        self.log = log or (lambda metrics, step: None)
        self.save = checkpoint
        self.progress = progress
        self.stop = stop if stop is not None else StopRequest()
        self.kinds = learner_kinds(config)
        self.inference = InferenceSettings.from_config(config)
        game = build_game(config, self.generator)
        self.dims = NetworkDims.of(game, config)
        pre = [("nom" if k == "som" else k) for k in self.kinds]
        start = (
            pre
            if (config.game == "recipe" and config.train.recipe_pretrain_episodes)
            else self.kinds
        )
        self.agents = build_agents(config, self.dims, start)
        self.backend = make_backend(self.agents, config)
        self.episodes_done: dict[str, int] = defaultdict(int)
        self.window: dict[str, list[float]] = defaultdict(list)
        self.started = time.perf_counter()
        self.stopped_early = False
        self.last_metrics: dict[str, float] = {}

    def phases(self) -> list[tuple[str, int, bool, bool]]:
        """``(name, episodes, overlap, learn)`` in order."""
        tc = self.config.train
        if self.config.game == "recipe":
            out = []
            if tc.recipe_pretrain_episodes:
                out.append(("pretrain", tc.recipe_pretrain_episodes, False, True))
            if tc.recipe_frozen_episodes:
                out.append(("frozen", tc.recipe_frozen_episodes, True, False))
            out.append(("train", self.config.episodes, True, True))
            return out
        return [("train", self.config.episodes, True, True)]

    def frozen_agents(self, phase: str) -> tuple[int, ...]:
        """The agents that play ``phase`` without learning: the opponent's (slot 1) in
        Recipe's adversarial phases when ``train.opponent_learns`` is false, so that it
        plays as pre-training left it; none otherwise."""
        if phase == "pretrain" or self.config.train.opponent_learns:
            return ()
        return (1,)

    def total_episodes(self) -> int:
        """The episodes of all phases (:attr:`RunConfig.played_episodes`)."""
        return self.config.played_episodes

    def _enter_adversarial(self, frozen: Collection[int]) -> None:
        """After pre-training: SOM agents start from their pre-trained NOM networks (the
        backend rebuilt with the ``frozen`` agents of the phase)."""
        optimizer_states: list[dict[str, Any] | None] = list(self.optimizer_state_dicts())
        for i, kind in enumerate(self.kinds):
            if kind != self.agents[i].kind:
                som = build_agents(self.config, self.dims, [kind])[0]
                som.load_from_nom(self.agents[i])
                self.agents[i] = som
                optimizer_states[i] = None  # a fresh Adam; the other learners keep theirs
        self.backend = make_backend(self.agents, self.config, optimizer_states, frozen)

    def run(self) -> dict[str, float]:
        """Runs every phase; returns the last logged metrics. Once ``stop`` is requested it
        raises KeyboardInterrupt at the end of the current batch."""
        with self.stop.watching():
            return self._run()

    def _run(self) -> dict[str, float]:
        phases = self.phases()
        frozen_offset = sum(p[1] for p in phases if p[0] == "frozen")
        for name, episodes, overlap, learn in phases:
            if self.stopped_early:
                break
            if self.episodes_done.get(name, 0) >= episodes:
                continue  # finished before a resume
            frozen = self.frozen_agents(name)
            if name != "pretrain" and any(
                a.kind != k for a, k in zip(self.agents, self.kinds, strict=True)
            ):
                self._enter_adversarial(frozen)
            elif self.backend.frozen != frozenset(frozen):  # the opponent stops learning
                states = self.optimizer_state_dicts()
                self.backend = make_backend(self.agents, self.config, states, frozen)
            game = build_game(self.config, self.generator, overlap=overlap)
            namespace = "pretrain/" if name == "pretrain" else ""
            offset = frozen_offset if name == "train" else 0
            self._run_phase(name, game, episodes, learn, namespace, offset)
        return self.last_metrics

    def _run_phase(
        self,
        phase: str,
        game: TurnBasedGame,
        episodes: int,
        learn: bool,
        namespace: str,
        step_offset: int,
    ) -> None:
        tc = self.config.train
        done = start = self.episodes_done.get(phase, 0)
        if done == 0:
            self.window.clear()
        window = self.window  # metrics since the last log point (kept in checkpoints)
        next_log = (done // tc.log_every + 1) * tc.log_every
        next_ckpt = (done // tc.checkpoint_every + 1) * tc.checkpoint_every
        t0 = time.perf_counter()
        since = [t0, done]  # the last log point's time and episode count in this process

        def flush() -> None:
            now = time.perf_counter()
            elapsed = now - t0
            logged = {namespace + k: sum(v) / len(v) for k, v in window.items()}
            logged[namespace + "perf/episodes_per_s"] = (done - start) / max(elapsed, 1e-9)
            logged[namespace + "perf/wall_s"] = elapsed
            # this interval's own rate, which a pause before it does not drag down
            interval = (done - since[1]) / max(now - since[0], 1e-9)
            logged[namespace + "perf/interval_episodes_per_s"] = interval
            since[:] = [now, done]
            if self.stopped_early:
                logged[namespace + "perf/stopped_early"] = 1.0
            self.log(logged, step_offset + done)
            self.last_metrics = logged
            window.clear()

        while done < episodes:
            if tc.time_limit_s and time.perf_counter() - self.started > tc.time_limit_s:
                self.stopped_early = True
                break
            ro, metrics = play_training_batch(
                self.config, game, self.backend, self.generator, self.inference
            )
            if learn:
                metrics.update(self._learn(ro, game.num_goals))
            for k, v in metrics.items():
                if not math.isnan(v):
                    window[k].append(v)
            done += game.batch_size
            self.episodes_done[phase] = done
            if self.progress is not None:
                self.progress.update(game.batch_size)
                if "train/reward" in metrics:
                    self.progress.set_postfix(phase=phase, reward=f"{metrics['train/reward']:.2f}")
            end = done >= episodes
            saved = False
            if end and done < next_log and self.save is not None and learn:
                # The budget ends between two log points: its checkpoint keeps the open
                # interval, so that a run extended past it (train --resume RUN --episodes
                # N) logs the points of a run trained to N from the start.
                self.save(self.state_dict())
                saved = True
            if done >= next_log or end:
                flush()
                next_log += tc.log_every
            if self.save is not None and learn and not saved and (done >= next_ckpt or end):
                self.save(self.state_dict())
                next_ckpt += tc.checkpoint_every
            if self.stop.is_set():  # a batch boundary: the caller checkpoints this state
                raise KeyboardInterrupt("stop requested")
        if self.stopped_early:
            if window:
                flush()
            else:  # the last interval was already logged at this episode count
                self.log({namespace + "perf/stopped_early": 1.0}, step_offset + done)
                self.last_metrics[namespace + "perf/stopped_early"] = 1.0
            if self.save is not None and learn:
                self.save(self.state_dict())

    def optimizer_state_dicts(self) -> list[dict[str, Any]]:
        """Each agent's Adam state as a ``torch.optim.Adam`` state dict (checkpoint format)."""
        return self.backend.optimizer_state_dicts()

    def _learn(self, ro: Rollout, num_goals: int) -> dict[str, float]:
        """One update of every learner on the episodes it played; mean loss stats."""
        for a in self.agents:
            a.train()
        return self.backend.learn(ro, num_goals, self.generator)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the agents and continue: their kinds, dimensions and
        weights, optimisers, RNGs."""
        return {
            "config": self.config.to_json(),
            "agent_kinds": [a.kind for a in self.agents],
            "net_dims": self.dims._asdict(),
            "agents": [a.state_dict() for a in self.agents],
            "optimizers": self.optimizer_state_dicts(),
            "episodes_done": dict(self.episodes_done),
            "generator_state": self.generator.get_state(),
            "torch_rng_state": torch.get_rng_state(),
            "window": {k: list(v) for k, v in self.window.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continues from a checkpoint: agents (of the kinds saved, e.g. a Recipe SOM still
        pre-training as NOM), optimisers, every RNG, episode counts, the open interval."""
        self.agents = load_agents(state, self.config)
        self.backend = make_backend(self.agents, self.config, list(state["optimizers"]))
        self.generator.set_state(state["generator_state"])
        torch.set_rng_state(state["torch_rng_state"])
        self.episodes_done = defaultdict(int, state["episodes_done"])
        self.window = defaultdict(list, {k: list(v) for k, v in state.get("window", {}).items()})
