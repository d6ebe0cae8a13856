"""Reading runs back from the store: runs as a frame, metric histories, tables, last steps.

What the analysis, the reproduction's queue and the ETA ask of logged runs; each reads the
store that :func:`~somlab.tracking.store.setup` points at.
"""

from __future__ import annotations

import mlflow
from mlflow.tracking import MlflowClient

from somlab.tracking.store import get_run, setup, store_call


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
    run = store_call(client.get_run, run_id)
    return {
        key: max(m.step for m in store_call(client.get_metric_history, run_id, key))
        for key in run.data.metrics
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
