"""Running the Optuna studies of ``studies/``: each trial is an MLflow run nested under the
study's parent run and tagged with the study and trial number.

A study is a queue. :func:`run_study` enqueues one *ticket* per trial wanted (a WAITING
trial whose user attribute ``somlab.ticket`` holds the trial's settings) and workers take
tickets until none is waiting or running. A worker's storage is queue-only: ``ask()`` never
creates a trial of its own, so however many workers race for the last ticket the study ends
with exactly the requested number of finished (COMPLETE or PRUNED) trials, and no ticket is
run to a finish twice. Parameters are sampled when a ticket starts (TPE, informed by the
trials finished so far); a study with a ``GRID`` puts the grid points on its tickets instead.

A worker that dies mid-trial leaves its trial RUNNING. On a database storage Optuna's
heartbeat fails it once it has been silent for the grace period; on a journal file a worker
finds the dead process of this host by its pid. Either way a retry ticket with the same
parameters is queued (Optuna's ``RetryHeartbeatStaleTrialCallback``, which records the
lineage) and continues the dead attempt's MLflow run from its last checkpoint.

Default storage: a local journal file (safe for several processes on one machine); a
PostgreSQL URL lets workers on many machines share a study. Pruning on intermediate reports
(median pruner). Running the same command again continues the study.
"""

from __future__ import annotations

import copy
import importlib
import itertools
import uuid
import warnings
from dataclasses import asdict, dataclass, field
from typing import Any

from somlab import queue
from somlab.config import RunConfig, apply_overrides, on_threads
from somlab.outbox import ServerAway
from somlab.queue import default_storage, open_storage

TICKET = "somlab.ticket"
"""User attribute of every queued trial: the ticket's id and the trial's settings."""


@dataclass(frozen=True)
class TrialSettings:
    """What one ticket asks for; empty fields take the study module's defaults."""

    game: str | None = None
    model: str | None = None
    episodes: int | None = None
    """Episodes per trial."""
    seed: int = 0
    overrides: dict[str, Any] | list[str] = field(default_factory=dict)
    """Config overrides for every trial, under those the trial samples: typed values, or
    ``["section.field=value", ...]`` as ``--set`` gives them."""

    @classmethod
    def from_ticket(cls, ticket: dict[str, Any]) -> TrialSettings:
        return cls(**{k: v for k, v in ticket.items() if k != "id"})


STUDY_DEFAULTS: dict[str, Any] = {
    "GAME": "coin",
    "OPPONENT": "",
    "EPISODES": 20_000,
    "METRIC": "train/reward",
    "DIRECTION": "maximize",
    "base_overrides": {"train.log_every": 2_000},
}
"""What a study module of ``studies/`` leaves out (see ``studies/__init__.py``)."""


def load_module(name: str):
    """The study module ``studies.<name>``, with :data:`STUDY_DEFAULTS` where it sets none."""
    from studies import NAMES

    if name not in NAMES:
        raise ValueError(f"unknown study {name!r}; choose one of {', '.join(NAMES)}")
    module = importlib.import_module(f"studies.{name}")
    for key, value in STUDY_DEFAULTS.items():
        if not hasattr(module, key):
            setattr(module, key, copy.deepcopy(value))  # no module shares a default's dict
    return module


def trial_config(module, settings: TrialSettings, sampled: dict[str, Any]) -> RunConfig:
    """The run config of a trial: the module's base, the ticket's settings, then the
    trial's sampled overrides."""
    base = RunConfig(
        game=settings.game or module.GAME,
        model=settings.model or module.MODEL,
        opponent=module.OPPONENT,
        seed=settings.seed,
        episodes=settings.episodes or module.EPISODES,
    )
    config = apply_overrides(base, module.base_overrides)
    return apply_overrides(apply_overrides(config, settings.overrides), sampled)


def _parent_run(study_name: str, game: str) -> str:
    """The MLflow parent run of a study (created once, found again on re-runs)."""
    from mlflow.tracking import MlflowClient

    from somlab import tracking

    exp = tracking.experiment_id(game)
    found = MlflowClient().search_runs(
        [exp],
        f"tags.`somlab.type` = 'study' and tags.`somlab.study` = '{study_name}'",
        max_results=1,
    )
    if found:
        return found[0].info.run_id
    run = tracking.create_run(
        exp,
        f"study-{study_name}",
        {
            "somlab.type": "study",
            "somlab.study": study_name,
            "git_commit": tracking.git_commit(),
            tracking.NOTE_TAG: f"Optuna study {study_name} on {game}: each trial is a "
            "child run below it; optuna-dashboard (make dashboard) shows the study.",
        },
    )
    return run.info.run_id


# ----------------------------------------------------------------------------- the queue


def _tickets(study, states) -> list:
    """The study's queued trials (those with a ticket) in ``states``."""
    return queue.tickets(study, states, TICKET)


def _grid_points(study, grid: dict[str, list], n: int) -> list[tuple[dict[str, Any], int]]:
    """The next ``n`` points of ``grid``, least-covered first, each with the seed of its next
    repetition (a point is run once per seed, never twice with one)."""
    from optuna.trial import TrialState

    names = sorted(grid)
    grid_values = itertools.product(*(grid[k] for k in names))
    points = [dict(zip(names, values, strict=True)) for values in grid_values]
    covered = [0] * len(points)
    live = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.WAITING, TrialState.RUNNING)
    for t in _tickets(study, live):
        params = t.params or t.system_attrs.get("fixed_params", {})
        if params in points:
            covered[points.index(params)] += 1
    chosen = []
    for _ in range(n):
        i = covered.index(min(covered))
        chosen.append((points[i], covered[i]))
        covered[i] += 1
    return chosen


def queue_trials(study, module, settings: TrialSettings, trials: int) -> None:
    """Enqueues tickets so that ``trials`` more trials finish than have finished now
    (tickets already waiting or running count towards them)."""
    from optuna.trial import TrialState

    pending = len(_tickets(study, (TrialState.WAITING, TrialState.RUNNING)))
    new = max(0, trials - pending)
    if hasattr(module, "GRID"):
        jobs = _grid_points(study, module.GRID, new)
    else:
        jobs = [({}, settings.seed)] * new
    for params, seed in jobs:
        ticket = {"id": uuid.uuid4().hex, **asdict(settings), "seed": seed}
        study.enqueue_trial(params, user_attrs={TICKET: ticket})


def retry_stale(study, trial) -> None:
    """Queues a retry of a ticket whose worker died or was interrupted
    (:func:`somlab.queue.retry`); the storage's ``on_stale`` callback."""
    queue.retry(study, trial, TICKET)


# ----------------------------------------------------------------------------- the worker


def _resume_point(study, frozen) -> tuple[RunConfig, tuple[str, dict[str, Any]]] | None:
    """For a retry: the config and ``(run_id, checkpoint)`` of the attempt before it, whose
    MLflow run it continues. None for a first attempt, or when the attempt died before its
    first checkpoint (its run is then marked FAILED and the retry starts afresh)."""
    from mlflow.tracking import MlflowClient
    from optuna.storages import RetryHeartbeatStaleTrialCallback

    from somlab import tracking

    history = RetryHeartbeatStaleTrialCallback.retry_history(frozen)
    if not history:
        return None
    previous = {t.number: t for t in study.get_trials(deepcopy=False)}[history[-1]]
    run_id = previous.user_attrs.get("run_id")
    if run_id is None:
        return None
    try:
        config, state = tracking.load_checkpoint(run_id)
    except tracking.RunNotFound:
        MlflowClient().set_terminated(run_id, "FAILED")
        return None
    return config, (run_id, state)


def _objective(study, module, parent: str, stop=None, threads: int | None = None):
    import mlflow
    import optuna

    from somlab.runs import train_run

    def objective(trial: optuna.Trial) -> float:
        frozen = queue.stored(study, trial)
        queue.mark_worker(trial)
        settings = TrialSettings.from_ticket(frozen.user_attrs[TICKET])
        sampled = module.space(trial)
        resume = _resume_point(study, frozen)
        config = resume[0] if resume else trial_config(module, settings, sampled)
        config = on_threads(config, threads)
        trial.set_user_attr("overrides", sampled)
        trial.set_user_attr("config", config.to_dict())
        tags = {
            "mlflow.parentRunId": parent,
            "somlab.study": study.study_name,
            "somlab.trial": str(trial.number),
        }

        def on_start(run_id: str) -> None:
            trial.set_user_attr("run_id", run_id)
            if resume:  # the continued run now belongs to this trial
                mlflow.set_tag("somlab.trial", str(trial.number))

        try:
            run_id, metrics = train_run(
                config,
                extra_tags=tags,
                on_log=_reporter(trial, module.METRIC),
                run_name=f"{config.run_name}-{study.study_name}-t{trial.number}",
                resume=resume[1] if resume else None,
                on_start=on_start,
                stop=stop,
            )
        except (KeyboardInterrupt, ServerAway):  # checkpointed: a retry continues it
            retry_stale(study, queue.stored(study, trial))
            raise
        return _value(module, run_id, metrics)

    return objective


def _reporter(trial, metric: str):
    """``on_log`` for a trial: reports ``metric`` at every log point and prunes."""
    import optuna

    def report(metrics: dict[str, float], step: int) -> None:
        if metric in metrics:
            trial.report(metrics[metric], step)
            if trial.should_prune():
                raise optuna.TrialPruned()

    return report


def _value(module, run_id: str, metrics: dict[str, float]) -> float:
    """A trial's value: the module's metric at the run's last log point (read back from
    MLflow when a retry found its run already trained to the end)."""
    from somlab import tracking

    if module.METRIC in metrics:
        return metrics[module.METRIC]
    return tracking.get_run(run_id).data.metrics[module.METRIC]


def _sampler():
    import optuna

    return optuna.samplers.TPESampler()


def _pruner(prune: bool = True):
    """The median pruner; none for a study queued with ``prune=False`` (every trial then
    runs its whole budget)."""
    import optuna

    if not prune:
        return optuna.pruners.NopPruner()
    return optuna.pruners.MedianPruner(n_startup_trials=4, n_warmup_steps=1)


def work(
    study_name: str,
    storage_url: str,
    threads: int | None = None,
    heartbeat_interval: int = 60,
    grace_period: int = 180,
    stop: Any = None,
) -> int:
    """One worker: runs the study's queued trials until none is waiting or running (it
    waits for other workers' trials, which may die and be retried). Returns how many trials
    it finished. Any number of workers, on any machines sharing the storage, may run.
    ``stop`` (the CLI's :class:`~somlab.stop.StopRequest`) stops a trial's training after its
    current batch, checkpointed; the trial is queued again."""
    import optuna

    queue.use_threads(threads)  # the runs' own train.threads win inside each run
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    storage = open_storage(
        storage_url, heartbeat_interval, grace_period, on_stale=retry_stale, queue_only=True
    )
    attrs = optuna.load_study(study_name=study_name, storage=storage).user_attrs
    module = load_module(attrs["module"])
    study = optuna.load_study(
        study_name=study_name,
        storage=storage,
        sampler=_sampler(),
        pruner=_pruner(attrs.get("prune", True)),
    )
    parent = attrs["mlflow_parent_run"]
    objective = _objective(study, module, parent, stop, threads)
    finished = queue.drain(study, objective, TICKET, "://" in storage_url)
    _finish_parent(parent)  # the queue is empty: whichever worker sees it first closes it
    return finished


def _finish_parent(parent: str) -> None:
    from mlflow.tracking import MlflowClient

    from somlab import tracking

    tracking.setup()
    MlflowClient().set_terminated(parent, "FINISHED")


def run_study(
    name: str,
    trials: int,
    workers: int = 1,
    storage: str | None = None,
    study_name: str | None = None,
    game: str | None = None,
    model: str | None = None,
    episodes: int | None = None,
    overrides: dict[str, Any] | list[str] | None = None,
    heartbeat_interval: int = 60,
    grace_period: int = 180,
    prune: bool = True,
    stop: Any = None,
) -> Any:
    """Runs study ``name`` until ``trials`` more trials have finished than had before
    (creating the study if new), with ``workers`` processes; returns the study. With
    ``workers=0`` it only queues the trials, for workers started elsewhere (``somlab
    worker``).

    ``episodes`` and ``overrides`` set every trial's budget and config; on a database
    storage a trial whose worker is silent for ``grace_period`` seconds (heartbeat every
    ``heartbeat_interval`` s) is failed and retried. ``prune=False`` runs every trial to
    its end (the study remembers it).
    """
    import optuna
    from mlflow.tracking import MlflowClient

    from somlab import tracking

    module = load_module(name)
    settings = TrialSettings(game, model, episodes, overrides=overrides or {})
    from somlab.memory import check_fits

    check_fits(trial_config(module, settings, {}))  # validates before anything is written
    if not 0 < heartbeat_interval < grace_period:
        raise ValueError(
            f"the heartbeat interval ({heartbeat_interval} s) must be > 0 and shorter than "
            f"the grace period ({grace_period} s)"
        )
    tracking.setup()
    storage_url = storage or default_storage()
    study_name = study_name or name
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(
        study_name=study_name,
        storage=open_storage(storage_url),
        load_if_exists=True,
        direction=module.DIRECTION,
    )
    parent = _parent_run(study_name, game or module.GAME)
    study.set_metric_names([module.METRIC])  # optuna-dashboard's name for the value
    study.set_user_attr("module", name)
    study.set_user_attr("mlflow_parent_run", parent)
    study.set_user_attr("prune", prune)
    queue_trials(study, module, settings, trials)
    MlflowClient().update_run(parent, status="RUNNING")
    args = (study_name, storage_url)
    beat = (heartbeat_interval, grace_period)
    if workers == 0:
        return study
    if workers == 1:
        work(*args, None, *beat, stop=stop)
    else:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        procs = [ctx.Process(target=work, args=(*args, None, *beat)) for _ in range(workers)]
        for p in procs:
            p.start()
        for p in procs:
            p.join()
        if any(p.exitcode for p in procs):
            MlflowClient().set_terminated(parent, "FAILED")
            raise RuntimeError("a study worker failed; re-run the same command to continue")
    MlflowClient().set_terminated(parent, "FINISHED")
    return study


def config_from_trial(spec: str, storage: str | None = None) -> RunConfig:
    """``STUDY:N`` -> the config trial N of study STUDY ran with."""
    import optuna

    if ":" not in spec:
        raise ValueError(f"--from-trial expects STUDY:N, got {spec!r}")
    study_name, number = spec.rsplit(":", 1)
    if not number.isdigit():
        raise ValueError(f"--from-trial expects a trial number after ':', got {number!r}")
    try:
        study = optuna.load_study(
            study_name=study_name, storage=open_storage(storage or default_storage())
        )
    except KeyError:
        where = (storage or default_storage()).split("?", 1)[0]
        raise ValueError(f"no study named {study_name!r} in {where}") from None
    trials = {t.number: t for t in study.get_trials(deepcopy=False)}
    if int(number) not in trials or "config" not in trials[int(number)].user_attrs:
        raise ValueError(f"study {study_name!r} has no trial {number} with a config")
    return RunConfig.from_dict(trials[int(number)].user_attrs["config"])
