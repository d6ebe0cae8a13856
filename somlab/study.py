"""Running the Optuna studies of ``studies/``: each trial is an MLflow run nested under the
study's parent run and tagged with the study and trial number.

Default storage: a local journal file (safe for several processes on one machine); a
PostgreSQL URL lets workers on many machines share a study. Pruning on intermediate reports
(median pruner). Running the same command again continues the study.
"""

from __future__ import annotations

import importlib
import os
from typing import Any

from somlab.config import RunConfig, apply_overrides
from somlab.reproduce import open_storage


def load_module(name: str):
    from studies import NAMES

    if name not in NAMES:
        raise ValueError(f"unknown study {name!r}; choose one of {', '.join(NAMES)}")
    return importlib.import_module(f"studies.{name}")


def trial_config(
    module,
    overrides: dict[str, Any],
    game: str | None,
    model: str | None,
    episodes: int | None,
    seed: int = 0,
) -> RunConfig:
    base = RunConfig(
        game=game or module.GAME,
        model=model or module.MODEL,
        opponent=getattr(module, "OPPONENT", ""),
        seed=seed,
        episodes=episodes or module.EPISODES,
    )
    return apply_overrides(base, {**module.base_overrides, **overrides})


def default_storage() -> str:
    from somlab.tracking import project_root

    return str(project_root() / "optuna.journal")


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
    run = MlflowClient().create_run(
        exp,
        run_name=f"study-{study_name}",
        tags={
            "somlab.type": "study",
            "somlab.study": study_name,
            "git_commit": tracking.git_commit(),
        },
    )
    return run.info.run_id


def _worker(
    name: str,
    study_name: str,
    storage_url: str,
    target: int,
    game: str | None,
    model: str | None,
    episodes: int | None,
    parent: str,
    threads: int,
) -> None:
    import optuna
    import torch
    from optuna.trial import TrialState

    from somlab.runs import train_run

    if threads:
        torch.set_num_threads(threads)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    module = load_module(name)
    study = optuna.load_study(
        study_name=study_name,
        storage=open_storage(storage_url),
        sampler=_sampler(module),
        pruner=_pruner(),
    )

    def objective(trial: optuna.Trial) -> float:
        overrides = module.space(trial)
        config = trial_config(module, overrides, game, model, episodes)
        trial.set_user_attr("overrides", overrides)
        trial.set_user_attr("config", config.to_dict())

        def report(metrics: dict[str, float], step: int) -> None:
            if module.METRIC in metrics:
                trial.report(metrics[module.METRIC], step)
                if trial.should_prune():
                    raise optuna.TrialPruned()

        tags = {
            "mlflow.parentRunId": parent,
            "somlab.study": study_name,
            "somlab.trial": str(trial.number),
        }
        run_id, metrics = train_run(
            config,
            extra_tags=tags,
            on_log=report,
            run_name=f"{config.run_name}-{study_name}-t{trial.number}",
        )
        trial.set_user_attr("run_id", run_id)
        return metrics[module.METRIC]

    states = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING)
    study.optimize(
        objective,
        n_trials=target,
        callbacks=[optuna.study.MaxTrialsCallback(target, states=states)],
    )


def _sampler(module):
    import optuna

    return module.sampler() if hasattr(module, "sampler") else optuna.samplers.TPESampler()


def _pruner():
    import optuna

    return optuna.pruners.MedianPruner(n_startup_trials=4, n_warmup_steps=1)


def run_study(
    name: str,
    trials: int,
    workers: int = 1,
    storage: str | None = None,
    study_name: str | None = None,
    game: str | None = None,
    model: str | None = None,
    episodes: int | None = None,
) -> Any:
    """Adds ``trials`` finished trials to the study (creating it if new)."""
    import optuna
    from optuna.trial import TrialState

    from somlab import tracking

    module = load_module(name)
    tracking.setup()
    storage_url = storage or default_storage()
    study_name = study_name or name
    trial_config(module, {}, game, model, episodes)  # validates before anything is written
    study = optuna.create_study(
        study_name=study_name,
        storage=open_storage(storage_url),
        load_if_exists=True,
        direction=module.DIRECTION,
        sampler=_sampler(module),
        pruner=_pruner(),
    )
    study.set_user_attr("module", name)
    done = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))
    target = done + trials
    parent = _parent_run(study_name, game or module.GAME)
    from mlflow.tracking import MlflowClient

    MlflowClient().update_run(parent, status="RUNNING")
    args = (name, study_name, storage_url, target, game, model, episodes, parent)
    if workers <= 1:
        _worker(*args, 0)
    else:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        threads = max(1, (os.cpu_count() or 1) // workers)
        procs = [ctx.Process(target=_worker, args=(*args, threads)) for _ in range(workers)]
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
        raise ValueError(f"no study named {study_name!r} in the storage") from None
    trials = {t.number: t for t in study.get_trials(deepcopy=False)}
    if int(number) not in trials or "config" not in trials[int(number)].user_attrs:
        raise ValueError(f"study {study_name!r} has no trial {number} with a config")
    return RunConfig.from_dict(trials[int(number)].user_attrs["config"])
