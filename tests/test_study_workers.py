"""Study workers against real storages (an Optuna journal file; PostgreSQL when
``SOMLAB_TEST_POSTGRES_URL`` is set, as ``.ci/run`` does) and a real MLflow store: several
workers finish exactly the requested trials, each ticket once, each trial with its own MLflow
run nested under the study's; a worker killed with SIGKILL mid-trial has its trial failed and
retried, and the retry continues the same MLflow run from its checkpoint."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid

import optuna
import pytest
from mlflow.tracking import MlflowClient
from optuna.trial import TrialState

from somlab.queue import NoQueuedTrial, open_storage
from somlab.study import TICKET, run_study, work

PG_URL = os.environ.get("SOMLAB_TEST_POSTGRES_URL", "")
needs_postgres = pytest.mark.skipif(
    not PG_URL,
    reason="SOMLAB_TEST_POSTGRES_URL is unset; `bash .ci/postgres.sh CMD` runs CMD beside a "
    "throwaway PostgreSQL server (as .ci/run does)",
)
STORAGES = ["journal", pytest.param("postgres", marks=needs_postgres)]
TINY = {
    "train.batch_size": 8,
    "net.hidden_size": 8,
    "train.log_every": 8,
    "train.ppo_epochs": 1,
    "train.ppo_minibatches": 1,
    "train.threads": 1,
}
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)


@pytest.fixture(scope="module")
def empty_store(tmp_path_factory):
    """An MLflow SQLite store with its schema made once (the migration takes seconds)."""
    db = tmp_path_factory.mktemp("store") / "mlflow.db"
    MlflowClient(f"sqlite:///{db}").search_experiments()
    return db


@pytest.fixture
def home(somlab_home, empty_store):
    shutil.copy(empty_store, somlab_home / "mlflow.db")
    return somlab_home


def storage_url(kind: str, home) -> str:
    return PG_URL if kind == "postgres" else str(home / "optuna.journal")


def unique_name() -> str:
    return f"t-{uuid.uuid4().hex[:12]}"  # PostgreSQL storages outlive a test


def tickets(study, states=FINISHED) -> list:
    return [t for t in study.get_trials(states=states) if TICKET in t.user_attrs]


def study_runs(client, study_name: str) -> dict:
    exps = [e.experiment_id for e in client.search_experiments()]
    found = client.search_runs(exps, f"tags.`somlab.study` = '{study_name}'", max_results=1000)
    return {r.info.run_id: r for r in found}


def assert_each_ticket_ran_once(study, client, n: int, others: int = 0) -> None:
    """Exactly ``n`` finished queued trials and no other trial (but ``others`` not queued),
    each ticket finished once, distinct configs, one MLflow run per trial under the study's
    parent run."""
    finished = tickets(study)
    assert len(finished) == n
    assert len(study.get_trials()) == n + others, "a worker ran a trial that was not queued"
    assert not tickets(study, (TrialState.WAITING, TrialState.RUNNING, TrialState.FAIL))
    assert len({t.user_attrs[TICKET]["id"] for t in finished}) == n  # no ticket run twice
    configs = {json.dumps(t.user_attrs["config"], sort_keys=True) for t in finished}
    assert len(configs) == n, "two trials ran the same config"
    runs = study_runs(client, study.study_name)
    parent = study.user_attrs["mlflow_parent_run"]
    assert runs.pop(parent).info.status == "FINISHED"
    assert sorted(t.user_attrs["run_id"] for t in finished) == sorted(runs)
    for t in finished:
        run = runs[t.user_attrs["run_id"]]
        assert run.data.tags["mlflow.parentRunId"] == parent
        assert run.data.tags["somlab.trial"] == str(t.number)
        assert run.info.status == ("FINISHED" if t.state == TrialState.COMPLETE else "KILLED")


@pytest.mark.parametrize("kind", STORAGES)
def test_a_worker_never_creates_a_trial_that_was_not_queued(home, kind):
    storage = open_storage(storage_url(kind, home), queue_only=True)
    study = optuna.create_study(study_name=unique_name(), storage=storage)
    study.enqueue_trial({})
    study.tell(study.ask(), 1.0)
    with pytest.raises(NoQueuedTrial):
        study.ask()
    assert [t.state for t in study.get_trials()] == [TrialState.COMPLETE]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("kind", "workers", "trials"),
    [("journal", 2, 3), pytest.param("postgres", 2, 3, marks=needs_postgres)],
)
def test_workers_finish_exactly_the_requested_trials(home, kind, workers, trials):
    url, name = storage_url(kind, home), unique_name()
    rivals = 4 if kind == "journal" else 0  # strong ones: the median pruner stops every trial
    if rivals:
        prior = optuna.create_study(
            study_name=name, storage=open_storage(url), direction="maximize"
        )
        for _ in range(rivals):
            prior.add_trial(optuna.create_trial(value=1e6, intermediate_values={8: 1e6}))
    study = run_study("inference", trials, workers, url, name, episodes=8, overrides=TINY)
    client = MlflowClient(f"sqlite:///{home / 'mlflow.db'}")
    assert_each_ticket_ran_once(study, client, trials, rivals)
    if rivals:
        assert {t.state for t in tickets(study)} == {TrialState.PRUNED}
        run_study("inference", 1, 1, url, name, episodes=8, overrides=TINY)  # continues it
        assert_each_ticket_ran_once(study, client, trials + 1, rivals)


def start_study_process(home, url: str, name: str) -> subprocess.Popen:
    """``run_study`` in a real process of its own: two grid points of ninf (1 then 5
    inference steps), 64 episodes each, a checkpoint every 16, heartbeat 1 s / grace 3 s."""
    overrides = dict(TINY, **{"train.checkpoint_every": 16})
    code = (
        "from somlab.study import run_study\n"
        f"run_study('ninf', 2, 1, {url!r}, {name!r}, episodes=64, overrides={overrides!r},"
        " heartbeat_interval=1, grace_period=3)\n"
    )
    env = dict(os.environ, SOMLAB_HOME=str(home), OMP_NUM_THREADS="1")
    env.pop("MLFLOW_TRACKING_URI", None)
    return subprocess.Popen(
        [sys.executable, "-c", code], env=env, cwd=home, stderr=subprocess.PIPE, text=True
    )


def wait_for_checkpoint(proc, home, url: str, name: str):
    """The running trial once its MLflow run has a checkpoint."""
    storage = open_storage(url)
    deadline = time.time() + 180
    while time.time() < deadline:
        assert proc.poll() is None, f"the worker ended before its kill:\n{proc.stderr.read()}"
        time.sleep(0.2)
        try:
            study = optuna.load_study(study_name=name, storage=storage)
        except KeyError:
            continue  # not created yet
        for t in tickets(study, (TrialState.RUNNING,)):
            run_id = t.user_attrs.get("run_id")
            ckpt = home / "mlartifacts" / "coin" / str(run_id) / "artifacts" / "checkpoints"
            if run_id and (ckpt / "latest.pt").exists():
                return t
    raise AssertionError("no trial wrote a checkpoint in time")


@pytest.mark.slow
@pytest.mark.parametrize("kind", STORAGES)
def test_killed_worker_trial_is_retried_and_continues_its_run(home, kind):
    url, name = storage_url(kind, home), unique_name()
    proc = start_study_process(home, url, name)
    killed = wait_for_checkpoint(proc, home, url, name)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    run_id = killed.user_attrs["run_id"]
    client = MlflowClient(f"sqlite:///{home / 'mlflow.db'}")
    steps_at_kill = [m.step for m in client.get_metric_history(run_id, "train/reward")]
    assert client.get_run(run_id).info.status == "RUNNING"  # left behind by the dead worker

    work(name, url, heartbeat_interval=1, grace_period=3)  # another worker

    study = optuna.load_study(study_name=name, storage=open_storage(url))
    trials = {t.number: t for t in study.get_trials()}
    assert trials[killed.number].state == TrialState.FAIL
    (retry,) = [t for t in trials.values() if t.system_attrs.get("failed_trial") == killed.number]
    assert retry.state == TrialState.COMPLETE
    assert retry.params == killed.params
    assert retry.user_attrs["run_id"] == run_id  # the same MLflow run, continued
    assert len(trials) == 3  # two tickets and one retry: nothing else ran
    assert len(tickets(study)) == 2
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    assert run.data.tags["somlab.trial"] == str(retry.number)
    history = sorted(client.get_metric_history(run_id, "train/reward"), key=lambda m: m.timestamp)
    steps = [m.step for m in history]
    assert steps == sorted(set(steps)), "metric steps repeated or out of order"
    assert max(steps_at_kill) < steps[-1] == 64
    assert len(study_runs(client, name)) == 3  # the parent and one run per ticket
