"""Everything that talks to MLflow: the store, runs, params, metrics, artifacts, loading.

Embedded default: a SQLite store ``mlflow.db`` and artifacts under ``mlartifacts/`` in the
project folder (``$SOMLAB_HOME``, else the current directory); no server. Any MLflow tracking
URI works through ``MLFLOW_TRACKING_URI``. One experiment per game; run name
``<model>-s<seed>``; tags game, model, seed, git commit, run type.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mlflow
import torch
from mlflow.tracking import MlflowClient

from somlab.config import SCRIPTED_MODELS, RunConfig

CHECKPOINT_PATH = "checkpoints/latest.pt"
SCRIPTED_NAMES = {name for names in SCRIPTED_MODELS.values() for name in names}
CONFIG_PATH = "config.json"


class RunNotFound(LookupError):
    """The requested MLflow run does not exist or has no somlab checkpoint."""


def project_root() -> Path:
    return Path(os.environ.get("SOMLAB_HOME", os.getcwd())).resolve()


_READY: set[str] = set()
_SET_BY_US: set[str] = set()


def tracking_uri() -> str:
    """``MLFLOW_TRACKING_URI``, else the project's SQLite store. The busy timeout lets many
    processes write one SQLite file without "database is locked"."""
    default = f"sqlite:///{project_root() / 'mlflow.db'}?timeout=60"
    user = os.environ.get("MLFLOW_TRACKING_URI")
    # mlflow.set_tracking_uri exports the variable itself: only a value we did not set is
    # the user's choice (so SOMLAB_HOME keeps working after setup()).
    if user and user not in _SET_BY_US:
        return user
    return default


def setup() -> str:
    """Points MLflow at the configured store and returns its URI.

    A new SQLite store is created once, under a file lock, so that several processes
    starting together do not race on MLflow's schema migration.
    """
    import logging

    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    for name in ("mlflow.store.db.utils", "alembic", "alembic.runtime.migration"):
        logging.getLogger(name).setLevel(logging.WARNING)
    uri = tracking_uri()
    if os.environ.get("MLFLOW_TRACKING_URI") != uri:
        _SET_BY_US.add(uri)  # the variable mlflow is about to export is ours, not the user's
    mlflow.set_tracking_uri(uri)
    if uri not in _READY and uri.startswith("sqlite:///"):
        import fcntl

        db = Path(uri.removeprefix("sqlite:///").split("?", 1)[0])
        db.parent.mkdir(parents=True, exist_ok=True)
        with open(db.with_name(db.name + ".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            MlflowClient(uri).search_experiments(max_results=1)  # creates/migrates the schema
            fcntl.flock(lock, fcntl.LOCK_UN)
    _READY.add(uri)
    return uri


def experiment_id(name: str) -> str:
    """The experiment ``name`` (created with artifacts under the project when local)."""
    setup()
    client = MlflowClient()
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    location = None
    if tracking_uri().startswith("sqlite:"):
        location = (project_root() / "mlartifacts" / name).as_uri()
    try:
        return client.create_experiment(name, artifact_location=location)
    except mlflow.exceptions.MlflowException:  # created meanwhile by another process
        exp = client.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).resolve().parent,
            timeout=5,
        )
        commit = out.stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parent,
        ).stdout.strip()
        return (commit + ("-dirty" if dirty else "")) if commit else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class TrainingRun:
    """An active MLflow run of somlab: params, metrics, config and checkpoint artifacts."""

    def __init__(
        self,
        config: RunConfig,
        run_type: str = "train",
        extra_tags: dict[str, str] | None = None,
        run_name: str | None = None,
        nested: bool = False,
        resume_run_id: str | None = None,
    ) -> None:
        self.config = config
        if resume_run_id is not None:  # continue the same run: params and config are there
            self.run = mlflow.start_run(run_id=resume_run_id)
            self.run_id = resume_run_id
            return
        exp = experiment_id(config.game)
        tags = {
            "game": config.game,
            "model": config.model,
            "opponent": config.opponent_model,
            "seed": str(config.seed),
            "git_commit": git_commit(),
            "somlab.type": run_type,
        }
        tags.update(extra_tags or {})
        self.run = mlflow.start_run(
            experiment_id=exp, run_name=run_name or config.run_name, tags=tags, nested=nested
        )
        self.run_id = self.run.info.run_id
        mlflow.log_params(config.flat())
        mlflow.log_text(config.to_json(), CONFIG_PATH)

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        clean = {k: float(v) for k, v in metrics.items() if v == v}  # drop NaN
        mlflow.log_metrics(clean, step=int(step))

    def log_checkpoint(self, state: dict[str, Any]) -> None:
        state = dict(state, run_id=self.run_id)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "latest.pt"
            torch.save(state, path)
            mlflow.log_artifact(str(path), artifact_path="checkpoints")

    def log_table(self, rows: list[dict[str, Any]], name: str) -> None:
        import pandas as pd

        mlflow.log_table(pd.DataFrame(rows), artifact_file=name)

    def log_dict(self, data: dict[str, Any], name: str) -> None:
        mlflow.log_dict(data, name)

    def end(self, status: str = "FINISHED") -> None:
        mlflow.end_run(status=status)


@dataclass
class LoadedRun:
    """A trained run read back: its id, config and networks (CPU unless told)."""

    run_id: str
    config: RunConfig
    agents: list
    info: Any


def get_run(run_id: str):
    setup()
    try:
        return MlflowClient().get_run(run_id)
    except mlflow.exceptions.MlflowException:
        raise RunNotFound(f"no MLflow run with id {run_id!r} in {tracking_uri()}") from None


def load_checkpoint(run_id: str, device: str = "cpu") -> tuple[RunConfig, dict[str, Any]]:
    """A learned run's config and its latest checkpoint (loaded with ``weights_only=True``)."""
    run = get_run(run_id)
    if run.data.params.get("model", "") not in ("som", "tog", "nom", "ipp", "spp"):
        model = run.data.params.get("model", "?")
        what = "a scripted player's run" if model in SCRIPTED_NAMES else "not a training run"
        raise RunNotFound(f"run {run_id} is {what} (model={model!r}); it has no networks")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            cfg_path = mlflow.artifacts.download_artifacts(
                run_id=run_id, artifact_path=CONFIG_PATH, dst_path=tmp
            )
            config = RunConfig.from_dict(json.loads(Path(cfg_path).read_text()))
            ckpt_path = mlflow.artifacts.download_artifacts(
                run_id=run_id, artifact_path=CHECKPOINT_PATH, dst_path=tmp
            )
            data = Path(ckpt_path).read_bytes()
        state = torch.load(io.BytesIO(data), map_location=device, weights_only=True)
    except (OSError, RuntimeError, mlflow.exceptions.MlflowException) as err:
        raise RunNotFound(
            f"run {run_id} has no readable somlab config/checkpoint ({err})"
        ) from None
    config.train.device = device
    return config, state


def load_run(run_id: str, device: str = "cpu") -> LoadedRun:
    """The config and trained networks of ``run_id``."""
    from somlab.train import load_agents

    config, state = load_checkpoint(run_id, device)
    return LoadedRun(run_id, config, load_agents(state, config), get_run(run_id).info)


# ----------------------------------------------------------------------------- reading back


def runs_frame(
    experiment: str,
    run_type: str | None = "train",
    status: str | None = "FINISHED",
    extra_filter: str = "",
):
    """The runs of an experiment (a game, or e.g. "bench") as a pandas DataFrame.

    Columns: ``run_id``, ``run_name``, ``status``, ``params.*``, ``tags.*``, ``metrics.*``
    (last values), as :func:`mlflow.search_runs` gives them. Empty frame when none.
    """
    import pandas as pd

    setup()
    exp = MlflowClient().get_experiment_by_name(experiment)
    if exp is None:
        return pd.DataFrame()
    clauses = []
    if run_type:
        clauses.append(f"tags.`somlab.type` = '{run_type}'")
    if status:
        clauses.append(f"attributes.status = '{status}'")
    if extra_filter:
        clauses.append(extra_filter)
    frame = mlflow.search_runs(
        experiment_ids=[exp.experiment_id], filter_string=" and ".join(clauses), max_results=50_000
    )
    if "tags.mlflow.runName" in frame:
        frame["run_name"] = frame["tags.mlflow.runName"]
    return frame


def last_steps(run_id: str) -> dict[str, int]:
    """The last logged step of every metric of a run."""
    client = MlflowClient()
    run = client.get_run(run_id)
    return {
        key: max(m.step for m in client.get_metric_history(run_id, key)) for key in run.data.metrics
    }


def metric_history(run_ids: list[str], keys: list[str]):
    """Long-format metric histories: DataFrame(run_id, key, step, value)."""
    import pandas as pd

    setup()
    client = MlflowClient()
    rows = []
    for run_id in run_ids:
        for key in keys:
            for m in client.get_metric_history(run_id, key):
                rows.append((run_id, key, m.step, m.value))
    return pd.DataFrame(rows, columns=["run_id", "key", "step", "value"])


def load_table(run_id: str, name: str = "eval_trace.json"):
    """A table artifact (as logged by :meth:`TrainingRun.log_table`) as a DataFrame."""
    run = get_run(run_id)
    return MlflowClient().load_table(run.info.experiment_id, name, run_ids=[run_id])
