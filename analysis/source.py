"""Where the analysis reads its runs: the MLflow store, or an export of it kept in the repository.

Figures and report ask three questions of the current :class:`RunSource`: the finished runs of
one game and run type, the metric histories of some runs, and an eval run's trace table.
:class:`MlflowSource` (the default) asks the store through :mod:`somlab.tracking`;
:class:`ExportSource` answers from the folder that :func:`analysis.export.export_runs`
(``somlab export``) writes, in the format of :mod:`analysis.export_format`. The current
source is :func:`current_source`, changed within a block by :func:`use_source`.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Protocol

import numpy as np
import pandas as pd
from mlflow.exceptions import MlflowException

from analysis.export_format import (
    EXACT_FLOATS,
    METRIC_COLUMNS,
    METRICS_FILE,
    RUNS_FILE,
    STRINGS,
    TRACE_TABLE,
    TRACES_FILE,
    ExportError,
    read_manifest,
    read_runs,
    split_traces,
)
from somlab import tracking


class RunSource(Protocol):
    """What the analysis reads about runs. All three answer as :mod:`somlab.tracking` does."""

    @property
    def key(self) -> str:
        """Names the data this source reads, for :func:`analysis.runs.snapshot`'s cache."""

    def finished_runs(self, game: str, run_type: str) -> pd.DataFrame:
        """FINISHED runs of ``game`` with tag ``somlab.type`` = ``run_type``, as
        :func:`somlab.tracking.runs_frame` gives them (an empty frame when there are none)."""

    def metric_history(self, run_ids: list[str], keys: list[str]) -> pd.DataFrame:
        """Long format (run_id, key, step, value), as :func:`somlab.tracking.metric_history`."""

    def eval_trace(self, run_id: str) -> pd.DataFrame | None:
        """The run's ``eval_trace.json`` table; None when it has none or it cannot be read."""


class MlflowSource:
    """The store :mod:`somlab.tracking` points at (``MLFLOW_TRACKING_URI``, else
    ``$SOMLAB_HOME/mlflow.db``), read afresh at every call."""

    @property
    def key(self) -> str:
        return f"mlflow:{tracking.tracking_uri()}"

    def finished_runs(self, game: str, run_type: str) -> pd.DataFrame:
        return tracking.runs_frame(game, run_type=run_type, status="FINISHED")

    def metric_history(self, run_ids: list[str], keys: list[str]) -> pd.DataFrame:
        return tracking.metric_history(run_ids, keys)

    def eval_trace(self, run_id: str) -> pd.DataFrame | None:
        try:
            return tracking.load_table(run_id, TRACE_TABLE)
        except (LookupError, OSError, ValueError, MlflowException):
            return None  # a run without a readable table counts as having none


class ExportSource:
    """A folder written by :func:`export_runs`, read whole when opened; :class:`ExportError`
    (one line) when it is not a complete export of this format."""

    def __init__(self, folder: Path | str) -> None:
        self.folder = Path(folder)
        self.manifest = read_manifest(self.folder)
        try:
            self._runs = read_runs(self.folder / RUNS_FILE)
            metrics = pd.read_csv(
                self.folder / METRICS_FILE,
                dtype={"run_id": str, "key": str, "step": "int64", "value": "float64"},
                **STRINGS,
                **EXACT_FLOATS,
            )
            # read whole, not in chunks: the runs' tables are stacked, so a column holds
            # several runs' kinds (a Coin run's bools beside a Door run's blanks), which
            # split_traces gives back per run; chunk-wise inference would only warn
            traces = pd.read_csv(
                self.folder / TRACES_FILE,
                dtype={"run_id": str},
                low_memory=False,
                **STRINGS,
                **EXACT_FLOATS,
            )
            self._traces = split_traces(traces, self.manifest.get("eval_traces", {}))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:  # gzip,
            # CSV, dtype and kind errors, and a manifest layout that does not fit the files
            raise ExportError(
                f"{self.folder} is not a readable somlab export ({tracking.first_line(err)})"
            ) from None
        if list(metrics.columns) != METRIC_COLUMNS:
            raise ExportError(f"{self.folder / METRICS_FILE} lacks the columns {METRIC_COLUMNS}")
        self._metrics = metrics
        self._rows_of = metrics.groupby(["run_id", "key"], sort=False).indices

    @property
    def key(self) -> str:
        return f"export:{self.folder.resolve()}"

    def finished_runs(self, game: str, run_type: str) -> pd.DataFrame:
        runs = self._runs
        rows = runs[
            (runs["experiment"] == game)
            & (runs["status"] == "FINISHED")
            & (runs["tags.somlab.type"] == run_type)
        ]
        if rows.empty:
            return pd.DataFrame()
        # as mlflow.search_runs: a column exists only where some run of the answer has it
        rows = rows.dropna(axis="columns", how="all").drop(columns="experiment")
        rows = rows.reset_index(drop=True)
        if "tags.mlflow.runName" in rows:
            rows["run_name"] = rows["tags.mlflow.runName"]
        return rows

    def metric_history(self, run_ids: list[str], keys: list[str]) -> pd.DataFrame:
        rows = [self._rows_of[(r, k)] for r in run_ids for k in keys if (r, k) in self._rows_of]
        if not rows:
            return pd.DataFrame(columns=METRIC_COLUMNS)
        return self._metrics.iloc[np.concatenate(rows)].reset_index(drop=True)

    def eval_trace(self, run_id: str) -> pd.DataFrame | None:
        table = self._traces.get(run_id)
        return None if table is None else table.copy()


# ----------------------------------------------------------------------------- the current one

_CURRENT: RunSource = MlflowSource()


def current_source() -> RunSource:
    """The source the analysis reads now (:class:`MlflowSource` unless :func:`use_source`)."""
    return _CURRENT


@contextmanager
def use_source(source: RunSource) -> Iterator[RunSource]:
    """Within this block the analysis reads its runs from ``source``."""
    global _CURRENT
    outer = _CURRENT
    _CURRENT = source
    try:
        yield source
    finally:
        _CURRENT = outer
