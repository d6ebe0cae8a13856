"""When a profile's budget rises, the queue extends the runs it finished at the smaller one:
the same MLflow run trains on from its last checkpoint (``somlab train --resume RUN
--episodes N``), its evaluation is made again, and the plan counts only the episodes left.
On a real MLflow store and a real Optuna journal; the jobs run in this process."""

from __future__ import annotations

import dataclasses

import optuna
import pytest

from somlab import queue, reproduce, tracking
from somlab.reproduce import command, worker


def coin_som(profile: str) -> list[reproduce.Job]:
    """Coin SOM's seed-0 training job and its evaluation."""
    keys = ("coin/som/s0", "eval/coin/som/s0")
    return [j for j in reproduce.plan(profile) if j.key in keys]


@pytest.mark.slow
def test_a_risen_budget_extends_the_finished_run_and_evaluates_it_again(somlab_home, monkeypatch):
    # the worker's plan is these two jobs (a worker syncs its whole plan as it starts)
    monkeypatch.setattr(worker, "plan", coin_som)
    tracking.setup()
    storage = queue.default_storage()
    study = worker._job_study(queue.open_storage(storage), "smoke")
    first = coin_som("smoke")
    assert first[0].episodes == 32
    reproduce.sync_queue(study, first)
    assert reproduce.work("smoke", storage, threads=1, show_progress=False) == 2
    run_id = reproduce.finished_run_ids(study)["coin/som/s0"]
    assert tracking.run_budget(tracking.get_run(run_id)) == 32

    smoke = reproduce.PROFILES["smoke"]
    episodes = dict(smoke.episodes, coin=64)
    monkeypatch.setitem(reproduce.PROFILES, "smoke", dataclasses.replace(smoke, episodes=episodes))
    second = coin_som("smoke")
    assert second[0].episodes == 64
    # the dry run's view: neither job is complete at the new budget, half of one is played
    assert command._queue_state(storage, "smoke", second) == {}
    assert reproduce.running_fractions("smoke", second) == {"coin/som/s0": pytest.approx(0.5)}
    assert reproduce.finished_run_ids(study, second) == {}
    state = reproduce.sync_queue(study, second)
    assert state == {"coin/som/s0": "WAITING", "eval/coin/som/s0": "WAITING"}
    assert reproduce.work("smoke", storage, threads=1, show_progress=False) == 2

    done = reproduce.finished_run_ids(study, second)
    assert done["coin/som/s0"] == run_id  # the same run, trained on
    run = tracking.get_run(run_id)
    assert tracking.run_budget(run) == 64 and run.info.status == "FINISHED"
    assert tracking.load_checkpoint(run_id)[1]["episodes_done"]["train"] == 64
    evals = tracking.runs_frame("coin", run_type="eval", status="FINISHED")
    assert len(evals) == 2  # the evaluation made again, at the new budget
    assert reproduce.sync_queue(study, second) == {
        "coin/som/s0": "COMPLETE",
        "eval/coin/som/s0": "COMPLETE",
    }  # nothing left: the budget is met
    train_runs = tracking.runs_frame("coin", run_type="train", status=None)
    assert list(train_runs.run_id) == [run_id]  # no run started over


def test_a_ticket_completed_before_budgets_were_recorded_reads_them_from_mlflow(
    somlab_home, capsys
):
    """The overnight queue of 14f0389 recorded no budget on its tickets: the run's own."""
    from tests.cli_helpers import main_exit

    args = ["train", "--game", "coin", "--model", "nom", "--episodes", "16"]
    small = ["--set", "train.batch_size=8", "--set", "net.hidden_size=8"]
    assert main_exit([*args, *small]) == 0
    run_id = capsys.readouterr().out.strip().splitlines()[-1].split()[-1]
    job = reproduce.Job("coin/nom/s0", "train", "coin", "nom", episodes=32)
    legacy = optuna.trial.create_trial(
        state=optuna.trial.TrialState.COMPLETE,
        value=0.0,
        user_attrs={reproduce.JOB: job.key, "run_id": run_id},
    )
    assert worker._short(legacy, {job.key: job})
    assert not worker._short(legacy, {job.key: dataclasses.replace(job, episodes=16)})
