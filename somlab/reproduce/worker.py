"""The protocol's jobs on the queue, and the worker that runs them.

Each job is an enqueued trial of the Optuna study ``reproduce-<profile>`` (:func:`_job_study`);
:func:`sync_queue` enqueues what is neither complete, waiting nor running (the jobs that
were stopped, died or are to be extended first), :func:`sync_for_worker` does so as a bare
``somlab worker`` starts, :func:`finished_run_ids` reads the finished runs back, and
:func:`_short` tells a ticket complete at a smaller budget than the plan's now.
:func:`run_job` runs one job (a training run continued from its checkpoint, or an
evaluation), :func:`work` is one worker draining the queue, and :func:`_worker_process` is
one of ``reproduce --workers N``'s worker processes, with its stop on SIGTERM.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from functools import partial
from typing import Any

from somlab import queue
from somlab.config import on_threads
from somlab.outbox import ServerAway
from somlab.reproduce.profiles import MODELS, Job, plan

# ----------------------------------------------------------------------------- the queue

JOB = "job"
"""User attribute of every queued trial of the protocol: the key of its job."""


class HandBack(Exception):
    """An evaluation whose training run is still queued: its ticket goes back to the end of
    the queue and the worker takes the next one."""


class NoNetworks(Exception):
    """An evaluation whose training run has no networks in this store (a run brought in by
    ``somlab import`` without its agents file): its ticket fails, the worker says so in one
    line and takes the next one."""


def _job_study(storage, profile: str):
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(
        study_name=f"reproduce-{profile}",
        storage=storage,
        load_if_exists=True,
        direction="minimize",
    )
    if "note" not in study.user_attrs:  # what optuna-dashboard shows beside the studies
        study.set_user_attr(
            "note", f"the job queue of somlab reproduce --profile {profile}, not an optimisation"
        )
    return study


def sync_queue(study, jobs: list[Job]) -> dict[str, str]:
    """Enqueues every job that is neither complete, waiting nor running, and marks trials of
    dead local workers FAILED. Returns ``{job key: state}`` after syncing.

    A job whose trial completed at a smaller budget than the plan's (the profile's budget
    rose since; :func:`_short`) is to be extended, its run continued from its last
    checkpoint to the new budget; its evaluation is then made again. Jobs that were started
    and did not finish (a FAILED or dead trial: killed, crashed, or stopped with the
    sitting), and jobs to extend, go to the front of the queue, so that the runs with a
    checkpoint continue before new ones start. Optuna hands out waiting trials oldest first,
    so the waiting tickets behind them are failed and enqueued again in the plan's order.
    Run it before this command's workers start; workers elsewhere may take a ticket meanwhile
    (it then runs once, from its own ticket)."""
    from optuna.trial import TrialState

    state: dict[str, str] = {}
    started: set[str] = set()
    waiting = []
    planned = {j.key: j for j in jobs}
    for t in study.get_trials(deepcopy=False):
        key = t.user_attrs.get(JOB)
        if key is None:
            continue
        if t.state == TrialState.COMPLETE and key in planned and _short(t, planned):
            started.add(key)  # finished at a smaller budget: its run trains on from there
            continue
        if t.state == TrialState.RUNNING and not queue.worker_alive(t):
            queue.set_state(study, t, TrialState.FAIL)
            started.add(key)
            continue
        if t.state == TrialState.FAIL:
            started.add(key)
        if t.state == TrialState.WAITING:
            waiting.append(t)
        if t.state in (TrialState.COMPLETE, TrialState.RUNNING, TrialState.WAITING):
            if state.get(key) != "COMPLETE":
                state[key] = t.state.name
    resumed = [j for j in jobs if j.key in started and j.key not in state]
    if resumed and waiting:
        for t in waiting:
            queue.set_state(study, t, TrialState.FAIL)
            del state[t.user_attrs[JOB]]
    order = resumed + [j for j in jobs if j not in resumed]
    for job in order:
        if job.key not in state:
            study.enqueue_trial({JOB: job.key}, user_attrs={JOB: job.key})
            state[job.key] = "WAITING"
    return state


def sync_for_worker(study, jobs: list[Job], storage_url: str) -> int:
    """:func:`sync_queue` as a worker starts, so that a bare ``somlab worker`` continues
    the jobs stopped with the last sitting (their tickets FAIL) as ``reproduce`` does.
    Returns how many stopped or dead jobs were queued again.

    On a journal file the sync holds a lock beside it: workers started together queue a
    stopped job once. On a database shared by machines no lock covers every worker, so
    a worker leaves the queue as it is (``somlab reproduce --workers 0`` syncs it)."""
    from optuna.trial import TrialState

    if "://" in storage_url:
        return 0
    import fcntl

    with open(f"{storage_url}.sync.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            before = {
                t.user_attrs[JOB]
                for t in study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
                if JOB in t.user_attrs
            }
            state = sync_queue(study, jobs)
            started = {  # the jobs with a stopped, dead or short trial: read once
                t.user_attrs.get(JOB)
                for t in study.get_trials(
                    deepcopy=False, states=(TrialState.FAIL, TrialState.COMPLETE)
                )
            }
            return sum(
                1
                for j in jobs
                if state.get(j.key) == "WAITING" and j.key not in before and j.key in started
            )
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def queued_jobs(storage_url: str, profile: str) -> set[str]:
    """The jobs of ``profile`` that the queue has as complete, running or waiting (a
    ``somlab import`` leaves their runs out: this store has, or will have, its own)."""
    return _held_jobs(_job_study(queue.open_storage(storage_url), profile))


def _held_jobs(study) -> set[str]:
    from optuna.trial import TrialState

    held = (TrialState.COMPLETE, TrialState.RUNNING, TrialState.WAITING)
    trials = study.get_trials(deepcopy=False, states=held)
    return {t.user_attrs[JOB] for t in trials if JOB in t.user_attrs}


def adopt_finished(storage_url: str, profile: str, finished: list[tuple[str, str, int]]) -> int:
    """Records runs brought in from elsewhere (``somlab import``) as the protocol's finished
    jobs: each ``(job key, run id, budget)`` becomes a complete ticket of the queue of
    ``profile``, as a worker would have left it (the run id, and a training run's budget or
    an evaluation's source's budget), so that ``somlab reproduce`` runs only the rest. Keys
    outside the profile's plan, and jobs the queue already holds (:func:`queued_jobs`), are
    left alone. Returns how many tickets were added."""
    import optuna

    jobs = {j.key: j for j in plan(profile)}
    study = _job_study(queue.open_storage(storage_url), profile)
    held = _held_jobs(study)  # the storage opened and read once
    added = 0
    for key, run_id, budget in finished:
        job = jobs.get(key)
        if job is None or key in held:
            continue
        attrs: dict[str, Any] = {JOB: key, "run_id": run_id, "imported": True}
        attrs[BUDGET_ATTR if job.kind == "train" else SOURCE_BUDGET_ATTR] = int(budget)
        study.add_trial(optuna.trial.create_trial(value=0.0, user_attrs=attrs))
        held.add(key)
        added += 1
    return added


def run_job(
    job: Job,
    run_ids: dict[str, str],
    progress: Any = None,
    profile: str = "",
    stop: Any = None,
    threads: int | None = None,
) -> str:
    """Runs ``job`` (a training run continued from its checkpoint if it has one, or an
    evaluation of its finished source) and returns its run id; ``threads`` as
    :func:`~somlab.config.on_threads`."""
    from somlab.runs import eval_run, train_run

    tags = dict(job.tags, **{"somlab.job": job.key})
    if profile:
        tags["somlab.profile"] = profile
    if job.kind == "eval":
        source = run_ids.get(job.source)
        if source is None:
            raise RuntimeError(f"{job.key}: its training run {job.source} has no finished run")
        run_id, _ = eval_run(source, job.episodes, progress=progress, extra_tags=tags)
    else:
        runs = _job_runs(job)
        run_id, _ = train_run(
            on_threads(job.config(), threads),
            progress=progress,
            extra_tags=tags,
            resume=_unfinished_run(job, runs) or _short_run(job, runs),
            stop=stop,
        )
    return run_id


def _job_runs(job: Job):
    """The training runs of ``job`` in the store, whatever their status, oldest first (one
    query for :func:`_unfinished_run` and :func:`_short_run`); None for a scripted job,
    which is never continued, or none in the store."""
    from somlab import tracking

    if job.model not in MODELS:
        return None
    frame = tracking.runs_frame(
        job.game, run_type="train", status=None, extra_filter=f"tags.`somlab.job` = '{job.key}'"
    )
    return frame.sort_values("start_time") if len(frame) else None


def _short_run(job: Job, runs) -> tuple[str, dict[str, Any]] | None:
    """The latest FINISHED run of ``job`` (``runs``: :func:`_job_runs`) when its budget is
    below the job's (the profile's budget rose): continued from its last checkpoint, it
    trains on to the new budget as if given it from the start (``somlab train --resume RUN
    --episodes N``)."""
    from somlab import tracking

    finished = None if runs is None else runs[runs.status == "FINISHED"]
    if finished is None or not len(finished):
        return None
    run_id = finished.run_id.iloc[-1]
    if tracking.run_budget(tracking.get_run(run_id)) >= job.episodes:
        return None
    return run_id, tracking.load_checkpoint(run_id)[1]


def _unfinished_run(job: Job, runs) -> tuple[str, dict[str, Any]] | None:
    """The latest run of ``job`` (``runs``: :func:`_job_runs`) left KILLED or stale RUNNING
    (its worker died) with a checkpoint, to continue rather than start again; runs still
    alive are left alone.
    A stale RUNNING run without a checkpoint (its worker died before the first) is marked
    KILLED, so that the job's new run is the only one shown as running."""
    from mlflow.tracking import MlflowClient

    from somlab import tracking

    if runs is None:
        return None
    frame = runs[runs.status.isin(["KILLED", "RUNNING"])]
    for run_id in reversed(list(frame.run_id)):
        if tracking.run_liveness(tracking.get_run(run_id)) == "alive":
            continue  # another worker is still training it
        try:
            return run_id, tracking.load_checkpoint(run_id)[1]
        except tracking.RunNotFound:
            if frame.status[frame.run_id == run_id].item() == "RUNNING":
                MlflowClient(tracking.setup()).set_terminated(run_id, "KILLED")
            continue
    return None


def _in_progress(study, key: str) -> bool:
    """Whether a live worker is running job ``key`` now."""
    from optuna.trial import TrialState

    return any(
        t.user_attrs.get(JOB) == key and queue.worker_alive(t)
        for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    )


def finished_run_ids(study, jobs: list[Job] | None = None) -> dict[str, str]:
    """``{job key: run id}`` of the complete trials; with ``jobs``, only of those complete
    at the budget the plan gives them now (not :func:`_short`)."""
    from optuna.trial import TrialState

    planned = {j.key: j for j in jobs or []}
    return {
        t.user_attrs[JOB]: t.user_attrs["run_id"]
        for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
        if "run_id" in t.user_attrs
        and JOB in t.user_attrs
        and not (jobs is not None and _short(t, planned))
    }


BUDGET_ATTR = "episodes"
"""User attribute of a complete training ticket: the budget its run was trained to."""
SOURCE_BUDGET_ATTR = "source_episodes"
"""User attribute of a complete evaluation ticket: the budget of the run it evaluated."""
_budgets: dict[tuple[str, str], int] = {}  # run id and attribute -> a budget read from MLflow


def _short(trial, planned: dict[str, Job]) -> bool:
    """Whether a complete ticket falls short of its job's budget in ``planned``: a training
    run trained to fewer episodes, or an evaluation of a run that has been trained on since.
    Tickets completed before the budgets were recorded on them read them from MLflow (the
    run's budget; an evaluation's source at the budget it was created with)."""
    job = planned.get(trial.user_attrs.get(JOB))
    if job is None or job.model not in MODELS:  # a scripted yardstick is never extended
        return False
    if job.kind == "train":
        return _ticket_budget(trial, BUDGET_ATTR) < job.episodes
    source = planned.get(job.source)
    return source is not None and _ticket_budget(trial, SOURCE_BUDGET_ATTR) < source.episodes


def _ticket_budget(trial, attr: str) -> int:
    if attr in trial.user_attrs:
        return int(trial.user_attrs[attr])
    from somlab import tracking

    run_id = trial.user_attrs.get("run_id", "")
    if (run_id, attr) not in _budgets:
        run = tracking.get_run(run_id)
        if attr == BUDGET_ATTR:
            _budgets[(run_id, attr)] = tracking.run_budget(run)
        else:  # made before runs could be extended: its source at its first budget
            source = tracking.get_run(run.data.params.get("eval.source_run", ""))
            _budgets[(run_id, attr)] = int(source.data.params.get("episodes", 0))
    return _budgets[(run_id, attr)]


def work(
    profile: str,
    storage_url: str,
    threads: int | None = None,
    show_progress: bool = True,
    heartbeat_interval: int = 60,
    grace_period: int = 180,
    stop: Any = None,
    on_job: Callable[[bool], None] | None = None,
) -> int:
    """One worker (:func:`somlab.queue.drain`): runs the profile's queued jobs until none is
    waiting or running; returns how many it ran. An evaluation whose training run another
    worker has waits for it; one whose training run is still queued goes back to the end of
    the queue. Any number of workers, on any machines sharing the storage, may run.

    ``stop`` (a :class:`~somlab.stop.StopRequest`) stops a training job after its current
    batch (checkpointed, KILLED, its ticket FAIL so that a restart continues it first); set
    between jobs, it stops before the next one. Either way :class:`~somlab.stop.Stopped`
    is raised, saying which job it stopped, and Optuna's per-trial failure warning (with
    the KeyboardInterrupt's traceback) is not printed. ``on_job(True)`` is called as a
    job starts and ``on_job(False)`` as it ends (a worker's signal handler reads it).
    ``threads`` is every run's torch threads (:func:`~somlab.config.on_threads`); None
    leaves each run its own ``train.threads``."""
    import optuna

    from somlab.stop import Stopped, StopRequest
    from somlab.tracking import RunNotFound

    queue.use_threads(threads)  # the runs' own train.threads win inside each run
    stop = stop if stop is not None else StopRequest()
    plan_jobs = plan(profile)
    jobs = {j.key: j for j in plan_jobs}
    storage = queue.open_storage(
        storage_url,
        heartbeat_interval,
        grace_period,
        on_stale=partial(queue.retry, ticket_attr=JOB),
        queue_only=True,
    )
    study = _job_study(storage, profile)
    requeued = sync_for_worker(study, plan_jobs, storage_url)
    if requeued and show_progress:
        print(f"worker: {requeued} stopped jobs queued again, first", file=sys.stderr)
    bar = None
    if show_progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=0, unit="ep", unit_scale=True, dynamic_ncols=True, leave=False)
    current: list[str] = []  # the job being run, for the stop's message

    def interrupted(raising: bool = True) -> None:
        # The trial ends FAIL (a restart puts it first); Optuna's warning of that would
        # print the interrupt's traceback.
        optuna.logging.set_verbosity(optuna.logging.ERROR)
        if raising:
            raise KeyboardInterrupt("stop requested")

    def objective(trial) -> float:
        optuna.logging.set_verbosity(optuna.logging.WARNING)  # after a NoNetworks ticket
        try:
            return run_ticket(trial)
        except KeyboardInterrupt:
            # Wherever it struck: inside the job, or in the storage calls around it (a
            # worker's signal outside a job raises at once), Optuna would print its warning.
            interrupted(raising=False)
            raise

    def run_ticket(trial) -> float:
        key = trial.user_attrs[JOB]
        if key not in jobs:
            raise RuntimeError(f"queued job {key!r} is not in the {profile!r} profile's plan")
        # The key is the ticket's user attribute, not a param: a param's value space (every
        # key of the plan) could not change, and a later version's plan may add jobs.
        queue.mark_worker(trial)
        if stop.is_set():  # asked during the last job, which ran to its end: this ticket
            interrupted()  # goes to the restart (FAIL, first)
        job = jobs[key]
        done = finished_run_ids(study, plan_jobs).get(key)
        if done is not None:  # a second ticket of a finished job: nothing to run
            trial.set_user_attr("run_id", done)
            return 0.0
        if job.kind == "eval":  # wait for its training run if another worker has it
            while job.source not in finished_run_ids(study, plan_jobs) and _in_progress(
                study, job.source
            ):
                if stop.is_set():
                    interrupted()
                time.sleep(1)
            if job.source not in finished_run_ids(study, plan_jobs):
                # Its training run is still queued (e.g. re-queued after its worker died,
                # behind this eval): waiting here could deadlock every worker.
                study.enqueue_trial({JOB: key}, user_attrs={JOB: key})
                raise HandBack(key)
        if bar is not None:
            bar.set_description(job.key)
        current[:] = [key]
        if on_job is not None:
            on_job(True)
        try:
            run_id = run_job(job, finished_run_ids(study), bar, profile, stop, threads)
        except ServerAway:  # checkpointed: queued again, a retry continues the run
            queue.retry(study, queue.stored(study, trial), JOB)
            raise
        except RunNotFound as err:
            if job.kind != "eval":
                raise
            print(
                f"worker: {key} cannot run ({err}); its ticket fails, the next one runs",
                file=sys.stderr,
                flush=True,
            )
            optuna.logging.set_verbosity(optuna.logging.ERROR)  # not again, with a traceback
            raise NoNetworks(key) from None
        finally:
            if on_job is not None:
                on_job(False)
        trial.set_user_attr("run_id", run_id)
        if job.kind == "train":
            trial.set_user_attr(BUDGET_ATTR, job.episodes)
        elif job.source in jobs:
            trial.set_user_attr(SOURCE_BUDGET_ATTR, jobs[job.source].episodes)
        current.clear()
        return 0.0

    try:
        return queue.drain(
            study, objective, JOB, "://" in storage_url, catch=(HandBack, NoNetworks)
        )
    except KeyboardInterrupt:
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        what = f"{current[0]} stopped (a restart continues it)" if current else "no job running"
        raise Stopped(f"worker stopped: {what}") from None
    finally:
        if bar is not None:
            bar.close()


STOPPED_EXIT = 130
"""The exit status of a worker process that a stop ended (128 + SIGINT, as a shell's)."""


def _worker_process(profile: str, storage_url: str, threads: int) -> None:
    """A worker process of ``reproduce --workers N``: :func:`work` with its own stop.

    It starts with SIGINT ignored (the parent ignores it while starting its workers), so a
    terminal's Ctrl-C, which reaches the whole process group, is the parent's to handle:
    the parent sends each worker one SIGTERM. The first SIGTERM stops a training job after
    its current batch (checkpointed), an evaluation or a yardstick after it ends (seconds),
    and a worker waiting for a ticket at once; a second stops at once. The worker gets
    SIGTERM too when its parent dies (Linux), so none outlives it. A stop prints nothing:
    the parent says what was saved."""
    import signal
    import sys

    from somlab.stop import StopRequest, after_imports

    _die_with_parent()
    stop = StopRequest()
    state = {"signals": 0, "in_job": False}

    @after_imports  # a signal during `import torch` would abort the process
    def on_term(signum: int, frame: Any) -> None:
        state["signals"] += 1
        if state["signals"] == 1 and stop.request():
            return  # a trainer stops after its current batch
        if state["signals"] == 1 and state["in_job"]:
            stop.set()  # the job ends (or its trainer's first batch does), then the worker
            return
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def progress(flag: bool) -> None:
        state["in_job"] = flag

    try:
        work(profile, storage_url, threads, False, stop=stop, on_job=progress)
    except KeyboardInterrupt:  # Stopped included: the parent reads what was saved
        sys.exit(STOPPED_EXIT)
    except Exception:
        # An interrupt inside a library's call (a storage or store request between two
        # jobs) can surface as that library's own error; once stopped, it is the stop's.
        if state["signals"]:
            sys.exit(STOPPED_EXIT)
        raise


def _die_with_parent() -> None:
    """Asks Linux to send this process SIGTERM when its parent dies (prctl
    PR_SET_PDEATHSIG); elsewhere nothing."""
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        pass
