"""Training runs of an experiment that keeps its own store: one ``somlab train`` child at a
time in a ``SOMLAB_HOME`` of its own, on one thread, continued where a rerun finds them.

A planned run already FINISHED at its budget is skipped; a KILLED one (Ctrl-C stops the
current child at a checkpoint) or one left RUNNING by a process that died continues with
``somlab train --resume``; any other is trained. ``experiments/frozen_opponents.py`` and
``experiments/door_seeds.py`` plan their runs as :class:`Planned` and call
:func:`train_all`; their reports read the store through :func:`client_of` and
:func:`latest_run`.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

INTERRUPTED = (130, 143, -2, -15)
"""Exit statuses of a child stopped by SIGINT or SIGTERM: the experiment stops there."""


@dataclass(frozen=True)
class Planned:
    """One training run: its game, its MLflow run name, the MLflow filter that finds it at
    this budget (``tags.somlab.type = 'train'`` and the name are added), and its ``somlab``
    arguments."""

    game: str
    name: str
    query: str
    argv: tuple[str, ...]


def client_of(home: Path):
    """A client of the store in ``home``, or None before its first run made it."""
    from mlflow.tracking import MlflowClient

    store = home.resolve() / "mlflow.db"
    return MlflowClient(f"sqlite:///{store}") if store.exists() else None


def latest_run(client, planned: Planned):
    """The newest training run of ``planned`` in the store, or None."""
    if client is None:
        return None
    experiment = client.get_experiment_by_name(planned.game)
    if experiment is None:
        return None
    query = f"attributes.run_name = '{planned.name}' and tags.`somlab.type` = 'train'"
    if planned.query:
        query += f" and {planned.query}"
    runs = client.search_runs(
        [experiment.experiment_id], query, order_by=["attributes.start_time DESC"]
    )
    return runs[0] if runs else None


def child_env(home: Path) -> dict[str, str]:
    """The environment of a ``somlab`` child with its own store: ``SOMLAB_HOME=home``, one
    OpenMP thread, and no ``MLFLOW_TRACKING_URI`` that would point it elsewhere."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env.update(SOMLAB_HOME=str(home), OMP_NUM_THREADS="1")
    return env


def somlab(home: Path, argv: list[str], log: Path) -> int:
    """``somlab argv`` as a child process in ``home``, its output appended to ``log``; its
    exit status. Ctrl-C reaches the child too, which stops after its batch with a
    checkpoint (KILLED: a rerun resumes it), so this waits for it rather than kill it."""
    env = child_env(home)
    with log.open("a") as out:
        out.write(f"$ somlab {' '.join(argv)}\n")
        out.flush()
        child = subprocess.Popen(
            [sys.executable, "-m", "somlab.cli", *argv], cwd=home, env=env, stdout=out, stderr=out
        )
        while True:
            try:
                return child.wait()
            except KeyboardInterrupt:
                print("(waiting for the run to checkpoint)", flush=True)


def train_all(home: Path, plan: list[Planned], logs: Path) -> None:
    """Trains, continues or skips each planned run in turn (each child's output in
    ``logs/<name>.log``); stops the experiment when a child is interrupted (a rerun
    continues it), goes on past one that failed."""
    logs.mkdir(parents=True, exist_ok=True)
    for n, planned in enumerate(plan, 1):
        run = latest_run(client_of(home), planned)
        status = run.info.status if run else None
        head = f"[{n}/{len(plan)}] {planned.name}"
        if status == "FINISHED":
            print(f"{head}: finished before ({run.info.run_id}), skipped", flush=True)
            continue
        if status in ("KILLED", "RUNNING"):  # RUNNING: a process that died; the CLI checks
            argv, what = ["train", "--resume", run.info.run_id], f"resuming {run.info.run_id}"
        else:
            argv, what = list(planned.argv), "training"
        print(f"{head}: {what} ...", flush=True, end=" ")
        t0 = time.perf_counter()
        log = logs / f"{planned.name}.log"
        code = somlab(home, argv, log)
        took = time.perf_counter() - t0
        if code != 0:
            print(f"exit {code} after {took:.0f} s (see {log})", flush=True)
            if code in INTERRUPTED:
                raise SystemExit(code)
            continue
        print(f"done in {took:.0f} s", flush=True)


def cell(values: list[float]) -> str:
    """A table cell of the finite ``values``: their mean and the t interval over seeds at
    the report's confidence (:func:`analysis.stats.interval`, :data:`~analysis.stats.CONFIDENCE`,
    90%); "(one seed)" for one, "-" for none."""
    from analysis.stats import interval

    good = [v for v in values if math.isfinite(v)]
    if not good:
        return f"{'-':>8} {'':>17}"
    low, high = interval(good)
    band = f"[{low:.3f}, {high:.3f}]" if math.isfinite(low) else "(one seed)"
    return f"{sum(good) / len(good):>8.3f} {band:>17}"
