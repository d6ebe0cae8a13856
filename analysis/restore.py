"""Reading an export back into an MLflow store (``somlab import``): the inverse of
:mod:`analysis.export`.

An export keeps what the figures read: every finished run's params, tags and metric points,
and the evaluations' trace tables. :func:`import_runs` writes them into the current store
(``MLFLOW_TRACKING_URI``, else ``$SOMLAB_HOME/mlflow.db``) as FINISHED runs, so that the MLflow
UI shows a committed reproduction and a reproduction that lost its machine continues on
another from what was committed (``somlab import`` also marks the imported jobs finished in
the protocol's queue). What comes back:

- each run in its game's experiment, with its start time, name, params and tags, and the tag
  ``somlab.imported_from`` holding its id in the store it was exported from (MLflow gives
  the new run its own id); an evaluation's source (param ``eval.source_run``, tag
  ``somlab.source_run``) names the imported run;
- every metric point at its step, in the export's order (timestamps from the run's start,
  1 ms apart, keep that order: of two points at one step the later stays last), so that
  exporting the store again gives the same points;
- an evaluation's ``eval_trace.json`` table, as ``mlflow.log_table`` writes it;
- the networks of the runs whose agents file (``somlab save-agents``) is given: they play
  (``somlab eval``, ``replay``, the protocol's evaluations) and cannot train on
  (:func:`somlab.tracking.log_shipped_networks`).

A run imported once is not imported again (its ``somlab.imported_from`` is in the store);
``skip`` leaves out others (the protocol's jobs that the queue already has).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from analysis.export_format import RUN_TYPES, TRACE_TABLE, ExportError
from analysis.source import ExportSource
from somlab import tracking
from somlab.config import GAME_NAMES, ConfigError

IMPORTED_TAG = "somlab.imported_from"
"""Tag of an imported run: its id in the store the export was made from."""
_BATCH = 900  # MLflow takes at most 1000 metrics, params and tags in one log_batch


@dataclass(frozen=True)
class ImportedRun:
    """One run written by :func:`import_runs`."""

    old_id: str  # its id in the export
    run_id: str  # its id in this store
    game: str
    run_type: str  # "train" | "eval"
    job: str  # the protocol's job key (tag somlab.job), "" if none
    profile: str  # tag somlab.profile, "" if none
    episodes: int  # a training run's budget (params.episodes); an eval's source's budget
    networks: bool = False  # whether an agents file gave it its networks


@dataclass
class Imported:
    """What :func:`import_runs` did."""

    runs: list[ImportedRun] = field(default_factory=list)
    already: int = 0  # runs imported before (their somlab.imported_from is in the store)
    skipped: list[str] = field(default_factory=list)  # the export's ids ``skip`` left out
    unmatched_agents: list[str] = field(default_factory=list)  # agents files of no run here


def import_runs(
    folder: Path | str,
    agents: list[Path] | None = None,
    skip: Callable[[pd.Series], bool] | None = None,
) -> Imported:
    """Writes the runs of the export in ``folder`` into the current store (see the module
    docstring). ``agents``: agents files (``somlab save-agents``) whose source run is among
    the imported (matched by its exported id); each gives that run its networks.
    ``skip(row)``, given a run's row of ``runs.csv.gz``, leaves that run out.
    :class:`ExportError` (one line) for a folder that is not a readable export or an agents
    file that is not one, before anything is written; :class:`somlab.tracking.StoreError`
    for a store that cannot be opened."""
    source = ExportSource(folder)
    shipped = _agents_by_source(agents or [])
    done = _imported_before()
    result = Imported()
    new_ids: dict[str, str] = dict(done)
    budgets: dict[str, int] = {}
    frames = [
        (game, run_type, source.finished_runs(game, run_type))
        for run_type in RUN_TYPES  # training runs first: an evaluation names its source
        for game in GAME_NAMES
    ]
    for _, _, rows in frames:
        for _, row in rows.iterrows():
            budgets[row["run_id"]] = _int(row.get("params.episodes"))
    for game, run_type, rows in frames:
        for _, row in rows.iterrows():
            old = row["run_id"]
            if old in done:
                result.already += 1
                continue
            if skip is not None and skip(row):
                result.skipped.append(old)
                continue
            run_id = _write_run(source, game, row, new_ids)
            new_ids[old] = run_id
            networks = old in shipped
            if networks:
                path, contents = shipped[old]
                tracking.log_shipped_networks(run_id, contents, path.name)
            if run_type == "eval":
                episodes = budgets.get(_text(row.get("params.eval.source_run")), 0)
            else:
                episodes = budgets[old]
            result.runs.append(
                ImportedRun(
                    old,
                    run_id,
                    game,
                    run_type,
                    _text(row.get("tags.somlab.job")),
                    _text(row.get("tags.somlab.profile")),
                    episodes,
                    networks,
                )
            )
    result.unmatched_agents = sorted(
        str(path) for old, (path, _) in shipped.items() if old not in new_ids
    )
    return result


def _agents_by_source(paths: list[Path]) -> dict[str, tuple[Path, dict[str, Any]]]:
    """``{source run id: (file, its contents)}`` of the agents files, each read once
    (:func:`somlab.tracking.read_agents_file`), before anything is written."""
    found: dict[str, tuple[Path, dict[str, Any]]] = {}
    for path in paths:
        try:
            shipped = tracking.read_agents_file(Path(path))
        except ConfigError as err:
            raise ExportError(str(err)) from None
        found[str(shipped["source_run"])] = (Path(path), shipped)
    return found


def _imported_before() -> dict[str, str]:
    """``{exported id: id here}`` of the runs already imported into the store."""
    found: dict[str, str] = {}
    for game in GAME_NAMES:
        frame = tracking.runs_frame(
            game, run_type=None, status=None, extra_filter=f"tags.`{IMPORTED_TAG}` != ''"
        )
        if len(frame) and f"tags.{IMPORTED_TAG}" in frame:
            found.update(zip(frame[f"tags.{IMPORTED_TAG}"], frame["run_id"], strict=True))
    return found


def _write_run(source: ExportSource, game: str, row: pd.Series, new_ids: dict[str, str]) -> str:
    from mlflow.entities import Metric, Param
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking.setup())
    start_ms = int(row["start_time"].value // 1_000_000)
    params, tags = {}, {IMPORTED_TAG: row["run_id"]}
    for column, value in row.items():
        if value is None or (isinstance(value, float) and pd.isna(value)):
            continue
        if column.startswith("params."):
            params[column.removeprefix("params.")] = str(value)
        elif column.startswith("tags."):
            tags[column.removeprefix("tags.")] = str(value)
    for links in (params, tags):  # an evaluation names its source by its id here
        for key in ("eval.source_run", "somlab.source_run"):
            if links.get(key) in new_ids:
                links[key] = new_ids[links[key]]
    name = tags.pop("mlflow.runName", None)
    run = client.create_run(
        tracking.experiment_id(game),
        start_time=start_ms,
        tags=tags,
        run_name=name,
    )
    run_id = run.info.run_id
    keys = sorted(c.removeprefix("metrics.") for c in row.index if c.startswith("metrics."))
    points = source.metric_history([row["run_id"]], keys)
    metrics = [
        Metric(key, float(value), start_ms + i, int(step))
        for i, (key, step, value) in enumerate(
            zip(points["key"], points["step"], points["value"], strict=True)
        )
    ]
    entries: list = [Param(k, v) for k, v in sorted(params.items())] + metrics
    for at in range(0, len(entries), _BATCH):
        part = entries[at : at + _BATCH]
        client.log_batch(
            run_id,
            metrics=[e for e in part if isinstance(e, Metric)],
            params=[e for e in part if isinstance(e, Param)],
        )
    table = source.eval_trace(row["run_id"])
    if table is not None:  # as the evaluation logged it (TrainingRun.log_table)
        client.log_table(run_id, table, TRACE_TABLE)
    end_ms = start_ms + len(metrics)
    wall = [p for p in zip(points["key"], points["value"], strict=True) if p[0] == "perf/wall_s"]
    if wall:
        end_ms = max(end_ms, start_ms + int(1000 * wall[-1][1]))
    client.set_terminated(run_id, "FINISHED", end_ms)
    return run_id


def _text(value) -> str:
    return "" if value is None or (isinstance(value, float) and pd.isna(value)) else str(value)


def _int(value) -> int:
    text = _text(value)
    return int(float(text)) if text else 0
