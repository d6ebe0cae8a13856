"""Batched training throughput: the per-batch work of :class:`somlab.train.Trainer`.

:class:`TrainerBench` builds what ``Trainer`` builds for the default :class:`RunConfig` of a
game and model (game, agents, the backend ``train.backend`` names with its optimisers,
inference settings, generator) and :meth:`TrainerBench.batch` does what one iteration of
``Trainer._run_phase`` does with ``learn=True``: :func:`~somlab.train.play_training_batch`
(the trainer's own: draw the agents of each episode, play one batch — acting and SOM's
online inference — and compute its metrics), then the backend's ``learn`` (as
``Trainer._learn``). Logging and checkpoints are left out (``Trainer`` writes them every
10 000 episodes, not every batch).

Recipe is measured in its adversarial phase (overlapping recipes) with a same-type pair,
from fresh networks: the per-batch work does not depend on the weights having been
pre-trained. An env step is one agent move in one episode: the steps counted are those
actually played (``Rollout.step_valid``), so Door's early ends are not counted.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field

import torch

from somlab.backend.records import InferenceSettings
from somlab.config import RunConfig, apply_overrides
from somlab.cpu import BUSY_LIMIT, CpuMonitor
from somlab.factories import build_agents, build_game, learner_kinds, make_generator
from somlab.train import make_backend, play_training_batch

_deadline = float("inf")


def set_deadline(seconds_from_now: float) -> None:
    """After this, no more waiting for an idle CPU and no retries (keeps the run bounded)."""
    global _deadline
    _deadline = time.perf_counter() + seconds_from_now


def _time_left() -> float:
    return _deadline - time.perf_counter()


def wait_until_quiet(max_wait_s: float, window_s: float = 1.0) -> float:
    """Sleeps in ``window_s`` windows until other processes use < BUSY_LIMIT of the CPUs, at
    most ``max_wait_s``; returns the seconds waited."""
    waited = 0.0
    mon = CpuMonitor()
    while waited < min(max_wait_s, _time_left()):
        mon.start()
        time.sleep(window_s)
        if mon.other_share() < BUSY_LIMIT:
            break
        waited += window_s
    return waited


@dataclass
class BatchTiming:
    """Wall-clock seconds of one batch, split into acting (play_batch + metrics) and update."""

    act_s: float
    update_s: float
    steps: int
    episodes: int

    @property
    def seconds(self) -> float:
        return self.act_s + self.update_s


@dataclass
class Measurement:
    """Repeats of ``batches`` batches each (after warm-up), and their medians."""

    label: str
    repeats: list[list[BatchTiming]] = field(default_factory=list)
    busy: list[float] = field(default_factory=list)  # other processes' CPU share per repeat
    retries: int = 0

    @property
    def contended(self) -> bool:
        return max(self.busy, default=0.0) > BUSY_LIMIT

    def steps_per_s(self) -> list[float]:
        return [sum(b.steps for b in r) / sum(b.seconds for b in r) for r in self.repeats]

    def act_share(self) -> list[float]:
        return [sum(b.act_s for b in r) / sum(b.seconds for b in r) for r in self.repeats]

    def batch_s(self) -> list[float]:
        return [sum(b.seconds for b in r) / len(r) for r in self.repeats]

    def steps_per_batch(self) -> float:
        return statistics.mean(b.steps for r in self.repeats for b in r)

    def median_steps_per_s(self) -> float:
        return statistics.median(self.steps_per_s())

    def to_dict(self) -> dict:
        return {
            "label": self.label,
            "repeats": [
                [
                    {"act_s": b.act_s, "update_s": b.update_s, "steps": b.steps, "eps": b.episodes}
                    for b in r
                ]
                for r in self.repeats
            ],
            "steps_per_s": self.steps_per_s(),
            "other_cpu_share": self.busy,
            "retries": self.retries,
        }


class TrainerBench:
    """One game/model with its default config (or ``overrides`` of it, ``["a.b=v"]``), as
    ``Trainer`` would train it."""

    def __init__(self, game: str, model: str, overrides: list[str] | None = None) -> None:
        self.config = config = apply_overrides(RunConfig(game=game, model=model), overrides or [])
        torch.manual_seed(config.seed)
        self.generator = make_generator(config)
        self.kinds = learner_kinds(config)
        self.inference = InferenceSettings.from_config(config)
        self.game = build_game(config, self.generator, overlap=True)
        self.agents = build_agents(config, self.game, self.kinds)
        self.backend = make_backend(self.agents, config)

    @property
    def batch_size(self) -> int:
        return self.game.batch_size

    def batch(self) -> BatchTiming:
        """One training batch (``Trainer._run_phase`` body, ``learn=True``), timed."""
        cfg, game = self.config, self.game
        t0 = time.perf_counter()
        with torch.profiler.record_function("bench/act"):
            ro, _ = play_training_batch(cfg, game, self.backend, self.generator, self.inference)
        t1 = time.perf_counter()
        with torch.profiler.record_function("bench/update"):
            for a in self.agents:
                a.train()
            self.backend.learn(ro, game.num_goals, self.generator)
        t2 = time.perf_counter()
        return BatchTiming(t1 - t0, t2 - t1, int(ro.step_valid.sum()), game.batch_size)


def timed_repeat(run, retries: int) -> tuple[list, float, int]:
    """``run()`` -> list of timings, retried up to ``retries`` times while contended; the
    least contended attempt, its other-process CPU share and the number of retries."""
    mon = CpuMonitor()
    best: tuple[list, float] | None = None
    for attempt in range(retries + 1):
        mon.start()
        timings = run()
        share = mon.other_share()
        if best is None or share < best[1]:
            best = (timings, share)
        if share <= BUSY_LIMIT or _time_left() <= 0:
            return best[0], best[1], attempt
    assert best is not None
    return best[0], best[1], retries


def measure(
    bench: TrainerBench, warmup: int, repeats: int, batches: int, retries: int = 1
) -> Measurement:
    """``warmup`` untimed batches, then ``repeats`` × ``batches`` timed ones (a repeat is
    retried while other processes use the CPUs, see :data:`BUSY_LIMIT`)."""
    for _ in range(warmup):
        bench.batch()
    m = Measurement(f"{bench.config.game}/{bench.config.model}")
    for _ in range(repeats):
        timings, share, tries = timed_repeat(
            lambda: [bench.batch() for _ in range(batches)], retries
        )
        m.repeats.append(timings)
        m.busy.append(share)
        m.retries += tries
    return m
