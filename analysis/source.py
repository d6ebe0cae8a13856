"""Where the analysis reads its runs: the MLflow store, or an export of it kept in the repository.

Figures and report ask three questions of the current :class:`RunSource`: the finished runs of
one game and run type, the metric histories of some runs, and an eval run's trace table.
:class:`MlflowSource` (the default) asks the store through :mod:`somlab.tracking`;
:class:`ExportSource` answers from the folder that :func:`export_runs` (``somlab export``)
writes, so that the paper's figures and REPORT.md can be redrawn from the repository alone:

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

The runs exported are those the analysis can read: the FINISHED train and eval runs of the three
games, Optuna trials (tag ``somlab.study``) left out. Floats are written as Python's shortest
repr and read back bit for bit; params and tags stay strings (an empty value reads back as an
absent one, which the analysis treats alike). Rows and columns are sorted and the gzip headers
carry no date, so exporting an unchanged store again gives the same data files.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import urlparse

import numpy as np
import pandas as pd
from mlflow.exceptions import MlflowException

from somlab import tracking
from somlab.config import GAME_NAMES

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
_GZIP = {"method": "gzip", "mtime": 0}
_EXACT_FLOATS = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}
"""pandas 3 reads floats back exactly by default; pandas 2 does when asked."""
_STRINGS = {"keep_default_na": False, "na_values": [""]}
"""Only an empty cell is missing: a param or tag "NA", "None" or "nan" stays that string."""


class ExportError(ValueError):
    """A folder that is not a readable export, or an export that cannot be written."""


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
        self.manifest = _read_manifest(self.folder)
        try:
            self._runs = _read_runs(self.folder / RUNS_FILE)
            metrics = pd.read_csv(
                self.folder / METRICS_FILE,
                dtype={"run_id": str, "key": str, "step": "int64", "value": "float64"},
                **_STRINGS,
                **_EXACT_FLOATS,
            )
            # read whole, not in chunks: the runs' tables are stacked, so a column holds
            # several runs' kinds (a Coin run's bools beside a Door run's blanks), which
            # _split_traces gives back per run; chunk-wise inference would only warn
            traces = pd.read_csv(
                self.folder / TRACES_FILE,
                dtype={"run_id": str},
                low_memory=False,
                **_STRINGS,
                **_EXACT_FLOATS,
            )
            self._traces = _split_traces(traces, self.manifest.get("eval_traces", {}))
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


# ----------------------------------------------------------------------------- writing


PERSONAL_COLUMNS = (
    "tags.mlflow.user",
    "tags.somlab.host",
    "tags.mlflow.source.name",
    "tags.mlflow.source.git.repoURL",
)
"""Who ran a run and where: a user name, a host name, and the absolute paths of the code
(whose folders name users too). Left out of an export unless asked for (``keep_personal``)."""
PERSONAL_NOTE = (
    "left out: user names, host names and absolute paths (tags mlflow.user, somlab.host, "
    "mlflow.source.name, mlflow.source.git.repoURL, any path-valued param or tag, the "
    "store's folders)"
)


def scrub_runs(runs: pd.DataFrame) -> pd.DataFrame:
    """``runs`` without :data:`PERSONAL_COLUMNS`, and with any other param or tag that holds
    an absolute path (``/...``, ``file:/...``) blanked, which reads back as absent."""
    runs = runs.drop(columns=[c for c in PERSONAL_COLUMNS if c in runs])
    for column in runs.columns:
        if column.startswith(("params.", "tags.")):
            values = runs[column]
            is_path = values.map(lambda v: isinstance(v, str) and v.startswith(("/", "file:/")))
            if is_path.any():
                runs[column] = values.where(~is_path, None)
    return runs


def scrub_uri(uri: str) -> str:
    """A tracking URI without its user, password, host name or folders: the scheme, the
    store's file name or the server's port (``sqlite:///.../mlflow.db``, ``http://...:5000``)."""
    parsed = urlparse(uri)
    if parsed.scheme in ("http", "https"):
        return f"{parsed.scheme}://...{f':{parsed.port}' if parsed.port else ''}"
    name = Path(parsed.path.split("?", 1)[0]).name
    return f"{parsed.scheme}:///.../{name}" if name else f"{parsed.scheme}:///..."


def scrub_export(folder: Path | str) -> dict[str, Any]:
    """Leaves the personal data out of an existing export in place (:func:`scrub_runs`,
    :func:`scrub_uri`), every other cell as it was, and rewrites the manifest's sizes and
    checksums: what the figures and REPORT.md draw from it is unchanged. Each file is
    written beside and renamed over the old one. Returns the new manifest."""
    folder = Path(folder)
    manifest = _read_manifest(folder)
    runs = pd.read_csv(folder / RUNS_FILE, dtype=str, **_STRINGS)
    tmp = folder / f".{RUNS_FILE}.{os.getpid()}.tmp"
    scrub_runs(runs).to_csv(tmp, index=False, compression=_GZIP, lineterminator="\n")
    os.replace(tmp, folder / RUNS_FILE)
    manifest["tracking_uri"] = scrub_uri(manifest["tracking_uri"])
    manifest["personal"] = PERSONAL_NOTE
    manifest["files"] = {name: _file_entry(folder / name) for name in DATA_FILES}
    tmp = folder / f".{MANIFEST_FILE}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, folder / MANIFEST_FILE)
    return manifest


def export_runs(out_dir: Path | str, keep_personal: bool = False) -> dict[str, Any]:
    """Writes the export of the current MLflow store (see the module docstring) to
    ``out_dir`` and returns its manifest.

    ``out_dir`` must be new, an empty folder or an earlier export (which is replaced), in an
    existing writable folder. Everything is read first, then written into a fresh folder
    beside ``out_dir`` and renamed onto it, so a failure leaves ``out_dir`` as it was.
    :class:`ExportError` (one line) for such a folder, for a store that does not exist and
    for one without runs to export; :class:`somlab.tracking.StoreError` for one that cannot
    be opened. User names, host names and absolute paths are left out (:func:`scrub_runs`,
    :func:`scrub_uri`) unless ``keep_personal``."""
    out = Path(out_dir).absolute()
    _check_target(out)
    source = MlflowSource()
    uri = tracking.tracking_uri()
    _check_store_exists(uri)
    runs = _collect_runs(source)
    if runs.empty:
        raise ExportError(
            f"the MLflow store {_public_uri(uri)} has no finished train or eval runs of "
            f"{', '.join(GAME_NAMES)}: nothing to export (set MLFLOW_TRACKING_URI or SOMLAB_HOME)"
        )
    metrics = _collect_metrics(source, runs)
    traces, columns, kinds = _collect_traces(source, runs)
    if not keep_personal:
        runs = scrub_runs(runs)
    json_columns = sorted(c for c in traces.columns if _holds_lists(traces[c]))
    for column in json_columns:
        traces[column] = traces[column].map(_to_json)

    _sweep_leftovers(out)
    tmp = out.with_name(f".{out.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")
    try:
        tmp.mkdir()
        for frame, name in ((runs, RUNS_FILE), (metrics, METRICS_FILE), (traces, TRACES_FILE)):
            frame.to_csv(tmp / name, index=False, compression=_GZIP, lineterminator="\n")
        shown = uri if keep_personal else scrub_uri(uri)
        manifest = _manifest(tmp, shown, runs, metrics, traces)
        manifest["personal"] = "kept" if keep_personal else PERSONAL_NOTE
        manifest["eval_traces"] = {
            "json_columns": json_columns,
            "columns": columns,
            "kinds": kinds,
        }
        (tmp / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2) + "\n")
        _replace(tmp, out)
    except OSError as err:  # a full disk, a folder that refuses new entries
        shutil.rmtree(tmp, ignore_errors=True)
        raise ExportError(
            f"cannot write the export in {out.parent} ({tracking.first_line(err)})"
        ) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _manifest(
    folder: Path, uri: str, runs: pd.DataFrame, metrics: pd.DataFrame, traces: pd.DataFrame
) -> dict[str, Any]:
    run_type = runs["tags.somlab.type"]
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "exported_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "git_commit": tracking.git_commit(),
        "tracking_uri": _public_uri(uri),
        "selection": SELECTION,
        "counts": {
            "runs": {
                game: {
                    t: int(((runs["experiment"] == game) & (run_type == t)).sum())
                    for t in RUN_TYPES
                }
                for game in GAME_NAMES
            },
            "metric_series": len(metrics[["run_id", "key"]].drop_duplicates()),
            "metric_points": len(metrics),
            "eval_traces": traces["run_id"].nunique(),
            "eval_trace_rows": len(traces),
        },
        "files": {name: _file_entry(folder / name) for name in DATA_FILES},
    }


def _check_target(out: Path) -> None:
    if not out.parent.is_dir():
        raise ExportError(f"--out {out}: {out.parent} is not an existing folder; create it first")
    if not os.access(out.parent, os.W_OK):
        raise ExportError(f"--out {out}: cannot write in {out.parent}")
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out} is a file; give a new folder or an earlier export")
    if out.is_dir():
        names = {p.name for p in out.iterdir()}
        if names and not (MANIFEST_FILE in names and names <= set(EXPORT_FILES)):
            raise ExportError(
                f"--out {out} holds files that are not a somlab export; give a new or empty "
                "folder, or an earlier export to replace"
            )


def _check_store_exists(uri: str) -> None:
    """A SQLite store must already exist: reading one that does not would create it."""
    if uri.startswith("sqlite:///"):
        db = Path(uri.removeprefix("sqlite:///").split("?", 1)[0])
        if not db.is_file():
            raise ExportError(
                f"no MLflow store at {db} (set MLFLOW_TRACKING_URI or SOMLAB_HOME to the "
                "store to export)"
            )


def _collect_runs(source: MlflowSource) -> pd.DataFrame:
    frames = []
    for game in GAME_NAMES:
        for run_type in RUN_TYPES:
            frame = source.finished_runs(game, run_type)
            if frame.empty:
                continue
            if STUDY_TAG in frame:
                frame = frame[frame[STUDY_TAG].fillna("").astype(str) == ""]
            frames.append(frame.assign(experiment=game))
    if not frames:
        return pd.DataFrame()
    runs = pd.concat(frames, ignore_index=True)
    runs["start_time"] = runs["start_time"].dt.as_unit("ms").astype("int64")
    runs = runs.sort_values(["experiment", "tags.somlab.type", "start_time", "run_id"])

    def group(prefix: str) -> list[str]:
        return sorted(c for c in runs.columns if c.startswith(prefix))

    columns = ["run_id", "experiment", "status", "start_time"]
    columns += group("params.") + group("tags.") + group("metrics.")
    return runs[columns].reset_index(drop=True)


def _collect_metrics(source: MlflowSource, runs: pd.DataFrame) -> pd.DataFrame:
    """Every point of every metric the runs of each frame report (a key whose last value is
    NaN shows as NaN there, so each run is asked for all the keys of its game and type)."""
    parts = []
    for _, rows in runs.groupby(["experiment", "tags.somlab.type"], sort=False):
        reported = rows.dropna(axis="columns", how="all")
        keys = sorted(c.removeprefix("metrics.") for c in reported if c.startswith("metrics."))
        if keys:
            parts.append(source.metric_history(list(rows["run_id"]), keys))
    if not parts:
        return pd.DataFrame(columns=METRIC_COLUMNS)
    metrics = pd.concat(parts, ignore_index=True)[METRIC_COLUMNS]
    return metrics.astype({"step": "int64", "value": "float64"})


def _collect_traces(
    source: MlflowSource, runs: pd.DataFrame
) -> tuple[pd.DataFrame, dict[str, list[str]], dict[str, dict[str, str]]]:
    """The eval runs' trace tables stacked, each one's own columns (in its order) and
    their kinds (:func:`_kind`)."""
    tables, columns, kinds = [], {}, {}
    for run_id in runs.loc[runs["tags.somlab.type"] == "eval", "run_id"]:
        table = source.eval_trace(run_id)
        if table is None or table.empty:
            continue
        columns[run_id] = [str(c) for c in table.columns]
        kinds[run_id] = {str(c): _kind(table[c]) for c in table.columns}
        tables.append(table.assign(run_id=run_id))
    if not tables:
        return pd.DataFrame(columns=["run_id"]), {}, {}
    stacked = pd.concat(tables, ignore_index=True)
    return stacked[["run_id", *[c for c in stacked.columns if c != "run_id"]]], columns, kinds


def _kind(column: pd.Series) -> str:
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


def _holds_lists(column: pd.Series) -> bool:
    return column.map(lambda v: isinstance(v, list | tuple | dict)).any()


def _to_json(value: Any) -> Any:
    if isinstance(value, list | tuple | dict):
        return json.dumps(value, separators=(",", ":"))
    return value


def _file_entry(path: Path) -> dict[str, Any]:
    return {"bytes": path.stat().st_size, "sha256": _sha256(path)}


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _public_uri(uri: str) -> str:
    """The URI without a user name or password (the manifest is committed)."""
    parsed = urlparse(uri)
    if parsed.username or parsed.password:
        host = parsed.hostname or ""
        netloc = f"{host}:{parsed.port}" if parsed.port else host
        return parsed._replace(netloc=netloc).geturl()
    return uri


def _sweep_leftovers(out: Path) -> None:
    """Removes what a killed export of ``out`` left beside it: its half-written
    ``.<out>.<pid>-<hex>.tmp`` folder (or an older ``.<out>.<hex>.tmp``) once that process is
    gone, and an earlier export moved aside (``.old``) once ``out`` is in place again. Not
    another live export's folder."""
    for leftover in out.parent.glob(f".{out.name}.*.tmp"):
        writer = leftover.name.removeprefix(f".{out.name}.").removesuffix(".tmp")
        pid, sep, _ = writer.partition("-")
        if sep and pid.isdigit() and int(pid) != os.getpid() and _pid_alive(int(pid)):
            continue
        shutil.rmtree(leftover, ignore_errors=True)
    if out.is_dir():
        for old in out.parent.glob(f".{out.name}.*.old"):
            shutil.rmtree(old, ignore_errors=True)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's
        return True
    return True


def _replace(tmp: Path, out: Path) -> None:
    """Renames ``tmp`` onto ``out``; an earlier export there is moved aside first and
    removed once the new one is in place."""
    if not out.exists():
        os.rename(tmp, out)
        return
    old = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.old")
    os.rename(out, old)
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


# ----------------------------------------------------------------------------- reading


def _read_manifest(folder: Path) -> dict[str, Any]:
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
        if expected != _sha256(folder / name):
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


def _read_runs(path: Path) -> pd.DataFrame:
    runs = pd.read_csv(path, dtype=str, **_STRINGS)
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


def _split_traces(traces: pd.DataFrame, layout: dict[str, Any]) -> dict[str, pd.DataFrame]:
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
    """A stacked CSV column, for one run's rows, back as the kind it was (:func:`_kind`)."""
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
