"""Playing a trained run without learning: metrics and a per-episode trace (SPEC §4).

The episodes are played by the backend the run's ``train.backend`` names, through
:meth:`somlab.backend.Backend.play`, as the trainer plays them (:func:`somlab.backend.
make_backend`): the pooled and the reference backend give the same actions and estimates
from the same seed (tests/test_backends.py), so the same metrics and trace. A run trained
against a scripted opponent (Recipe's ``--opponent doubled-first``) is played against it;
its slot's ``model`` in the trace is the script's name and its ``agent`` −1
(:data:`~somlab.factories.SCRIPTED_ID`).

The trace has one row per episode and slot: the goals, SOM's estimate after each of the
other's moves and what its policy was fed as the other's goal on each of its own turns, t_inf
and the outcome; and what each game's mechanism needs (issue #29;
:mod:`analysis.mechanism` reads it):

- Recipe: ``role`` (``"single"``: the slot needs one copy of the type both recipes need,
  ``"doubled"``: both copies, ``"same"``: the same recipe, ``"none"``: no shared type), its
  ``picks`` in order (item types) and their ``pick_steps``, ``first_pick`` (``"shared"``,
  ``"needed"``, ``"unneeded"`` or ``"none"``) and ``shared_first`` (its first pick was a copy
  of the shared type);
- Door: ``role`` (``"goer"``: it first stood in its own door's row at the door, beside it or on
  its goal; ``"sitter"``: it first stood on the switch of the other's goal; ``"neither"``),
  ``goer_step`` and ``sitter_step`` (the first game step after which it stood there, −1 if
  never) and ``reached_goal``;
- Coin: the estimates name coin colours (a goal is a colour), so ``final_estimate`` equal to
  ``goal`` is an estimate naming the agent's own colour, which Coin never deals the other.

Game steps are 1-based and count both agents' moves, as ``estimate_steps`` and ``t_inf``.

``estimate`` (``somlab eval --estimate``; :data:`~somlab.config.POLICY_ESTIMATES`) replaces
what SOM's policy is fed as the other's goal: "inferred" is the paper's and the default, the
others are ablations (not the paper's). Inference runs and is scored the same either way.

Shipped agents (issue #31): :func:`save_agents` writes a run's final networks, weights only
(float16 by default) with its config, into one file that ``somlab eval FILE`` and ``somlab
replay FILE`` play with no MLflow store (:func:`load_agents_file`, ``torch.load`` with
``weights_only=True``); :func:`write_eval` writes such an evaluation's metrics and trace.
"""

from __future__ import annotations

import io
import json
import math
import os
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

# the backends ``train.backend`` may name, each entered in somlab.backend.BACKENDS as its
# class is defined
import somlab.learner  # noqa: F401
import somlab.reference  # noqa: F401
from somlab.backend import Recorder, make_backend
from somlab.backend.records import InferenceSettings, Rollout
from somlab.config import ConfigError, RunConfig
from somlab.factories import (
    NetworkDims,
    build_agents,
    build_game,
    draw_agent_ids,
    make_generator,
    player_kind,
)
from somlab.games.base import TurnBasedGame
from somlab.games.door import DOOR_COL, DoorGame
from somlab.games.recipe import RECIPE_NEEDS
from somlab.metrics import batch_metrics, inference_outcome, som_slots
from somlab.models.agents import Agent


def keep_states(game: TurnBasedGame) -> list[torch.Tensor]:
    """Makes ``game`` (this instance) keep, after each step, the state the mechanism traces
    read: Recipe's inventories ``picked`` ``[B, 2, 4]``, Door's positions ``pos`` ``[B, 2, 2]``
    (Coin: nothing). Returns the list they are appended to; clear it after each batch."""
    kept: list[torch.Tensor] = []
    if game.name not in ("recipe", "door"):
        return kept
    step = game.step

    def step_and_keep(actions: torch.Tensor):
        result = step(actions)
        kept.append((game.picked if game.name == "recipe" else game.pos).clone())
        return result

    game.step = step_and_keep
    return kept


def recipe_mechanism(goals: torch.Tensor, picked: torch.Tensor, b: int, s: int) -> dict[str, Any]:
    """Slot ``s`` of episode ``b``: its role, picks in order, their steps, its first pick's
    kind and whether it was a copy of the shared type (module docstring). ``goals`` ``[B,
    2]``; ``picked`` ``[T, B, 2, 4]``, the inventories after each step."""
    own, other = RECIPE_NEEDS[int(goals[b, s])], RECIPE_NEEDS[int(goals[b, 1 - s])]
    shared = (own > 0) & (other > 0)
    if int(shared.sum()) == 1:
        role = "single" if int(own[shared]) == 1 else "doubled"
    else:
        role = "same" if bool(shared.any()) else "none"
    held = picked[:, b, s].cpu()  # [T, 4]
    gained = torch.diff(held, dim=0, prepend=torch.zeros(1, 4, dtype=held.dtype))
    steps, types = (gained > 0).nonzero(as_tuple=True)  # one item per step at most
    picks = [int(k) for k in types]
    if not picks:
        first = "none"
    elif bool(shared[picks[0]]):
        first = "shared"
    else:
        first = "needed" if int(own[picks[0]]) > 0 else "unneeded"
    return {
        "role": role,
        "picks": picks,
        "pick_steps": [int(t) + 1 for t in steps],
        "first_pick": first,
        "shared_first": first == "shared",
    }


def door_mechanism(
    goals: torch.Tensor, pos: torch.Tensor, ended_at: int, b: int, s: int
) -> dict[str, Any]:
    """Slot ``s`` of episode ``b``: the role it took (module docstring), the step it took
    each, and whether it reached its goal. ``pos`` ``[T, B, 2, 2]``: positions after each
    step; only the ``ended_at`` steps played count."""
    own, other = int(goals[b, s]), int(goals[b, 1 - s])
    where = pos[:ended_at, b, s].cpu()  # [steps, 2]
    at_switch = (where[:, 0] == other) & (where[:, 1] == DoorGame.width - 1)  # its switch
    at_door = (where[:, 0] == own) & (where[:, 1] <= DOOR_COL + 1)
    sitter = int(at_switch.nonzero()[0]) + 1 if bool(at_switch.any()) else -1
    goer = int(at_door.nonzero()[0]) + 1 if bool(at_door.any()) else -1
    if goer < 0 and sitter < 0:
        role = "neither"
    elif sitter < 0 or 0 < goer < sitter:
        role = "goer"
    else:
        role = "sitter"
    reached = ended_at > 0 and bool((where[-1] == torch.tensor([own, 0])).all())
    return {"role": role, "goer_step": goer, "sitter_step": sitter, "reached_goal": reached}


def episode_trace(
    config: RunConfig,
    ro: Rollout,
    kinds: list[str],
    first_index: int,
    states: list[torch.Tensor] | None = None,
) -> list[dict[str, Any]]:
    """One row per episode and slot: goals, estimate after each step, what the policy was
    fed as the other's goal, t_inf, outcome, and (with ``states``, :func:`keep_states`'s list
    for this batch) the game's mechanism columns (module docstring)."""
    B = ro.actions.shape[1]
    rows: list[dict[str, Any]] = []
    som = set(som_slots(ro, kinds)) if ro.estimate is not None else set()
    outcomes = {s: inference_outcome(ro, s) for s in som}
    kept = torch.stack(states) if states else None  # [T, B, ...]
    for b in range(B):
        for s in (0, 1):
            row: dict[str, Any] = {
                "episode": first_index + b,
                "slot": s,
                "model": player_kind(config, kinds, int(ro.agent_ids[b, s])),
                "agent": int(ro.agent_ids[b, s]),
                "goal": int(ro.goals[b, s]),
                "other_goal": int(ro.goals[b, 1 - s]),
                "first_mover": int(ro.first_mover[b]),
            }
            if s in som:
                mask = (ro.acting[:, b] != s) & ro.step_valid[:, b]
                row["estimates"] = [int(x) for x in ro.estimate[mask, b].tolist()]
                row["estimate_steps"] = [int(t) + 1 for t in mask.nonzero().squeeze(1).tolist()]
                row["final_estimate"] = row["estimates"][-1] if row["estimates"] else -1
                _, inferred, t_inf = outcomes[s]
                row["inferred"] = bool(inferred[b])
                row["t_inf"] = int(t_inf[b])
                row["policy_inputs"] = policy_inputs(ro, b, s)
            if kept is not None and config.game == "recipe":
                row.update(recipe_mechanism(ro.goals, kept, b, s))
            elif kept is not None and config.game == "door":
                ended = int(ro.stats["length"][b])
                row.update(door_mechanism(ro.goals, kept, ended, b, s))
            if config.game == "coin":
                for key in ("self", "other", "neither"):
                    row[f"coins_{key}"] = int(ro.stats[key][b, s])
                row["outcome"] = float(ro.stats["reward"][b])
            elif config.game == "recipe":
                row["outcome"] = "crafted" if bool(ro.stats["crafted"][b, s]) else "not crafted"
                row["reward"] = float(ro.stats["reward"][b, s])
            else:
                row["outcome"] = "success" if bool(ro.stats["success"][b]) else "failure"
                row["length"] = int(ro.stats["length"][b])
            rows.append(row)
    return rows


def policy_inputs(ro: Rollout, b: int, s: int) -> list[int]:
    """The other's goal that slot ``s``'s policy was fed on each of its own turns of episode
    ``b`` (SOM, TOG): the goal of the one-hot input, −1 for an input that is not one-hot
    (``--estimate uniform`` or ``zero``). Before any move of the other, SOM's estimate is
    the paper's flat ``1/K`` and its argmax the first goal, so a slot that moves first is fed
    goal 0 on its first turn."""
    z = ro.z_other_in[s][:, b]  # [T, G]
    turns = (ro.acting[:, b] == s) & ro.step_valid[:, b]
    fed = z[turns]
    one_hot = (fed.max(-1).values == 1) & (fed.sum(-1) == 1)
    return [int(g) if ok else -1 for g, ok in zip(fed.argmax(-1), one_hot, strict=True)]


EVAL_SEED_OFFSET = 10_000
"""An evaluation's default seed is its run's seed plus this: episodes the run never trained on."""


def eval_seed(config: RunConfig, seed: int | None = None) -> int:
    """``seed``, or by default the run's seed + :data:`EVAL_SEED_OFFSET` (``somlab eval``,
    ``somlab replay`` and the experiments that play a run)."""
    return config.seed + EVAL_SEED_OFFSET if seed is None else seed


def eval_config(config: RunConfig, seed: int) -> RunConfig:
    """``config`` with the evaluation seed; ConfigError for a seed no generator takes."""
    if not 0 <= seed < 2**64:
        raise ConfigError(f"the evaluation seed must be in [0, 2**64), got {seed}")
    return RunConfig.from_dict({**config.to_dict(), "seed": seed})


class EvaluationPlay:
    """``episodes`` of ``agents`` played as every evaluation plays them: with the
    evaluation ``seed`` (:func:`eval_config`), in batches of ``batch_width`` (default
    ``min(batch_size, episodes)``), on the backend ``train.backend`` names, sampling actions
    and learning nothing. Built before anything is played, so that a caller may watch
    ``game`` first (:func:`keep_states`); :meth:`batches` plays. :func:`evaluate`,
    :func:`somlab.replay.record.record_episodes` and experiments/coin_baselines.py play
    through it, so that the same seed gives them the same episodes."""

    def __init__(
        self,
        config: RunConfig,
        agents: list[Agent],
        episodes: int,
        seed: int,
        batch_width: int | None = None,
        estimate: str = "inferred",
    ) -> None:
        self.config = eval_config(config, seed)
        self.episodes = episodes
        self.generator = make_generator(self.config)
        width = batch_width or min(config.batch_size, episodes)
        self.game = build_game(self.config, self.generator, overlap=True, batch_size=width)
        try:
            self.inference = InferenceSettings.from_config(
                config, episodes, policy_estimate=estimate
            )
        except ValueError as err:
            raise ConfigError(f"--estimate: {err}") from None
        self.backend = make_backend(agents, config)
        for a in agents:
            a.eval()

    def batches(self, recorder: Recorder | None = None) -> Iterator[tuple[Rollout, int]]:
        """Plays the episodes: each batch's rollout and how many of its episodes count (all
        but in the last batch, which may play more than are left). ``recorder`` sees every
        step (:meth:`~somlab.backend.Backend.play`)."""
        game, played = self.game, 0
        while played < self.episodes:
            ids = draw_agent_ids(self.config, game.batch_size, self.generator, game.device)
            with torch.no_grad():
                ro = self.backend.play(game, ids, self.generator, self.inference, recorder=recorder)
            n = min(game.batch_size, self.episodes - played)
            yield ro, n
            played += n


def evaluate(
    config: RunConfig,
    agents: list[Agent],
    episodes: int,
    seed: int,
    progress: Any = None,
    estimate: str = "inferred",
) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """Plays ``episodes`` (:class:`EvaluationPlay`); returns means and the trace.
    ``estimate``: what SOM's policy is fed as the other's goal (module docstring)."""
    play = EvaluationPlay(config, agents, episodes, seed, estimate=estimate)
    kinds = [a.kind for a in agents]
    states = keep_states(play.game)
    sums: dict[str, list[float]] = defaultdict(list)
    trace: list[dict[str, Any]] = []
    played = 0
    for ro, n in play.batches():
        for k, v in batch_metrics(config.game, ro, kinds).items():
            if not math.isnan(v):
                sums[k].append(v)
        rows = episode_trace(config, ro, kinds, played, states)
        trace.extend(r for r in rows if r["episode"] < episodes)
        states.clear()
        played += n
        if progress is not None:
            progress.update(n)
    metrics = {"eval/" + k.removeprefix("train/"): sum(v) / len(v) for k, v in sums.items()}
    t_infs = [r["t_inf"] for r in trace if r.get("inferred")]
    if t_infs:
        t_infs.sort()
        metrics["eval/t_inf_median"] = float(t_infs[len(t_infs) // 2])
        metrics["eval/t_inf_within_5"] = sum(t <= 5 for t in t_infs) / len(t_infs)
    return metrics, trace


# ----------------------------------------------------------------------------- shipped agents
AGENTS_FORMAT = "somlab-agents/1"
"""The ``format`` entry of a file written by :func:`save_agents`."""
AGENTS_KEYS = {"format", "config", "agent_kinds", "net_dims", "agents", "source_run", "dtype"}
"""The entries every agents file has."""
SHIP_DTYPES = {"float16": torch.float16, "float32": torch.float32}


def save_agents(
    path: Path, state: dict[str, Any], config: RunConfig, source_run: str, dtype: str = "float16"
) -> int:
    """Writes the networks of checkpoint ``state`` (a trainer's, :func:`somlab.train.Trainer.
    state_dict`) with ``config`` into ``path``: weights only, as ``dtype`` (float16 halves
    float32's bytes; played back as float32), no optimiser, generator or metric state. The
    file is a dict of tensors, strings and lists, so ``torch.load(weights_only=True)`` reads
    it. Written atomically. Returns its size in bytes."""
    if dtype not in SHIP_DTYPES:
        raise ConfigError(f"dtype must be one of {', '.join(SHIP_DTYPES)}, got {dtype!r}")
    cast = SHIP_DTYPES[dtype]
    agents = [
        {k: v.detach().to("cpu", cast if v.is_floating_point() else v.dtype) for k, v in sd.items()}
        for sd in state["agents"]
    ]
    shipped = {
        "format": AGENTS_FORMAT,
        "config": config.to_json(),
        "agent_kinds": list(state["agent_kinds"]),
        "net_dims": dict(state["net_dims"]),
        "agents": agents,
        "source_run": source_run,
        "dtype": dtype,
        "episodes_done": {str(k): int(v) for k, v in state.get("episodes_done", {}).items()},
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(shipped, buffer)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(buffer.getvalue())
    os.replace(tmp, path)
    return path.stat().st_size


def read_agents_file(path: Path, device: str = "cpu") -> dict[str, Any]:
    """The dict of a file written by :func:`save_agents`, its entries checked, its tensors
    on ``device``; ConfigError (one line) for a file that is not one. The format's one
    reader: playing a file (:func:`load_agents_file`) and importing it
    (:func:`somlab.tracking.log_shipped_networks`) both read it here, once."""
    try:
        shipped = torch.load(Path(path), map_location=device, weights_only=True)
    except Exception as err:  # torch raises many types on bad bytes (pickle, zip, EOF)
        raise ConfigError(
            f"{path} is not a somlab agents file ({type(err).__name__}); write one with "
            "`somlab save-agents RUN_ID --out FILE`"
        ) from None
    missing = AGENTS_KEYS - set(shipped) if isinstance(shipped, dict) else AGENTS_KEYS
    if missing or shipped["format"] != AGENTS_FORMAT:
        what = f"no {sorted(missing)[0]}" if missing else f"format {shipped['format']!r}"
        raise ConfigError(f"{path} is not a {AGENTS_FORMAT} file ({what})")
    return shipped


def load_agents_file(path: Path, device: str = "cpu") -> tuple[RunConfig, list[Agent], str]:
    """The config, the agents (float32, on ``device``) and the source run id of a file
    written by :func:`save_agents`; ConfigError (one line) for a file that is not one."""
    shipped = read_agents_file(path, device)
    config = RunConfig.from_dict(json.loads(shipped["config"]))
    config.train.device = device
    dims = NetworkDims(**shipped["net_dims"])
    agents = build_agents(config, dims, list(shipped["agent_kinds"]))
    for agent, sd in zip(agents, shipped["agents"], strict=True):
        agent.load_state_dict(sd)  # copied into the float32 parameters
    return config, agents, str(shipped["source_run"])


def write_eval(folder: Path, metrics: dict[str, float], trace: list[dict[str, Any]]) -> Path:
    """Writes an evaluation made without a store into ``folder``: ``metrics.json`` and
    ``eval_trace.json`` (the columns and rows, as MLflow's ``log_table`` writes them)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    columns: list[str] = []
    for row in trace:
        columns.extend(k for k in row if k not in columns)
    table = {"columns": columns, "data": [[row.get(c) for c in columns] for row in trace]}
    (folder / "eval_trace.json").write_text(json.dumps(table) + "\n")
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return folder
