"""The thread default (issue #31): one torch thread per training process unless told
otherwise, because two threads fall to a third of one thread's speed beside a busy process
(docs/PERFORMANCE.md, "Threads"); a worker's ``--threads`` is every run's it trains."""

from __future__ import annotations

import torch
from mlflow.tracking import MlflowClient

from somlab import queue, reproduce, tracking
from somlab.config import DEFAULT_THREADS, RunConfig, on_threads
from somlab.reproduce import worker
from somlab.train import Trainer


def test_a_run_trains_on_one_thread_unless_told(monkeypatch):
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        Trainer(RunConfig(game="coin", model="nom", episodes=8))
        assert DEFAULT_THREADS == 1
        assert torch.get_num_threads() == 1
        torch.set_num_threads(2)
        Trainer(on_threads(RunConfig(game="coin", model="nom", episodes=8), 0))
        assert torch.get_num_threads() == 2  # 0: the process's, torch's own choice
    finally:
        torch.set_num_threads(before)


def test_on_threads_sets_the_runs_threads_and_none_leaves_them():
    config = RunConfig(game="coin", model="nom")
    assert on_threads(config, None) is config
    assert on_threads(config, 3).train.threads == 3
    assert config.train.threads == DEFAULT_THREADS


def test_a_workers_threads_are_its_runs_logged_threads(somlab_home, monkeypatch):
    """``somlab worker --threads 2`` trains every run on 2 threads and logs it; without
    ``--threads``, a run keeps its own (1): the worker's value is not lost under the run's
    default, nor the run's under the worker's."""
    before = torch.get_num_threads()
    job = next(j for j in reproduce.plan("smoke") if j.kind == "train" and j.model == "nom")
    monkeypatch.setattr(worker, "plan", lambda profile: [job])
    url = str(somlab_home / "optuna.journal")
    job_study = worker._job_study
    try:
        for threads, logged in ((2, "2"), (None, "1")):
            study = job_study(queue.open_storage(url), f"smoke-{threads}")
            monkeypatch.setattr(worker, "_job_study", lambda storage, profile, s=study: s)
            reproduce.sync_queue(study, [job])
            assert reproduce.work("smoke", url, threads, False) == 1
            run_id = reproduce.finished_run_ids(study)[job.key]
            run = MlflowClient(tracking.setup()).get_run(run_id)
            assert run.data.params["train.threads"] == logged
            MlflowClient(tracking.setup()).delete_run(run_id)
    finally:
        torch.set_num_threads(before)
