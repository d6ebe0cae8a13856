"""The tracking store: where it is, opening it once, calling it under somlab's limits.

Embedded default: a SQLite store ``mlflow.db`` and artifacts under ``mlartifacts/`` in the
project folder (``$SOMLAB_HOME``, else the current directory); no server. Any MLflow tracking
URI works through ``MLFLOW_TRACKING_URI``. One experiment per game, each with its
description in the MLflow UI.

Every call somlab makes to the store goes through :func:`store_call`: on a tracking server it
fails fast and an outage is waited out (up to :func:`outage_limit_s`); on a store on this
machine a read-only, full or corrupt store is one line (:class:`StoreError`), not an outage.
The other modules of :mod:`somlab.tracking` stand on this one.
"""

from __future__ import annotations

import errno
import math
import os
import re
from pathlib import Path
from urllib.parse import unquote, urlparse

import mlflow
from mlflow.tracking import MlflowClient

from somlab.outbox import retry_outages

OUTAGE_ENV = "SOMLAB_SERVER_OUTAGE_S"
OUTAGE_DEFAULT_S = 900.0
"""How long a training run keeps training while its tracking server is away (unreachable or
answering 5xx) before it stops: ``$SOMLAB_SERVER_OUTAGE_S`` seconds, else this."""


def outage_limit_s() -> float:
    value = os.environ.get(OUTAGE_ENV, "")
    try:
        limit = float(value) if value else OUTAGE_DEFAULT_S
    except ValueError:
        limit = -1.0
    if not limit > 0:
        raise StoreError(f"{OUTAGE_ENV} must be a number of seconds > 0, got {value!r}")
    return limit


class FailFast:
    """MLflow's client retries a failed request for minutes; while it does, training waits.
    The outbox and :func:`retry_outages` retry instead, so each request fails at once (and
    waits at most 30 s, or the outage limit if shorter, for an answer)."""

    def __enter__(self) -> None:
        timeout = max(1, int(min(30.0, outage_limit_s())))
        self.settings = {
            "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0",
            "MLFLOW_HTTP_REQUEST_TIMEOUT": str(timeout),
        }
        self.before = {k: os.environ.get(k) for k in self.settings}
        os.environ.update(self.settings)

    def __exit__(self, *exc: object) -> None:
        for key, value in self.before.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def fail_fast(call, *args, **kwargs):
    def deliver():
        with FailFast():
            return call(*args, **kwargs)

    return deliver


def is_server(uri: str) -> bool:
    """Whether ``uri`` is a tracking server's (whose outages are waited out), not a store
    on this machine (whose failures are not outages: read-only, full, corrupt)."""
    return uri.startswith(("http://", "https://"))


def store_path(uri: str) -> str:
    """The file or folder a local store ``uri`` names (for messages)."""
    if uri.startswith("sqlite:///"):
        return uri.removeprefix("sqlite:///").split("?", 1)[0]
    return unquote(urlparse(uri).path) if uri.startswith("file:") else uri


_SQLITE_CAUSE = re.compile(r"\((?:sqlite3|sqlalchemy)\.[\w.]+\) ([^\n\[]+)")


def broken_store(err: BaseException, uri: str) -> StoreError | None:
    """A one-line :class:`StoreError` naming the path and the cause when ``err`` says a
    store on this machine cannot be used (a read-only or full SQLite file or artifacts
    folder, a corrupt database); None for any other error. MLflow reports SQLite's
    failures as TEMPORARILY_UNAVAILABLE, which for a local file is no outage to wait out."""
    if is_server(uri):
        return None
    if isinstance(err, OSError) and err.errno is not None:
        path = err.filename or store_path(uri)
        return StoreError(
            f"cannot write the MLflow store at {path}: {err.strerror}; "
            f"{_STORE_ADVICE.get(err.errno, _STORE_ADVICE[0])}"
        )
    text = str(err)
    found = _SQLITE_CAUSE.search(text)
    is_db_error = type(err).__module__.startswith("sqlalchemy") or (
        isinstance(err, mlflow.exceptions.MlflowException)
        and err.error_code == "TEMPORARILY_UNAVAILABLE"
    )
    if not is_db_error:
        return None
    cause = found.group(1).strip() if found else first_line(err)
    advice = _STORE_ADVICE[errno.ENOSPC if "full" in cause else 0]
    return StoreError(f"cannot use the MLflow store {store_path(uri)}: {cause}; {advice}")


_STORE_ADVICE = {
    0: "make it writable, or point SOMLAB_HOME or MLFLOW_TRACKING_URI at another store",
    errno.ENOSPC: "free some space, or point SOMLAB_HOME or MLFLOW_TRACKING_URI elsewhere",
}


def store_call(call, *args, **kwargs):
    """``call(*args, **kwargs)`` on the tracking store, under somlab's limits: on a tracking
    server each request fails fast and outages are retried up to :func:`outage_limit_s`,
    then :class:`~somlab.outbox.ServerAway` (one line); on a store on this machine once,
    a broken store raising :func:`broken_store`'s :class:`StoreError`."""
    uri = tracking_uri()
    if is_server(uri):
        return retry_outages(
            fail_fast(call, *args, **kwargs), outage_limit_s(), what=f"the tracking server {uri}"
        )
    try:
        return call(*args, **kwargs)
    except Exception as err:
        broken = broken_store(err, uri)
        if broken is None:
            raise
        raise broken from None


class RunNotFound(LookupError):
    """The requested MLflow run does not exist or has no somlab checkpoint."""


class StoreError(RuntimeError):
    """The MLflow tracking store cannot be opened (bad URI, unreachable server, no access)."""


def first_line(err: BaseException, limit: int = 200) -> str:
    """An exception as one short line, for one-line error messages."""
    lines = str(err).strip().splitlines()
    text = lines[0] if lines else type(err).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def project_root() -> Path:
    return Path(os.environ.get("SOMLAB_HOME", os.getcwd())).resolve()


_READY: set[str] = set()
_SET_BY_US: set[str] = set()
_STORE_READY = "ready\n"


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
    for name in ("alembic", "alembic.runtime.migration"):
        logging.getLogger(name).setLevel(logging.WARNING)
    # it logs each database error with its traceback before raising it; somlab's one line
    # (StoreError, broken_store) says what failed
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)
    uri = tracking_uri()
    if is_server(uri):
        _bound_client_retries(outage_limit_s())
    if os.environ.get("MLFLOW_TRACKING_URI") != uri:
        _SET_BY_US.add(uri)  # the variable mlflow is about to export is ours, not the user's
    mlflow.set_tracking_uri(uri)
    if uri not in _READY:
        try:
            _open_store(uri)
        except Exception as err:  # whatever MLflow, SQLAlchemy or the OS raise: one line
            raise StoreError(
                f"cannot open the MLflow tracking store {uri!r} ({first_line(err)}); set "
                "MLFLOW_TRACKING_URI to a sqlite:///PATH or http(s):// URL, or unset it"
            ) from None
    _READY.add(uri)
    return uri


def _bound_client_retries(limit_s: float) -> None:
    """MLflow's own retries of a request (for the calls somlab does not wrap in
    :func:`store_call`) within ``limit_s`` in all: backoffs of 1, 2, 4, ... s and a
    request timeout of the limit's share, unless set in the environment already."""
    retries = max(0, int(math.log2(limit_s / 2 + 1)) - 1)
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", str(retries))
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "1")
    timeout = max(1, int(min(120.0, limit_s / (retries + 1))))
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", str(timeout))


def _open_store(uri: str) -> None:
    """Checks the store once, before anything is written. A tracking server's URL must be
    well formed (whether it answers is found on first use: a server that is down is not bad
    input); any other store is opened. A new SQLite store is created under a file lock
    (processes starting together must not race on MLflow's schema migration); the lock file
    then reads "ready", and the others open the store at once."""
    if uri.startswith(("http://", "https://")):
        url = urlparse(uri)
        if not url.hostname or url.port == 0:  # .port raises ValueError if out of range
            raise ValueError("a tracking server URL needs a host (and a port in 1-65535)")
        return
    if uri.startswith("sqlite:///"):
        db = Path(uri.removeprefix("sqlite:///").split("?", 1)[0])
        lock_path = db.with_name(db.name + ".lock")
        if not (db.exists() and lock_path.exists() and lock_path.read_text() == _STORE_READY):
            _create_sqlite_store(uri, db, lock_path)
    MlflowClient(uri).search_experiments(max_results=1)


def _create_sqlite_store(uri: str, db: Path, lock_path: Path) -> None:
    import fcntl

    db.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        lock.seek(0)
        if not (db.exists() and lock.read() == _STORE_READY):  # nobody did while we waited
            MlflowClient(uri).search_experiments(max_results=1)  # creates/migrates the schema
            lock.seek(0)
            lock.truncate()
            lock.write(_STORE_READY)
            lock.flush()
        fcntl.flock(lock, fcntl.LOCK_UN)


NOTE_TAG = "mlflow.note.content"
"""The tag the MLflow UI shows as an experiment's or a run's description."""

EXPERIMENT_NOTES = {
    "coin": "Coin (cooperative): two agents collect coins of three colours; both score the "
    "squares of the coins of each one's hidden colour, minus the square of the third "
    "colour's. Training runs (tag somlab.type=train), their evaluations (eval) and the "
    "parents of Optuna studies (study).",
    "recipe": "Recipe (adversarial): two agents race for a scarce item to craft their hidden "
    "recipes. Pre-training on the variant without overlap (metrics pretrain/*), then the "
    "adversarial game. Training runs, evaluations and study parents.",
    "door": "Door (cooperative): a door opens only while an agent stands on its switch; "
    "both score when either reaches its hidden goal behind a door. A pool of 5 agents, two "
    "per episode. Training runs, evaluations and study parents.",
    "report": "The figures and REPORT.md of a reproduction (somlab reproduce / somlab "
    "figures), one run per profile, tied to its runs by the tag somlab.report_run.",
}
"""Each experiment's description in the MLflow UI."""


def experiment_id(name: str) -> str:
    """The experiment ``name`` (created with artifacts under the project when local, and
    with its description from :data:`EXPERIMENT_NOTES`)."""
    setup()
    client = MlflowClient()
    exp = store_call(client.get_experiment_by_name, name)
    if exp is not None:
        if name in EXPERIMENT_NOTES and NOTE_TAG not in exp.tags:
            store_call(
                client.set_experiment_tag, exp.experiment_id, NOTE_TAG, EXPERIMENT_NOTES[name]
            )
        return exp.experiment_id
    location = None
    if tracking_uri().startswith("sqlite:"):
        location = (project_root() / "mlartifacts" / name).as_uri()
    tags = {NOTE_TAG: EXPERIMENT_NOTES[name]} if name in EXPERIMENT_NOTES else None

    def attempt() -> str:
        try:
            return client.create_experiment(name, artifact_location=location, tags=tags)
        except mlflow.exceptions.MlflowException:
            # made meanwhile by another process, or by this request before its connection
            # broke; else sent again while the server is away (see create_run)
            exp = client.get_experiment_by_name(name)
            if exp is not None:
                return exp.experiment_id
            raise

    return store_call(attempt)


def log_artifacts(run_id: str, folder: Path, artifact_path: str) -> None:
    """Logs the files of ``folder`` to the run ``run_id`` under ``artifact_path``; the run
    may have finished (MLflow's client writes artifacts to a run of any status)."""
    MlflowClient(setup()).log_artifacts(run_id, str(folder), artifact_path)


def get_run(run_id: str):
    """The MLflow run ``run_id``; :class:`RunNotFound` if the store has none."""
    setup()
    try:
        return store_call(MlflowClient().get_run, run_id)
    except mlflow.exceptions.MlflowException:
        where = tracking_uri().split("?", 1)[0]  # not the busy timeout of the SQLite URI
        raise RunNotFound(f"no MLflow run with id {run_id!r} in {where}") from None
