"""Sixteen processes logging at once to the default store (SQLite under SOMLAB_HOME) lose
nothing. They start on a fresh folder and are released together, so they also race on
creating the database (``tracking.setup`` migrates it once, under a file lock) and the
experiment; then each logs twenty points through :class:`somlab.tracking.TrainingRun`.

The writers are forked from the test process, with MLflow's SQLite store code imported
already: sixteen fresh imports of MLflow would take a minute on two cores, and what is
tested (sixteen processes, sixteen SQLite connections, one file) is the same. They touch
no torch (forking after OpenMP started is unsafe).
"""

from __future__ import annotations

import multiprocessing
import os
from pathlib import Path

import mlflow.store.tracking.sqlalchemy_store  # noqa: F401  (imported once, before forking)
from mlflow.tracking import MlflowClient

from somlab.config import RunConfig

WRITERS = 16
POINTS = 20


def writer(home: Path, index: int, start, results) -> None:
    """One process: wait for the others, then open the store, create a run, log, end."""
    from somlab import tracking

    os.environ.pop("MLFLOW_TRACKING_URI", None)
    os.environ["SOMLAB_HOME"] = str(home)
    start.wait(timeout=120)
    tracking.setup()
    run = tracking.TrainingRun(RunConfig(game="coin", model="nom", seed=index, episodes=POINTS))
    for step in range(POINTS):
        run.log_metrics({"test/value": 1000 * index + step, "test/step": step}, step)
    run.end()
    results.put((index, run.run_id))


def test_sixteen_processes_logging_at_once_lose_nothing(tmp_path: Path):
    ctx = multiprocessing.get_context("fork")
    start, results = ctx.Barrier(WRITERS + 1), ctx.Queue()
    procs = [ctx.Process(target=writer, args=(tmp_path, i, start, results)) for i in range(WRITERS)]
    for p in procs:
        p.start()
    try:
        start.wait(timeout=120)  # all sixteen at the barrier: release them together
        run_ids = dict(results.get(timeout=240) for _ in range(WRITERS))
        for p in procs:
            p.join(timeout=60)
    finally:
        for p in procs:
            if p.is_alive():
                p.kill()
                p.join()
    assert [p.exitcode for p in procs] == [0] * WRITERS

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    (exp,) = client.search_experiments(filter_string="name = 'coin'")
    stored = client.search_runs([exp.experiment_id], max_results=100)
    assert sorted(r.info.run_id for r in stored) == sorted(run_ids.values())
    params = len(RunConfig().flat()) + len(RunConfig().effective())
    for index, run_id in sorted(run_ids.items()):
        run = client.get_run(run_id)
        assert run.info.status == "FINISHED", index
        assert run.data.tags["seed"] == str(index)
        assert len(run.data.params) == params, index
        history = sorted((m.step, m.value) for m in client.get_metric_history(run_id, "test/value"))
        assert history == [(s, 1000.0 * index + s) for s in range(POINTS)], index
        assert len(client.get_metric_history(run_id, "test/step")) == POINTS, index
        assert "config.json" in {a.path for a in client.list_artifacts(run_id)}
