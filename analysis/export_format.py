"""The format of an export of the runs (``somlab export``): its files, and reading them back.

An export is a folder that the analysis can read instead of the MLflow store
(:class:`analysis.source.ExportSource`), so that the paper's figures and REPORT.md can be
redrawn from the repository alone; :mod:`analysis.export` writes it. Its files:

- ``runs.csv.gz``: one row per run: run_id, experiment (the game), status, start_time (ms since
  the epoch, as MLflow stores it), then ``params.*``, ``tags.*`` and ``metrics.*`` (the last
  value of each metric), as :func:`mlflow.search_runs` gives them;
- ``metrics.csv.gz``: run_id, key, step, value: every logged point of every metric of those
  runs, in the order MLflow returns them (by timestamp), so that of two points logged at one
  step the later stays last;
- ``eval_traces.csv.gz``: the ``eval_trace.json`` table of every eval run that has one, with a
  run_id column; list cells (the estimates after each step) as JSON text;
- ``manifest.json``: format and version, date, git commit, the tracking URI read, what was
  selected, counts, each file's size and SHA-256, and each trace table's own columns and
  their kinds (bool, int, float; the stacked CSV mixes tables, and each run's columns are
  read back as they were).

Floats are written as Python's shortest repr and read back bit for bit; params and tags
stay strings (an empty value reads back as an absent one, which the analysis treats alike).
This module holds the names, the manifest's checks and the readers both sides share.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import pandas as pd

from somlab import tracking

FORMAT = "somlab-runs"
FORMAT_VERSION = 2
RUNS_FILE = "runs.csv.gz"
METRICS_FILE = "metrics.csv.gz"
TRACES_FILE = "eval_traces.csv.gz"
MANIFEST_FILE = "manifest.json"
DATA_FILES = (RUNS_FILE, METRICS_FILE, TRACES_FILE)
EXPORT_FILES = (*DATA_FILES, MANIFEST_FILE)
TRACE_TABLE = "eval_trace.json"
RUN_TYPES = ("train", "eval")
STUDY_TAG = "tags.somlab.study"
SELECTION = (
    "FINISHED runs with tag somlab.type = train or eval in the experiments coin, recipe and "
    "door; Optuna trials (tag somlab.study) left out"
)
METRIC_COLUMNS = ["run_id", "key", "step", "value"]
EXACT_FLOATS = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}
"""pandas 3 reads floats back exactly by default; pandas 2 does when asked."""
STRINGS = {"keep_default_na": False, "na_values": [""]}
"""Only an empty cell is missing: a param or tag "NA", "None" or "nan" stays that string."""


class ExportError(ValueError):
    """A folder that is not a readable export, or an export that cannot be written."""


def kind_of(column: pd.Series) -> str:
    """``bool``, ``int``, ``float`` or ``other``: what a trace column is read back as. The
    stacked CSV mixes the tables, so one run's booleans (Coin: no empty cell) and another's
    floats (Recipe, where the NOM slot has none) share a column that reads as text."""
    complete = bool(column.notna().all())  # a nullable bool or int column with NA: not either
    if pd.api.types.is_bool_dtype(column) and complete:
        return "bool"
    if pd.api.types.is_integer_dtype(column) and complete:
        return "int"
    if pd.api.types.is_float_dtype(column):
        return "float"
    return "other"


def file_entry(path: Path) -> dict[str, Any]:
    return {"bytes": path.stat().st_size, "sha256": sha256(path)}


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_manifest(folder: Path) -> dict[str, Any]:
    if not folder.is_dir():
        raise ExportError(f"--runs {folder}: no such folder (make one with `somlab export`)")
    path = folder / MANIFEST_FILE
    if not path.is_file():
        raise ExportError(
            f"--runs {folder} is not a somlab export (no {MANIFEST_FILE}; make one with "
            "`somlab export --out DIR`)"
        )
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ExportError(f"{path} is unreadable ({tracking.first_line(err)})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ExportError(f"{path} is not the manifest of a somlab export (format {FORMAT!r})")
    if manifest.get("version") != FORMAT_VERSION:
        raise ExportError(
            f"{folder} is a somlab export of version {manifest.get('version')!r}; this code "
            f"reads version {FORMAT_VERSION} (export the store again)"
        )
    _check_manifest_types(manifest, path)
    for name in DATA_FILES:
        expected = manifest["files"].get(name, {}).get("sha256")
        if not (folder / name).is_file():
            raise ExportError(f"{folder} lacks {name}; export the store again")
        if expected != sha256(folder / name):
            raise ExportError(
                f"{folder / name} differs from the file its manifest describes (SHA-256); "
                "export the store again"
            )
    return manifest


_MANIFEST_TYPES = {
    "files": (dict, dict),
    "eval_traces": (dict, None),
    "counts": (dict, None),
}
_TRACE_LAYOUT_TYPES = {"json_columns": list, "columns": dict, "kinds": dict}


def _check_manifest_types(manifest: dict[str, Any], path: Path) -> None:
    """A hand-edited manifest whose fields have the wrong types raises :class:`ExportError`
    here, not an AttributeError or a TypeError somewhere later."""

    def wrong(field: str, expected: str) -> ExportError:
        return ExportError(f"{path}: {field} must be {expected}; export the store again")

    for field, (kind, entries) in _MANIFEST_TYPES.items():
        value = manifest.get(field, {})
        if not isinstance(value, kind):
            raise wrong(f'"{field}"', f"an object, not {type(value).__name__}")
        if entries is not None and not all(isinstance(v, entries) for v in value.values()):
            raise wrong(f'each entry of "{field}"', "an object")
    for name, entry in manifest.get("files", {}).items():
        if not isinstance(entry.get("sha256", ""), str):
            raise wrong(f'"files"."{name}"."sha256"', "a string")
    layout = manifest.get("eval_traces", {})
    for field, kind in _TRACE_LAYOUT_TYPES.items():
        if not isinstance(layout.get(field, kind()), kind):
            raise wrong(f'"eval_traces"."{field}"', f"a {kind.__name__}")
    for field in ("columns", "kinds"):
        for run_id, value in layout.get(field, {}).items():
            if not isinstance(value, list if field == "columns" else dict):
                raise wrong(f'"eval_traces"."{field}"."{run_id}"', "a list or object")


def read_runs(path: Path) -> pd.DataFrame:
    runs = pd.read_csv(path, dtype=str, **STRINGS)
    for column in ("run_id", "experiment", "status", "start_time", "tags.somlab.type"):
        if column not in runs:
            raise ExportError(f"{path} lacks the column {column}")
    runs["start_time"] = pd.to_datetime(runs["start_time"].astype("int64"), unit="ms", utc=True)
    for column in runs.columns:
        if column.startswith("metrics."):
            runs[column] = runs[column].astype("float64")
        elif column.startswith(("params.", "tags.")):  # built as mlflow.search_runs builds it
            values = [None if pd.isna(v) else v for v in runs[column]]
            runs[column] = pd.Series(values, index=runs.index)
    return runs


def split_traces(traces: pd.DataFrame, layout: dict[str, Any]) -> dict[str, pd.DataFrame]:
    """``{run_id: its table}`` with the table's own columns and list cells decoded."""
    if traces.empty:
        return {}
    for column in layout.get("json_columns", []):
        traces[column] = traces[column].map(lambda v: json.loads(v) if isinstance(v, str) else v)
    out = {}
    for run_id, rows in traces.groupby("run_id", sort=False):
        columns = layout.get("columns", {}).get(run_id, [c for c in rows if c != "run_id"])
        table = rows[columns].reset_index(drop=True)
        for column, kind in layout.get("kinds", {}).get(run_id, {}).items():
            table[column] = _as_kind(table[column], kind)
        out[str(run_id)] = table
    return out


_BOOLS = {"True": True, "False": False, True: True, False: False}


def _as_kind(column: pd.Series, kind: str) -> pd.Series:
    """A stacked CSV column, for one run's rows, back as the kind it was (:func:`kind_of`)."""
    if kind == "bool":
        values = column.map(_BOOLS)
        if values.isna().any():
            raise ValueError(f"column {column.name!r} holds a value that is not True or False")
        return values.astype(bool)
    if kind == "int":
        return pd.to_numeric(column).astype("int64")
    if kind == "float":
        return pd.to_numeric(column).astype("float64")
    return column
