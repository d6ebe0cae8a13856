"""Writing an export of the runs (``somlab export``), with the personal data left out.

:func:`export_runs` reads the FINISHED train and eval runs of the three games from the
store (Optuna trials, tag ``somlab.study``, left out) and writes them in the format of
:mod:`analysis.export_format`: everything is read first, then written into a fresh folder
beside the target and renamed onto it, so a failure leaves the target as it was. Rows and
columns are sorted and the gzip headers carry no date, so exporting an unchanged store again
gives the same data files. User names, host names and absolute paths are left out
(:func:`scrub_runs`, :func:`scrub_uri`; :func:`scrub_export` for an existing export).
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import pandas as pd

from analysis.export_format import (
    DATA_FILES,
    EXPORT_FILES,
    FORMAT,
    FORMAT_VERSION,
    MANIFEST_FILE,
    METRIC_COLUMNS,
    METRICS_FILE,
    RUN_TYPES,
    RUNS_FILE,
    SELECTION,
    STRINGS,
    STUDY_TAG,
    TRACES_FILE,
    ExportError,
    file_entry,
    kind_of,
    read_manifest,
)
from analysis.source import MlflowSource
from somlab import tracking
from somlab.config import GAME_NAMES

_GZIP = {"method": "gzip", "mtime": 0}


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
    manifest = read_manifest(folder)
    runs = pd.read_csv(folder / RUNS_FILE, dtype=str, **STRINGS)
    tmp = folder / f".{RUNS_FILE}.{os.getpid()}.tmp"
    scrub_runs(runs).to_csv(tmp, index=False, compression=_GZIP, lineterminator="\n")
    os.replace(tmp, folder / RUNS_FILE)
    manifest["tracking_uri"] = scrub_uri(manifest["tracking_uri"])
    manifest["personal"] = PERSONAL_NOTE
    manifest["files"] = {name: file_entry(folder / name) for name in DATA_FILES}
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
        "files": {name: file_entry(folder / name) for name in DATA_FILES},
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
    their kinds (:func:`kind_of`)."""
    tables, columns, kinds = [], {}, {}
    for run_id in runs.loc[runs["tags.somlab.type"] == "eval", "run_id"]:
        table = source.eval_trace(run_id)
        if table is None or table.empty:
            continue
        columns[run_id] = [str(c) for c in table.columns]
        kinds[run_id] = {str(c): kind_of(table[c]) for c in table.columns}
        tables.append(table.assign(run_id=run_id))
    if not tables:
        return pd.DataFrame(columns=["run_id"]), {}, {}
    stacked = pd.concat(tables, ignore_index=True)
    return stacked[["run_id", *[c for c in stacked.columns if c != "run_id"]]], columns, kinds


def _holds_lists(column: pd.Series) -> bool:
    return column.map(lambda v: isinstance(v, list | tuple | dict)).any()


def _to_json(value: Any) -> Any:
    if isinstance(value, list | tuple | dict):
        return json.dumps(value, separators=(",", ":"))
    return value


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
