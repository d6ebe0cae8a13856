"""Playing a trained run's evaluation episodes and recording every step for its replays.

The episodes are played as :func:`somlab.evaluate.evaluate` plays them: the evaluation seed,
batches of ``min(batch_size, episodes)``, Door's pair drawn the same way, on the backend the
run's ``train.backend`` names (:meth:`somlab.backend.Backend.play`), with a recorder that
sees each step's :class:`~somlab.backend.records.StepRecord` (the estimate logits and the
predicted distributions). So the replays of ``--episodes N --seed S`` are the first N
episodes that ``somlab eval --episodes N --seed S`` plays, on either backend (the two give
the same actions and estimates; tests/test_backends.py). Each step keeps the game's state
after the move, the outcome so far (the episode's final outcome is known only at its end)
and what each slot believes about the other (SPEC §2's models): the data a frame draws
(:mod:`somlab.replay.frames`), nothing drawn here. A scripted opponent's slot (agent id
:data:`~somlab.factories.SCRIPTED_ID`) is named by its script and holds no belief.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from somlab.backend.records import StepRecord
from somlab.config import RunConfig
from somlab.evaluate import EvaluationPlay
from somlab.factories import player_kind
from somlab.games.coin import coin_reward
from somlab.metrics import inference_outcome
from somlab.models.agents import Agent


@dataclass
class Step:
    """One step played of one episode: the state after the move and each slot's panel."""

    t: int  # game step, 0-based
    acting: int
    action: int
    state: dict[str, np.ndarray]  # the game's state after the move (:func:`_snapshot`)
    beliefs: list[np.ndarray | None]  # per slot: the panel's values (None: NOM)
    targets: list[int | None]  # per slot, IPP/SPP: the action the prediction was about
    outcome: str = ""  # the outcome so far, after this move (:func:`running_outcome`)


@dataclass
class Episode:
    """One recorded episode (index ``index`` of the evaluation)."""

    game: str
    index: int
    kinds: tuple[str, str]  # model of each slot (a scripted opponent: its script's name)
    agent_ids: tuple[int, int]  # learner (Door: pool member) of each slot; -1: a script
    goals: tuple[int, int]
    first_mover: int
    action_names: tuple[str, ...]
    num_goals: int
    t_inf: dict[int, int]  # SOM slots: the 1-based step of t_inf, -1 if not inferred
    outcome: str  # the episode's final outcome: a frame shows it only on the last step
    steps: list[Step] = field(default_factory=list)


def _snapshot(game: Any) -> dict[str, torch.Tensor]:
    """The state a frame draws, ``[B, ...]`` copies (after the step's move)."""
    state = {"pos": game.pos.clone()}
    if game.name == "coin":
        state |= {"coins": game.coins.clone(), "collected": game.collected.clone()}
    elif game.name == "recipe":
        state |= {
            "items": game.items.clone(),
            "picked": game.picked.clone(),
            "crafted": game.crafted.clone(),
        }
    else:
        state |= {"open": game.open_doors().clone(), "reached": game.reached.clone()}
    return state


def _outcome(game: str, stats: dict[str, torch.Tensor], b: int) -> str:
    if game == "coin":
        return f"reward {float(stats['reward'][b]):g}"
    if game == "recipe":
        crafted = ["crafted" if stats["crafted"][b, s] else "not crafted" for s in (0, 1)]
        return f"agent 0 {crafted[0]}, agent 1 {crafted[1]}"
    won = "success" if stats["success"][b] else "failure"
    return f"{won} after {int(stats['length'][b])} steps"


def running_outcome(game: str, state: dict[str, np.ndarray], goals: tuple[int, int]) -> str:
    """The outcome so far, from one episode's state after a move (:func:`_snapshot`'s
    arrays of one row): what a frame may show before the end, where :func:`_outcome` (the
    final one) is not known yet. Coin: the paper's R of the coins collected so far (paid
    at the end); Recipe: who has crafted; Door: whether a goal has been reached."""
    if game == "coin":
        collected = torch.as_tensor(state["collected"])[None]
        r = float(coin_reward(collected, torch.tensor([goals]))[0])
        return f"reward so far {r:g}"
    if game == "recipe":
        crafted = ["crafted" if state["crafted"][s] else "not crafted yet" for s in (0, 1)]
        return f"so far agent 0 {crafted[0]}, agent 1 {crafted[1]}"
    return "goal reached" if bool(state["reached"]) else "no goal reached yet"


class _Recorder:
    """Keeps each :class:`StepRecord` with a copy of the state it points at."""

    def __init__(self, records: list[tuple[StepRecord, dict[str, torch.Tensor]]]) -> None:
        self.records = records

    def keep(self, rec: StepRecord) -> None:
        self.records.append((rec, _snapshot(rec.game)))


def record_episodes(
    config: RunConfig,
    agents: list[Agent],
    episodes: int,
    seed: int,
    batch_width: int | None = None,
) -> list[Episode]:
    """Plays ``episodes`` as :func:`~somlab.evaluate.evaluate` would with ``seed`` (in
    batches of ``batch_width``, default ``min(batch_size, episodes)``; no learning) and
    records every step of each. ``batch_width`` lets ``somlab eval --replays`` replay the
    first episodes of a longer evaluation exactly."""
    play = EvaluationPlay(config, agents, episodes, seed, batch_width)
    kinds = [a.kind for a in agents]
    recorded: list[Episode] = []
    records: list[tuple[StepRecord, dict[str, torch.Tensor]]] = []
    for ro, n in play.batches(recorder=_Recorder(records).keep):
        t_inf = {}
        # the same in every row
        slot_kinds = [player_kind(config, kinds, int(ro.agent_ids[0, s])) for s in (0, 1)]
        for s in (0, 1):
            if slot_kinds[s] == "som":
                t_inf[s] = inference_outcome(ro, s)[2]
        for b in range(n):
            recorded.append(
                _episode(config, play.game, ro, records, b, len(recorded), kinds, t_inf)
            )
        records.clear()
    return recorded


def _episode(config, game, ro, records, b, index, kinds, t_inf) -> Episode:
    slot_kinds = tuple(player_kind(config, kinds, int(ro.agent_ids[b, s])) for s in (0, 1))
    goals = (int(ro.goals[b, 0]), int(ro.goals[b, 1]))
    ep = Episode(
        game=config.game,
        index=index,
        kinds=slot_kinds,
        agent_ids=(int(ro.agent_ids[b, 0]), int(ro.agent_ids[b, 1])),
        goals=goals,
        first_mover=int(ro.first_mover[b]),
        action_names=tuple(game.action_names),
        num_goals=game.num_goals,
        t_inf={s: int(v[b]) for s, v in t_inf.items()},
        outcome=_outcome(config.game, ro.stats, b),
    )
    T = len(records)
    played = [t for t in range(T) if bool(records[t][0].live[b])]
    last_prediction: list[tuple[np.ndarray, int | None] | None] = [None, None]
    for t in played:
        rec, state = records[t]
        acting = int(rec.acting[b])
        beliefs: list[np.ndarray | None] = [None, None]
        targets: list[int | None] = [None, None]
        if slot_kinds[acting] in ("ipp", "spp"):  # a new prediction of the next move
            nxt = int(ro.actions[t + 1, b]) if t + 1 < T and ro.step_valid[t + 1, b] else None
            last_prediction[acting] = (rec.predicted[b].numpy().copy(), nxt)
        for s in (0, 1):
            kind = slot_kinds[s]
            if kind == "som":
                beliefs[s] = torch.softmax(rec.estimate_logits[b, s], -1).numpy().copy()
            elif kind == "tog":
                beliefs[s] = np.eye(game.num_goals)[goals[1 - s]]
            elif kind in ("ipp", "spp") and last_prediction[s] is not None:
                beliefs[s], targets[s] = last_prediction[s]
        row = {k: v[b].numpy().copy() for k, v in state.items()}
        ep.steps.append(
            Step(
                t=t,
                acting=acting,
                action=int(rec.actions[b]),
                state=row,
                beliefs=beliefs,
                targets=targets,
                outcome=running_outcome(config.game, row, goals),
            )
        )
    return ep
