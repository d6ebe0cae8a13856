"""Everything that talks to MLflow: the store, runs, liveness, checkpoints, reading back, rates.

The one place somlab talks to MLflow (``from somlab import tracking``; the analysis may import
this package and nothing else of somlab but its config). Its public names are listed here;
each lives in the module of its concern:

- :mod:`~somlab.tracking.store`: where the store is (``$SOMLAB_HOME/mlflow.db`` or
  ``MLFLOW_TRACKING_URI``), opening it once (:func:`setup`), every call under somlab's
  limits (:func:`~somlab.tracking.store.store_call`), the experiments, one-line errors;
- :mod:`~somlab.tracking.training_run`: one run as somlab writes it (:class:`TrainingRun`,
  :func:`create_run`), its tags, note and budget;
- :mod:`~somlab.tracking.liveness`: a run's owner and heartbeat, stale runs, one writer per
  run (:func:`claim_run`);
- :mod:`~somlab.tracking.checkpoints`: checkpoints written atomically, read back and
  checked, and a trained run's networks (:func:`load_run`);
- :mod:`~somlab.tracking.queries`: runs as a frame, metric histories, tables;
- :mod:`~somlab.tracking.rates`: a training run's episodes per second from its points.

Run names are ``<model>-s<seed>`` (``RunConfig.run_name``). torch is imported only where a
checkpoint is written or read: processes that only log or read runs (analysis, many workers
starting at once) skip its import time.
"""

from __future__ import annotations

from somlab.tracking.checkpoints import (
    CHECKPOINT_KEYS,
    CHECKPOINT_PATH,
    CONFIG_PATH,
    SHIPPED_KEY,
    DiskFull,
    LoadedRun,
    load_checkpoint,
    load_run,
    local_artifact_dir,
    log_shipped_networks,
    read_agents_file,
    save_atomically,
)
from somlab.tracking.liveness import (
    CLAIM_PREFIX,
    FAILURE_TAG,
    HEARTBEAT_TAG,
    STALE_AFTER_S,
    RunBusy,
    claim_run,
    end_stale_runs,
    owner_description,
    owner_tags,
    run_liveness,
)
from somlab.tracking.queries import last_steps, load_table, metric_history, runs_frame
from somlab.tracking.rates import (
    INTERVAL_RATE_KEY,
    WALL_KEY,
    interval_rate_curve,
    interval_rates,
    training_rate,
)
from somlab.tracking.store import (
    EXPERIMENT_NOTES,
    NOTE_TAG,
    RunNotFound,
    StoreError,
    experiment_id,
    first_line,
    get_run,
    log_artifacts,
    outage_limit_s,
    project_root,
    setup,
    tracking_uri,
)
from somlab.tracking.training_run import (
    BUDGET_TAG,
    TrainingRun,
    create_run,
    git_commit,
    run_budget,
)

__all__ = [
    "BUDGET_TAG",
    "CHECKPOINT_KEYS",
    "CHECKPOINT_PATH",
    "CLAIM_PREFIX",
    "CONFIG_PATH",
    "EXPERIMENT_NOTES",
    "FAILURE_TAG",
    "HEARTBEAT_TAG",
    "INTERVAL_RATE_KEY",
    "NOTE_TAG",
    "SHIPPED_KEY",
    "STALE_AFTER_S",
    "WALL_KEY",
    "DiskFull",
    "LoadedRun",
    "RunBusy",
    "RunNotFound",
    "StoreError",
    "TrainingRun",
    "claim_run",
    "log_shipped_networks",
    "read_agents_file",
    "create_run",
    "end_stale_runs",
    "experiment_id",
    "first_line",
    "get_run",
    "git_commit",
    "interval_rate_curve",
    "interval_rates",
    "last_steps",
    "load_checkpoint",
    "load_run",
    "load_table",
    "local_artifact_dir",
    "log_artifacts",
    "metric_history",
    "outage_limit_s",
    "owner_description",
    "owner_tags",
    "project_root",
    "run_budget",
    "run_liveness",
    "runs_frame",
    "save_atomically",
    "setup",
    "tracking_uri",
    "training_rate",
]
