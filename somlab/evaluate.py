"""Playing a trained run without learning: metrics and a per-episode trace (SPEC §4)."""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Any

import torch

from somlab.config import ConfigError, RunConfig
from somlab.factories import build_game, draw_agent_ids, make_generator
from somlab.metrics import batch_metrics, inference_outcome, som_slots
from somlab.models.agents import Agent
from somlab.rollout import InferenceSettings, Rollout, play_batch


def episode_trace(
    config: RunConfig, ro: Rollout, kinds: list[str], first_index: int
) -> list[dict[str, Any]]:
    """One row per episode and slot: goals, estimate after each step, t_inf, outcome."""
    B = ro.actions.shape[1]
    rows: list[dict[str, Any]] = []
    som = set(som_slots(ro, kinds)) if ro.estimate is not None else set()
    outcomes = {s: inference_outcome(ro, s) for s in som}
    for b in range(B):
        for s in (0, 1):
            row: dict[str, Any] = {
                "episode": first_index + b,
                "slot": s,
                "model": kinds[int(ro.agent_ids[b, s])],
                "agent": int(ro.agent_ids[b, s]),
                "goal": int(ro.goals[b, s]),
                "other_goal": int(ro.goals[b, 1 - s]),
                "first_mover": int(ro.first_mover[b]),
            }
            if s in som:
                mask = (ro.acting[:, b] != s) & ro.step_valid[:, b]
                row["estimates"] = [int(x) for x in ro.estimate[mask, b].tolist()]
                row["estimate_steps"] = [int(t) + 1 for t in mask.nonzero().squeeze(1).tolist()]
                _, inferred, t_inf = outcomes[s]
                row["inferred"] = bool(inferred[b])
                row["t_inf"] = int(t_inf[b])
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


def eval_config(config: RunConfig, seed: int) -> RunConfig:
    """``config`` with the evaluation seed; ConfigError for a seed no generator takes."""
    if not 0 <= seed < 2**64:
        raise ConfigError(f"the evaluation seed must be in [0, 2**64), got {seed}")
    return RunConfig.from_dict({**config.to_dict(), "seed": seed})


def evaluate(
    config: RunConfig, agents: list[Agent], episodes: int, seed: int, progress: Any = None
) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """Plays ``episodes`` (sampling actions, no learning); returns means and the trace."""
    played_config = eval_config(config, seed)
    generator = make_generator(played_config)
    game = build_game(
        played_config, generator, overlap=True, batch_size=min(config.batch_size, episodes)
    )
    inference = InferenceSettings.from_config(config, episodes)
    kinds = [a.kind for a in agents]
    sums: dict[str, list[float]] = defaultdict(list)
    trace: list[dict[str, Any]] = []
    played = 0
    for a in agents:
        a.eval()
    with torch.no_grad():
        while played < episodes:
            ids = draw_agent_ids(played_config, game.batch_size, generator, game.device)
            ro = play_batch(
                game, agents, ids, generator, inference, sparse_obs=config.train.sparse_observations
            )
            n = min(game.batch_size, episodes - played)
            for k, v in batch_metrics(config.game, ro, kinds).items():
                if not math.isnan(v):
                    sums[k].append(v)
            trace.extend(
                r for r in episode_trace(config, ro, kinds, played) if r["episode"] < episodes
            )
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
