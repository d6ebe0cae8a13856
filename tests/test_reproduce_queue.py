"""The protocol's queue with the ticket order a restart can leave: an evaluation ahead of
the training run it evaluates (the training ticket re-queued after its worker died). A real
Optuna journal and a real MLflow store in a temporary folder; the ``smoke`` budgets."""

from __future__ import annotations

import os
import socket
import threading

import pytest
from optuna.distributions import CategoricalDistribution

from somlab import queue, reproduce
from somlab.reproduce import worker


def test_an_eval_queued_ahead_of_its_training_does_not_block_the_worker(somlab_home, monkeypatch):
    """The worker hands the eval ticket back to the end of the queue, trains, then evaluates
    (it used to wait for the training forever: with N workers, N such evals deadlocked the
    protocol)."""
    from optuna.trial import TrialState

    jobs = reproduce.plan("smoke")
    ev = next(j for j in jobs if j.kind == "eval" and j.game == "coin")
    train = next(j for j in jobs if j.key == ev.source)
    monkeypatch.setattr(worker, "plan", lambda profile: [train, ev])
    url = str(somlab_home / "optuna.journal")
    study = worker._job_study(queue.open_storage(url), "smoke")
    study.enqueue_trial({"job": ev.key}, user_attrs={"job": ev.key})  # the eval first
    reproduce.sync_queue(study, [train, ev])  # then its training, behind it

    result: dict[str, int] = {}
    thread = threading.Thread(
        target=lambda: result.update(ran=reproduce.work("smoke", url, 1, False)), daemon=True
    )
    thread.start()
    thread.join(timeout=120)
    assert not thread.is_alive(), "the worker is stuck waiting for a queued training run"
    assert result["ran"] == 2
    done = reproduce.finished_run_ids(study)
    assert set(done) == {train.key, ev.key}
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    assert sorted(t.user_attrs["job"] for t in complete) == sorted([train.key, ev.key])
    assert not study.get_trials(deepcopy=False, states=(TrialState.WAITING,))


def test_a_plan_that_grows_after_its_queue_started_runs_the_new_jobs(somlab_home, monkeypatch):
    """A later version of a profile may add jobs (overnight's SOM-exact runs): its queue,
    already part drained, takes them (a job key used to be a categorical param whose value
    space, the plan's keys, Optuna refuses to change)."""
    from optuna.trial import TrialState

    first, second = [j for j in reproduce.plan("smoke") if j.model == "random"][:2]
    url = str(somlab_home / "optuna.journal")
    for jobs in ([first], [first, second]):
        monkeypatch.setattr(worker, "plan", lambda profile, jobs=jobs: jobs)
        reproduce.sync_queue(worker._job_study(queue.open_storage(url), "smoke"), jobs)
        assert reproduce.work("smoke", url, 1, False) == 1
    study = worker._job_study(queue.open_storage(url), "smoke")
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    assert sorted(t.user_attrs["job"] for t in complete) == sorted([first.key, second.key])


def test_a_dead_workers_run_without_a_checkpoint_is_marked_killed_not_continued(somlab_home):
    """A worker killed before its first checkpoint leaves a RUNNING run with nothing to
    continue from: the job starts a new run, and the old one is ended KILLED (it used to
    stay RUNNING beside the new one in the UI)."""
    from mlflow.tracking import MlflowClient

    from somlab import tracking

    job = next(j for j in reproduce.plan("smoke") if j.model == "nom" and j.game == "coin")
    run = tracking.TrainingRun(job.config(), extra_tags={"somlab.job": job.key})
    client = MlflowClient(tracking.setup())
    client.set_tag(run.run_id, "somlab.pid", str(2**22 + 12345))  # its worker is gone
    run.abandon()  # this process lets go of it, as a killed worker's did
    assert worker._unfinished_run(job, worker._job_runs(job)) is None
    assert client.get_run(run.run_id).info.status == "KILLED"


@pytest.mark.parametrize("state", ["live worker", "dead worker"])
def test_in_progress_only_for_a_live_worker(somlab_home, state):
    url = str(somlab_home / "optuna.journal")
    study = worker._job_study(queue.open_storage(url), "unit")
    study.enqueue_trial({"job": "a"}, user_attrs={"job": "a"})
    assert not worker._in_progress(study, "a")  # waiting in the queue
    trial = study.ask({"job": CategoricalDistribution(["a"])})
    trial.set_user_attr("host", socket.gethostname())
    trial.set_user_attr("pid", os.getpid() if state == "live worker" else 2**22 + 12345)
    assert worker._in_progress(study, "a") == (state == "live worker")
    assert not worker._in_progress(study, "b")


def test_a_restart_puts_the_interrupted_jobs_at_the_front_of_the_queue(somlab_home):
    """A job stopped with its sitting (its trial FAILED, or RUNNING under a dead process)
    continues before the jobs that never started, whatever the plan's order."""
    from optuna.trial import TrialState

    jobs = [reproduce.Job(key, "train", "coin", "nom") for key in ("a", "b", "c", "d")]
    url = str(somlab_home / "optuna.journal")
    study = worker._job_study(queue.open_storage(url), "unit")
    reproduce.sync_queue(study, jobs)
    pick = {"job": CategoricalDistribution(sorted(j.key for j in jobs))}
    first = study.ask(pick)  # "a": stopped with the sitting, its worker marked it FAILED
    study.tell(first, state=TrialState.FAIL)
    second = study.ask(pick)  # "b": its worker was killed, the trial is left RUNNING
    second.set_user_attr("host", socket.gethostname())
    second.set_user_attr("pid", 2**22 + 12345)
    assert [first.params["job"], second.params["job"]] == ["a", "b"]

    state = reproduce.sync_queue(study, jobs)
    assert state == dict.fromkeys("abcd", "WAITING")
    order = [study.ask(pick).params["job"] for _ in range(4)]
    assert order == ["a", "b", "c", "d"]
    # nothing is queued twice: four tickets taken, none left
    assert not study.get_trials(deepcopy=False, states=(TrialState.WAITING,))


def test_a_restart_without_interrupted_jobs_keeps_the_queue(somlab_home):
    jobs = [reproduce.Job(key, "train", "coin", "nom") for key in ("a", "b")]
    url = str(somlab_home / "optuna.journal")
    study = worker._job_study(queue.open_storage(url), "unit")
    reproduce.sync_queue(study, jobs)
    before = [t.number for t in study.get_trials(deepcopy=False)]
    reproduce.sync_queue(study, jobs)
    assert [t.number for t in study.get_trials(deepcopy=False)] == before


def test_the_progress_bar_counts_the_episodes_unfinished_runs_have_played(somlab_home):
    """A run continued in a new sitting brings the episodes it played before: they count
    as done from the start (they once counted only when the run finished, so the sitting's
    rate, and its time left, took them as played in it). Recipe's pre-training, logged
    under ``pretrain/``, counts too; of a job's runs only the latest."""
    from mlflow.tracking import MlflowClient

    from somlab import tracking

    jobs = [j for j in reproduce.plan("smoke") if j.kind == "train" and j.model == "som"]
    coin = next(j for j in jobs if j.game == "coin")
    recipe = next(j for j in jobs if j.game == "recipe")
    client = MlflowClient(tracking.setup())
    tags = {"somlab.profile": "smoke"}
    killed = tracking.TrainingRun(recipe.config(), extra_tags={**tags, "somlab.job": recipe.key})
    pretrain = recipe.config().train.recipe_pretrain_episodes
    killed.log_metrics({"pretrain/perf/wall_s": 1.0}, step=pretrain)
    killed.log_metrics({"perf/wall_s": 1.0}, step=recipe.episodes // 2)
    killed.end("KILLED")
    other = tracking.TrainingRun(coin.config(), extra_tags={"somlab.profile": "quick"})
    other.log_metrics({"perf/wall_s": 1.0}, step=coin.episodes)  # another profile's run
    other.end("KILLED")
    running = tracking.TrainingRun(coin.config(), extra_tags={**tags, "somlab.job": coin.key})
    running.log_metrics({"perf/wall_s": 1.0}, step=coin.episodes // 4)

    fractions = reproduce.running_fractions("smoke", jobs)

    assert fractions == {
        coin.key: pytest.approx((coin.episodes // 4) / reproduce.job_episodes(coin)),
        recipe.key: pytest.approx(
            (pretrain + recipe.episodes // 2) / reproduce.job_episodes(recipe)
        ),
    }
    assert 0 < fractions[recipe.key] < 1
    running.end("FINISHED")
    assert coin.key not in reproduce.running_fractions("smoke", jobs)
    assert client.get_run(killed.run_id).info.status == "KILLED"

    # the Recipe job started again from nothing (its run had no checkpoint): its new run's
    # episodes are what it has, not the killed one's
    fresh = tracking.TrainingRun(recipe.config(), extra_tags={**tags, "somlab.job": recipe.key})
    fresh.log_metrics({"pretrain/perf/wall_s": 1.0}, step=pretrain // 4)
    assert reproduce.running_fractions("smoke", jobs) == {
        recipe.key: pytest.approx((pretrain // 4) / reproduce.job_episodes(recipe))
    }
    fresh.end()


def test_the_eta_reads_a_finished_runs_rate_from_its_intervals(somlab_home):
    """A run paused for an hour before its last point, and continued from a checkpoint
    once, trained at 100 episodes/s: the ETA takes that rate (the mean since the start,
    which the run logs as perf/episodes_per_s, says under 1), and probes nothing."""
    from somlab import tracking

    jobs = [j for j in reproduce.plan("smoke") if j.kind == "train" and j.game == "coin"]
    jobs = [j for j in jobs if j.model == "nom"]
    run = tracking.TrainingRun(jobs[0].config())
    for step, wall in [(100, 1.0), (200, 2.0), (300, 3.0), (400, 1.0), (500, 2.0), (600, 3603.0)]:
        run.log_metrics({"perf/wall_s": wall, "perf/episodes_per_s": step / wall}, step)
    run.end()
    measured = reproduce.measure_throughput(jobs, workers=1, read_runs=True)
    assert measured.rates == {("coin", "nom"): pytest.approx(100.0)}
    assert measured.busy == 0.0  # nothing was probed


def test_the_eta_reads_a_models_rate_from_runs_at_its_main_runs_cost(somlab_home):
    """SOM at 1 inference step, SOM-exact and an ablation run train faster than a main SOM
    run: the ETA's rate for (coin, som) is read from the main run alone."""
    from somlab import tracking
    from somlab.config import apply_overrides

    jobs = [j for j in reproduce.plan("smoke") if j.kind == "train" and j.game == "coin"]
    jobs = [j for j in jobs if j.model == "som"][:1]
    base = jobs[0].config()
    others = [
        ({"inference.num_steps": 1}, {"somlab.sweep": "ninf"}, 300.0),
        ({"inference.method": "exact"}, {}, 200.0),
        ({"game_options.frame": "absolute"}, {"somlab.ablation": "paper-frame-timing"}, 400.0),
    ]
    for over, tags, rate in [({}, {}, 100.0), *others]:
        run = tracking.TrainingRun(apply_overrides(base, over), extra_tags=tags)
        for step in (100, 200, 300):
            run.log_metrics({tracking.WALL_KEY: step / rate}, step)
        run.end()
    measured = reproduce.measure_throughput(jobs, workers=1, read_runs=True)
    assert measured.rates == {("coin", "som"): pytest.approx(100.0)}
    assert measured.busy == 0.0  # nothing was probed


def test_a_worker_started_after_a_stop_queues_the_stopped_job_again_once(somlab_home):
    """A bare ``somlab worker`` continues the job the last sitting stopped (its ticket
    FAIL), first, as ``reproduce`` does (it used to skip it: the queue held only the
    never-started jobs). Two workers starting together queue it once: the sync holds a lock
    beside the journal."""
    from optuna.trial import TrialState

    jobs = [reproduce.Job(key, "train", "coin", "nom") for key in ("a", "b", "c")]
    url = str(somlab_home / "optuna.journal")
    study = worker._job_study(queue.open_storage(url), "unit")
    reproduce.sync_queue(study, jobs)
    pick = {"job": CategoricalDistribution(sorted(j.key for j in jobs))}
    study.tell(study.ask(pick), state=TrialState.FAIL)  # "a", stopped with its sitting

    counts: list[int] = []
    starts = [
        threading.Thread(
            target=lambda: counts.append(
                reproduce.sync_for_worker(
                    worker._job_study(queue.open_storage(url), "unit"), jobs, url
                )
            )
        )
        for _ in range(2)
    ]
    for t in starts:
        t.start()
    for t in starts:
        t.join()
    assert sorted(counts) == [0, 1]
    order = [study.ask(pick).params["job"] for _ in range(3)]
    assert order == ["a", "b", "c"]
    assert not study.get_trials(deepcopy=False, states=(TrialState.WAITING,))


def test_a_second_ticket_of_a_finished_job_runs_nothing(somlab_home, monkeypatch):
    """A job queued twice (a sync on a shared database, where no lock covers every worker)
    runs once: the second ticket takes the first one's run."""
    from mlflow.tracking import MlflowClient

    from somlab import tracking

    job = next(j for j in reproduce.plan("smoke") if j.model == "random")
    monkeypatch.setattr(worker, "plan", lambda profile: [job])
    url = str(somlab_home / "optuna.journal")
    study = worker._job_study(queue.open_storage(url), "smoke")
    reproduce.sync_queue(study, [job])
    study.enqueue_trial({"job": job.key}, user_attrs={"job": job.key})
    assert reproduce.work("smoke", url, 1, False) == 2
    runs = MlflowClient(tracking.setup()).search_runs(
        [e.experiment_id for e in MlflowClient(tracking.setup()).search_experiments()],
        filter_string=f"tags.`somlab.job` = '{job.key}'",
    )
    assert len(runs) == 1
    ids = {t.user_attrs["run_id"] for t in study.get_trials(deepcopy=False)}
    assert ids == {runs[0].info.run_id}


def test_an_eval_whose_run_has_no_networks_fails_its_ticket_in_one_line_and_the_worker_goes_on(
    somlab_home, monkeypatch, capsys
):
    """A training run brought in by ``somlab import`` without its agents file has no
    networks: its evaluation's ticket fails with one line (no traceback) and the worker
    runs the next ticket (it used to stop the worker)."""
    from mlflow.tracking import MlflowClient
    from optuna.trial import TrialState

    from somlab import tracking

    jobs = reproduce.plan("smoke")
    ev = next(j for j in jobs if j.kind == "eval" and j.game == "coin")
    train = next(j for j in jobs if j.key == ev.source)
    after = next(j for j in jobs if j.model == "random")
    url = str(somlab_home / "optuna.journal")
    monkeypatch.setattr(worker, "plan", lambda profile: [train])
    reproduce.sync_queue(worker._job_study(queue.open_storage(url), "smoke"), [train])
    assert reproduce.work("smoke", url, 1, False) == 1
    study = worker._job_study(queue.open_storage(url), "smoke")
    run_id = reproduce.finished_run_ids(study)[train.key]
    folder = tracking.local_artifact_dir(
        MlflowClient(tracking.setup()).get_run(run_id).info.artifact_uri
    )
    (folder / tracking.CHECKPOINT_PATH).unlink()  # as an imported run without its networks

    monkeypatch.setattr(worker, "plan", lambda profile: [train, ev, after])
    reproduce.sync_queue(study, [train, ev, after])
    capsys.readouterr()
    assert reproduce.work("smoke", url, 1, False) == 1  # the next ticket; the eval failed
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    assert err[0].startswith(f"worker: {ev.key} cannot run (run {run_id} has no readable")
    assert "Traceback" not in err[0]
    states = {t.user_attrs["job"]: t.state for t in study.get_trials(deepcopy=False)}
    assert states == {
        train.key: TrialState.COMPLETE,
        ev.key: TrialState.FAIL,
        after.key: TrialState.COMPLETE,
    }


def test_a_stop_outside_a_job_prints_no_trial_failure(somlab_home, monkeypatch, capfd, caplog):
    """A worker's signal between jobs raises at once (``_worker_process``): when it strikes
    inside Optuna's trial but outside the job (here as the ticket is marked with its
    worker), the worker stops with its one Stopped and Optuna prints no "Trial 0 failed
    with ... KeyboardInterrupt" (tests/test_reproduce_stop.py saw it once beside a busy queue)."""
    from somlab.stop import Stopped

    job = next(j for j in reproduce.plan("smoke") if j.model == "random")
    monkeypatch.setattr(worker, "plan", lambda profile: [job])
    url = str(somlab_home / "optuna.journal")
    reproduce.sync_queue(worker._job_study(queue.open_storage(url), "smoke"), [job])

    def signalled(trial):
        raise KeyboardInterrupt("signal 15")

    monkeypatch.setattr(queue, "mark_worker", signalled)
    with pytest.raises(Stopped, match="worker stopped"):
        reproduce.work("smoke", url, 1, False)
    # Optuna's handler writes to the stderr it found, or its records reach pytest's
    printed = capfd.readouterr().err + caplog.text
    assert "failed with" not in printed and "Traceback" not in printed, printed
