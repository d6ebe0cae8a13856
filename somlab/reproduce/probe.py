"""The throughput probe: the episodes per second the ETA stands on.

:func:`measure_throughput` reads each (game, model)'s rate from finished runs where MLflow
has them, else times a few batches of its run (:func:`probe_config`, :func:`probe_rate`),
within a time budget (:data:`PROBE_BUDGET_S`; past it, :data:`REFERENCE_RATES`), and with
several workers times them side by side. :class:`Throughput` holds the rates and the notes
that say where they came from.
"""

from __future__ import annotations

import itertools
import statistics
import time
from dataclasses import dataclass, field
from functools import partial

from somlab.config import NUM_STEPS_DEFAULT, RunConfig, apply_overrides
from somlab.reproduce.profiles import Job


@dataclass
class Throughput:
    """What the ETA stands on: episodes per second per (game, model) for one worker, the
    largest share of the CPUs other processes took while probing, the measured slowdown
    of a worker when ``workers`` of them run at once (1.0 = none or not measured), and
    where each rate came from: ``read`` (finished runs), ``probed``, ``short`` (probed with
    fewer batches than :data:`PROBE_BATCHES`, the budget spent) and ``assumed``
    (:data:`REFERENCE_RATES`, no time left to probe)."""

    rates: dict[tuple[str, str], float]
    busy: float = 0.0
    side_by_side: float = 1.0
    read: list[tuple[str, str]] = field(default_factory=list)
    probed: list[tuple[str, str]] = field(default_factory=list)
    short: list[tuple[str, str]] = field(default_factory=list)
    assumed: list[tuple[str, str]] = field(default_factory=list)
    side_by_side_measured: bool = False
    seconds: float = 0.0
    budget_s: float = 0.0

    def notes(self, workers: int) -> list[str]:
        """The lines under the ETA that say what it stands on."""
        from somlab.cpu import BUSY_LIMIT

        if not self.rates:
            return ["(no throughput measured: assuming 100 episodes/s)"]
        lines = [
            f"(rates: {len(self.read)} from finished runs, {len(self.probed)} probed in "
            f"{self.seconds:.0f} s, {len(self.assumed)} assumed)"
        ]
        if self.short:
            lines.append(
                f"the {self.budget_s:.0f} s probe budget left {len(self.short)} probe(s) with "
                f"fewer than {PROBE_BATCHES} timed batches"
            )
        if self.assumed:
            names = ", ".join(f"{g} {m}" for g, m in self.assumed)
            lines.append(
                f"over the {self.budget_s:.0f} s probe budget, not probed: {names}; these take "
                "the overnight run's rates on a 2-core machine (REFERENCE_RATES)"
            )
        if workers > 1 and self.probed:
            if self.side_by_side_measured:
                lines.append(
                    f"({workers} workers side by side measured at {self.side_by_side:.2f}x "
                    "the speed of one)"
                )
            else:
                lines.append(
                    f"({workers} workers side by side not measured (probe budget spent): "
                    "the probed rates are those of one worker alone, so the ETA is short)"
                )
        if self.probed and self.busy > BUSY_LIMIT:
            lines.append(
                f"warning: other processes took {100 * self.busy:.0f}% of the CPUs "
                "while the throughput was measured; the ETA is long by up to that share"
            )
        elif self.probed:
            lines.append(f"(measured with other processes at {100 * self.busy:.0f}% of the CPUs)")
        return lines


PROBE_BUDGET_S = 60.0
"""The throughput probe's time budget (``somlab reproduce --probe-budget``): past it, a
probe stops after its current timed batch, and runs not yet probed take
:data:`REFERENCE_RATES`."""

REFERENCE_RATES: dict[tuple[str, str], float] = {
    ("coin", "ipp"): 901,
    ("coin", "nom"): 923,
    ("coin", "som"): 596,
    ("coin", "spp"): 453,
    ("coin", "tog"): 951,
    ("recipe", "ipp"): 402,
    ("recipe", "nom"): 294,
    ("recipe", "som"): 314,
    ("recipe", "spp"): 198,
    ("recipe", "tog"): 199,
    ("door", "ipp"): 149,
    ("door", "nom"): 253,
    ("door", "som"): 93,
    ("door", "spp"): 117,
    ("door", "tog"): 210,
}
"""Episodes per second of the 700k overnight reproduction's main runs
(docs/results/overnight-700k, its export: each run's median interval rate, the median over
a model's runs), two workers of one thread on a 2-core machine: the rate of a (game, model)
the probe had no time for."""


PROBE_BATCHES = 3
"""Timed batches per probed run, after one that warms up; the probe keeps their median, so
that one batch slowed by something else on the machine does not set the rate."""


def probe_config(job: Job) -> RunConfig:
    """``1 + PROBE_BATCHES`` batches of ``job``'s run (Recipe in its adversarial phase, the
    slower one), each logged, so that each batch's time can be read from the log calls."""
    config = job.config()
    batch = config.batch_size
    over = {
        "episodes": (1 + PROBE_BATCHES) * batch,
        "train.recipe_pretrain_episodes": 0,
        "train.recipe_frozen_episodes": 0,
        "train.log_every": batch,
        "train.threads": 0,
    }
    return apply_overrides(config, over)


def probe_rate(
    config: RunConfig, threads: int, retries: int = 1, deadline: float | None = None
) -> tuple[float, float, int]:
    """Episodes per second of ``config``'s batches after the first (which warms up): the
    median batch's, on ``threads`` torch threads; the CPU share other processes took
    meanwhile; and the number of timed batches. A probe during which that share exceeds
    :data:`~somlab.cpu.BUSY_LIMIT` is repeated up to ``retries`` times, keeping the
    fastest. Past ``deadline`` (``time.monotonic()``) a probe stops after its current batch
    once one batch is timed, and is not repeated; 0.0 when none was timed by then."""
    import torch

    from somlab.cpu import BUSY_LIMIT, CpuMonitor
    from somlab.train import Trainer

    threads_before = torch.get_num_threads()
    torch.set_num_threads(threads)
    best, share, timed = 0.0, 1.0, 0
    try:
        for _ in range(1 + retries):
            stamps: list[float] = []
            monitor = CpuMonitor()
            try:
                Trainer(config, log=partial(_stamp, stamps, deadline)).run()
            except _ProbeOver:
                pass
            share = monitor.other_share()
            if len(stamps) >= 2:
                seconds = statistics.median(b - a for a, b in itertools.pairwise(stamps))
                best = max(best, config.batch_size / max(seconds, 1e-9))
                timed = max(timed, len(stamps) - 1)
            over = deadline is not None and time.monotonic() >= deadline
            if share <= BUSY_LIMIT or over:
                break
    finally:
        torch.set_num_threads(threads_before)
    return best, share, timed


class _ProbeOver(Exception):
    """Raised from a probe's log call once its deadline has passed."""


def measure_throughput(
    jobs: list[Job],
    workers: int = 1,
    threads: int = 1,
    read_runs: bool = True,
    budget_s: float = PROBE_BUDGET_S,
) -> Throughput:
    """The rates of every (game, model) of ``jobs``: the median over finished runs of each
    run's rate (:func:`~somlab.tracking.training_rate`; runs at a main run's cost,
    :func:`_costs_as_main_run`) where MLflow has them
    (``read_runs``), else a probe (:func:`probe_rate`)
    on ``threads`` threads. With several workers, the heaviest probed run is also timed
    ``workers`` times at once in as many processes, and the probed rates are scaled by the
    slowdown this shows (workers share memory bandwidth and caches even with a core each).

    The probes share ``budget_s`` seconds: past it, a probe stops after its current batch,
    a (game, model) not probed yet takes :data:`REFERENCE_RATES`, and the side-by-side
    timing is left out; :meth:`Throughput.notes` says so."""
    from somlab import tracking

    begin = time.monotonic()
    deadline = begin + budget_s
    rates: dict[tuple[str, str], float] = {}
    for game in ("coin", "recipe", "door") if read_runs else ():
        frame = tracking.runs_frame(game)
        frame = frame[_costs_as_main_run(frame, game)]
        if not len(frame):
            continue
        keys = [tracking.INTERVAL_RATE_KEY, tracking.WALL_KEY]
        history = tracking.metric_history(list(frame.run_id), keys)
        per_run = {run_id: tracking.training_rate(h) for run_id, h in history.groupby("run_id")}
        frame = frame.assign(rate=frame.run_id.map(per_run)).dropna(subset=["rate"])
        for model, value in frame.groupby("params.model")["rate"]:
            rates[(game, model)] = float(value.median())
    out = Throughput(rates, read=list(rates), budget_s=budget_s)
    probed: dict[tuple[str, str], RunConfig] = {}
    for job in jobs:
        pair = (job.game, job.model)
        if pair in rates or job.kind != "train" or job.config().is_scripted:
            continue
        rate = 0.0
        if time.monotonic() < deadline:
            config = probe_config(job)
            rate, share, timed = probe_rate(config, threads, deadline=deadline)
            if rate > 0:
                probed[pair] = config
                out.probed.append(pair)
                out.busy = max(out.busy, share)
                if timed < PROBE_BATCHES:
                    out.short.append(pair)
        if rate <= 0:
            rate = REFERENCE_RATES.get(pair, 100.0)
            out.assumed.append(pair)
        rates[pair] = rate
    if workers > 1 and probed and deadline - time.monotonic() >= 10:
        import multiprocessing as mp

        heaviest = min(probed, key=lambda pair: rates[pair])
        left = deadline - time.monotonic()
        with mp.get_context("spawn").Pool(workers, initializer=_ignore_sigint) as pool:
            args = [(probed[heaviest], threads, 0, time.monotonic() + left)] * workers
            pending = pool.starmap_async(probe_rate, args)
            try:
                # the pool's processes start (imports) within the budget's slack
                together = pending.get(timeout=left + 30)
            except mp.TimeoutError:
                together = None
        if together and all(r > 0 for r, _, _ in together):
            out.side_by_side = min(1.0, sum(r for r, _, _ in together) / workers / rates[heaviest])
            out.side_by_side_measured = True
            for pair in probed:
                rates[pair] *= out.side_by_side
    out.seconds = time.monotonic() - begin
    return out


def _ignore_sigint() -> None:
    """A probe pool process leaves Ctrl-C to its parent (which ends the pool)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _costs_as_main_run(frame, game: str):
    """Which runs of ``frame`` (:func:`~somlab.tracking.runs_frame` of ``game``) train at a
    main run's cost, so that their rates stand for a (game, model): SGD inference at the
    game's default number of steps (a run without inference logs neither), no Optuna trial,
    no ablation. SOM's cost depends on its steps and method (overnight Coin runs, episodes
    per second: 727-874 at 1 step, 571-681 at 10, SOM-exact 775-794), so a (game, model)
    median over the sweep's and SOM-exact's runs would cost the main runs too low."""
    import pandas as pd

    def column(name: str):
        return frame[name] if name in frame else pd.Series(pd.NA, index=frame.index)

    method = column("params.inference.method").fillna("sgd")
    steps = pd.to_numeric(column("params.inference.num_steps"), errors="coerce").fillna(0)
    steps = steps.where(steps > 0, NUM_STEPS_DEFAULT[game])
    return (
        (method == "sgd")
        & (steps == NUM_STEPS_DEFAULT[game])
        & column("tags.somlab.study").isna()
        & column("tags.somlab.ablation").isna()
    )


def _stamp(
    stamps: list[float], deadline: float | None, metrics: dict[str, float], step: int
) -> None:
    stamps.append(time.perf_counter())
    if deadline is not None and len(stamps) >= 2 and time.monotonic() >= deadline:
        raise _ProbeOver
