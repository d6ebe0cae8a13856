"""One training or evaluation run as an MLflow run: the piece the CLI, the studies and the
reproduction protocol all call, so each kind of run is logged the same way.

Whatever can be checked is checked before the MLflow run is created or resumed: a config
the trainer cannot be built from, or a checkpoint that does not fit it, raises
:class:`~somlab.config.ConfigError` and writes nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from somlab import tracking
from somlab.config import ConfigError, RunConfig, apply_overrides
from somlab.outbox import ServerAway
from somlab.stop import Stopped, StopRequest

if TYPE_CHECKING:
    from somlab.train import Trainer


def start_bar(progress: Any, total: int, done: int) -> None:
    """Sets a tqdm bar (or the CLI's lazy wrapper of one) to ``total`` episodes with ``done``
    of them behind it: a run continued from its checkpoint shows where it stands (2.12M of
    3M), not 0, and its rate and ETA count only the episodes this process trains."""
    progress.reset(total=total)
    if done:
        bar = getattr(progress, "bar", None) or progress  # the CLI's Progress holds one
        bar.n = bar.last_print_n = bar.initial = done
        bar.refresh()


def train_run(
    config: RunConfig,
    progress: Any = None,
    extra_tags: dict[str, str] | None = None,
    on_log: Callable[[dict[str, float], int], None] | None = None,
    run_name: str | None = None,
    resume: tuple[str, dict[str, Any]] | None = None,
    on_start: Callable[[str], None] | None = None,
    stop: StopRequest | None = None,
) -> tuple[str, dict[str, float]]:
    """Trains ``config`` (or plays its scripted player) in a new MLflow run.

    ``on_log(metrics, episodes)`` sees every logged point (Optuna reports and prunes
    through it: an exception it raises ends the run as KILLED and propagates).
    ``resume=(run_id, checkpoint)`` continues that MLflow run from its checkpoint.
    ``on_start(run_id)`` is called once the MLflow run exists, before training (a study
    records the run id on its trial there, so a retried trial can resume the run).
    ``stop`` (the CLI's, set by its signal handler) stops training after the current
    batch: the run is checkpointed there, ends KILLED, and KeyboardInterrupt propagates.
    A NaN/inf loss ends the run FAILED, tagged ``somlab.failure``, with its last good
    checkpoint kept, and raises FloatingPointError. A tracking server away for longer than
    :func:`~somlab.tracking.outage_limit_s` stops the run at a batch boundary with a local
    checkpoint, and raises :class:`~somlab.outbox.ServerAway` saying how to resume.
    Returns ``(run_id, last metrics)``.
    """
    run: tracking.TrainingRun | None = None  # created once the trainer is built
    logged_until: dict[str, int] = {}

    def log(metrics: dict[str, float], step: int) -> None:
        metrics = {k: v for k, v in metrics.items() if logged_until.get(k, -1) < step}
        run.log_metrics(metrics, step)
        if on_log is not None:
            on_log(metrics, step)

    def checkpoint(state: dict[str, Any]) -> None:
        run.log_checkpoint(state)

    trainer = None
    if not config.is_scripted:
        trainer = build_trainer(config, resume, log, checkpoint, progress, stop)
    run = tracking.TrainingRun(
        config,
        extra_tags=extra_tags,
        run_name=run_name,
        resume_run_id=resume[0] if resume else None,
    )
    # After a crash the run may hold points logged after its last checkpoint; the resumed
    # run recomputes them exactly, so they are not logged twice (steps strictly increase).
    logged_until.update(tracking.last_steps(resume[0]) if resume else {})

    status = "FAILED"
    away: ServerAway | None = None
    try:
        if on_start is not None:
            on_start(run.run_id)
        if progress is not None:
            if trainer is None:
                progress.reset(total=config.episodes)
            else:
                start_bar(progress, trainer.total_episodes(), sum(trainer.episodes_done.values()))
        metrics = _run_scripted(config, log, progress) if trainer is None else trainer.run()
        status = "FINISHED"
    except KeyboardInterrupt:  # SIGINT, or SIGTERM through the CLI's handler
        status = "KILLED"
        if trainer is not None:
            run.log_checkpoint(trainer.state_dict())
        raise
    except ServerAway as err:
        if trainer is not None:
            tracking.save_atomically(trainer.state_dict(), run.local_checkpoint)
        away = ServerAway(
            f"{err}; run {run.run_id} stopped, its latest checkpoint kept at "
            f"{run.local_checkpoint}. Once the server is back, `somlab train --resume "
            f"{run.run_id}` continues it from the last checkpoint the server holds"
        )
        raise away from None
    except (FloatingPointError, tracking.DiskFull) as err:  # the last good checkpoint stays
        status = "FAILED"
        import mlflow

        try:
            mlflow.set_tag(tracking.FAILURE_TAG, str(err))
        except Exception:  # a store on the full disk too: the run still ends FAILED if it can
            pass
        raise
    except Exception as err:  # a pruned Optuna trial is stopped, not failed
        status = "KILLED" if type(err).__name__ == "TrialPruned" else "FAILED"
        raise
    finally:
        if away is None:
            _end(run, status)
        else:
            run.abandon()
    return run.run_id, metrics


def _end(run: tracking.TrainingRun, status: str) -> None:
    """Ends ``run``; a server that stays away while the last points wait leaves it to a
    resume, which recomputes them from the last checkpoint the server holds."""
    try:
        run.end(status)
    except ServerAway as err:
        run.abandon()
        raise ServerAway(
            f"{err}; run {run.run_id} ended {status} here, its latest checkpoint kept at "
            f"{run.local_checkpoint}. Once the server is back, `somlab train --resume "
            f"{run.run_id}` delivers what is missing from the last checkpoint the server holds"
        ) from None


def build_trainer(
    config: RunConfig,
    resume: tuple[str, dict[str, Any]] | None,
    log: Callable[[dict[str, float], int], None],
    checkpoint: Callable[[dict[str, Any]], None],
    progress: Any = None,
    stop: StopRequest | None = None,
) -> Trainer:
    """The :class:`~somlab.train.Trainer` of ``config``, continued from ``resume``'s
    checkpoint if given. Raises ConfigError (one line) when the config's estimated memory
    exceeds what the machine has (:func:`somlab.memory.check_fits`), torch refuses it (an
    Adam beta outside [0, 1), a seed too large for a generator) or the checkpoint does not
    fit it; no MLflow run exists yet then."""
    from somlab.memory import check_fits
    from somlab.train import Trainer

    check_fits(config)  # before a network is allocated: one line, not an OOM kill
    if resume is not None and tracking.SHIPPED_KEY in resume[1]:
        shipped = resume[1][tracking.SHIPPED_KEY]
        raise ConfigError(
            f"cannot train run {resume[0]} on: its networks came from the agents file "
            f"{shipped['file']} ({shipped['dtype']} weights, no optimiser state); they play "
            "(somlab eval, replay) but do not train"
        )
    try:
        trainer = Trainer(config, log=log, checkpoint=checkpoint, progress=progress, stop=stop)
        if resume is not None:
            trainer.load_state_dict(resume[1])
    except (ValueError, RuntimeError, KeyError, TypeError, IndexError) as err:
        source = f"the checkpoint of run {resume[0]}" if resume else "this config"
        raise ConfigError(
            f"cannot train {config.run_name} from {source}: {tracking.first_line(err)}"
        ) from err
    return trainer


def _run_scripted(
    config: RunConfig, log: Callable[[dict[str, float], int], None], progress: Any
) -> dict[str, float]:
    """A scripted player's run: :func:`somlab.games.scripted.run_scripted` on the config's
    game, batches of at most ``config.episodes``."""
    from somlab.factories import build_game, make_generator
    from somlab.games.scripted import run_scripted

    generator = make_generator(config)
    game = build_game(config, generator, batch_size=min(config.batch_size, config.episodes))
    return run_scripted(config, game, generator, log, progress)


def played_agents(run: str) -> tracking.LoadedRun:
    """The config and networks to play: of a file written by ``somlab save-agents`` (no
    MLflow store is opened; the LoadedRun's id is the file's source run), or of the MLflow
    run ``run``."""
    from pathlib import Path

    if not Path(run).is_file():
        return tracking.load_run(run)
    from somlab.evaluate import load_agents_file

    config, agents, source_run = load_agents_file(Path(run))
    return tracking.LoadedRun(source_run, config, agents, None)


def on_backend(config: RunConfig, backend: str | None) -> RunConfig:
    """``config`` played by ``backend`` (``somlab eval/replay --backend``: an execution
    setting, the numbers are the same); None leaves the run's own."""
    return config if backend is None else apply_overrides(config, {"train.backend": backend})


def eval_run(
    source_run_id: str,
    episodes: int,
    seed: int | None = None,
    progress: Any = None,
    extra_tags: dict[str, str] | None = None,
    backend: str | None = None,
) -> tuple[str, dict[str, float]]:
    """Plays ``episodes`` with a trained run's networks and logs an eval run (metrics and the
    per-episode trace ``eval_trace.json``). Returns ``(eval_run_id, metrics)``. ``backend``
    plays them on another backend than the run's ``train.backend`` (the same numbers).

    A source without readable networks raises :class:`~somlab.tracking.RunNotFound` and a
    bad seed ConfigError, both before the eval run is created. Interrupted (SIGINT, or
    SIGTERM through the CLI's handler), the eval run ends KILLED and
    :class:`~somlab.stop.Stopped` says so (an evaluation has no checkpoint)."""
    import mlflow

    from somlab.evaluate import eval_config, eval_seed, evaluate

    loaded = tracking.load_run(source_run_id)
    config = on_backend(loaded.config, backend)
    seed = eval_seed(config, seed)
    eval_config(config, seed)  # checked before the run exists
    tags = {"somlab.source_run": source_run_id, **(extra_tags or {})}
    tracking.end_stale_runs(  # an earlier evaluation of it whose process was killed
        config.game,
        f"tags.`somlab.type` = 'eval' and tags.`somlab.source_run` = '{source_run_id}'",
        "its process died before the evaluation ended; a later evaluation ended it",
    )
    run = tracking.TrainingRun(
        config, run_type="eval", extra_tags=tags, run_name=f"{config.run_name}-eval"
    )
    status = "FAILED"
    try:
        mlflow.log_params(
            {"eval.episodes": episodes, "eval.seed": seed, "eval.source_run": source_run_id}
        )
        if progress is not None:
            progress.reset(total=episodes)
        metrics, trace = evaluate(config, loaded.agents, episodes, seed, progress)
        run.log_metrics(metrics, step=episodes)
        run.log_table(trace, "eval_trace.json")
        status = "FINISHED"
    except KeyboardInterrupt:  # SIGINT, or SIGTERM through the CLI's handler
        status = "KILLED"
        raise Stopped(
            f"stopped: the evaluation run {run.run_id} was marked KILLED; nothing to resume, "
            f"run it again (somlab eval {source_run_id})"
        ) from None
    finally:
        run.end(status)
    return run.run_id, metrics
