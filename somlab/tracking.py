"""Everything that talks to MLflow: the store, runs, params, metrics, artifacts, loading.

Embedded default: a SQLite store ``mlflow.db`` and artifacts under ``mlartifacts/`` in the
project folder (``$SOMLAB_HOME``, else the current directory); no server. Any MLflow tracking
URI works through ``MLFLOW_TRACKING_URI``. One experiment per game; run name
``<model>-s<seed>``; tags game, model, seed, git commit, run type, and the run's owner
(host, process, heartbeat) so that a run left RUNNING by a dead process is known as stale.

torch is imported only where a checkpoint is written or read: processes that only log or
read runs (analysis, many workers starting at once) skip its import time.
"""

from __future__ import annotations

import errno
import io
import json
import math
import os
import re
import shutil
import socket
import subprocess
import tempfile
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlparse

import mlflow
from mlflow.entities import Metric, RunTag
from mlflow.tracking import MlflowClient
from mlflow.tracking.context import registry as context_registry

from somlab.config import LEARNED_MODELS, SCRIPTED_MODELS, RunConfig
from somlab.outbox import Outbox, retry_outages

CHECKPOINT_PATH = "checkpoints/latest.pt"
SCRIPTED_NAMES = {name for names in SCRIPTED_MODELS.values() for name in names}
CONFIG_PATH = "config.json"
CHECKPOINT_KEYS = {
    "config",
    "agent_kinds",
    "agents",
    "optimizers",
    "episodes_done",
    "generator_state",
    "torch_rng_state",
    "run_id",
}
HEARTBEAT_TAG = "somlab.heartbeat"
FAILURE_TAG = "somlab.failure"
BUDGET_TAG = "somlab.episodes"
"""The training budget of a run that was extended past the ``episodes`` it was created with
(``somlab train --resume RUN --episodes N``): MLflow's params cannot change, so the budget it
trains to now is this tag (:func:`run_budget`), and its config.json artifact is rewritten."""
"""Why a FAILED run failed, in one line."""
STALE_AFTER_S = 3600.0
"""A RUNNING run owned by another host (whose process cannot be asked) counts as stale once
its heartbeat, renewed at every logged point, is older than this."""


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


class _FailFast:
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


def _fail_fast(call, *args, **kwargs):
    def deliver():
        with _FailFast():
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
            _fail_fast(call, *args, **kwargs), outage_limit_s(), what=f"the tracking server {uri}"
        )
    try:
        return call(*args, **kwargs)
    except Exception as err:
        broken = broken_store(err, uri)
        if broken is None:
            raise
        raise broken from None


CREATION_TAG = "somlab.creation"
"""A fresh id on each run that :func:`create_run` makes, to find it again after a broken
connection."""


def create_run(
    experiment: str,
    run_name: str | None,
    tags: dict[str, str],
    client: MlflowClient | None = None,
) -> Any:
    """A new run in ``experiment``, made exactly once, even when the connection to a tracking
    server breaks after the server made it.

    MLflow does not send a CreateRun again once the request may have reached the server,
    since a second one would make a second run: a connection reset (as a server closing an
    idle keep-alive connection just as the request goes out) fails the caller at once. Here
    the run carries a fresh :data:`CREATION_TAG`; after an outage the server is asked for a
    run with that tag, and the request is sent again only if there is none. Gives up, with
    the last error, after :func:`outage_limit_s`, like a training run.
    """
    client = client or MlflowClient()
    creation = uuid.uuid4().hex
    tags = {**tags, CREATION_TAG: creation}
    sent = False

    def attempt() -> Any:
        nonlocal sent
        if sent:
            found = client.search_runs(
                [experiment], f"tags.`{CREATION_TAG}` = '{creation}'", max_results=1
            )
            if found:
                return found[0]
        sent = True
        return client.create_run(experiment, run_name=run_name, tags=tags)

    return store_call(attempt)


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


def run_note(config: RunConfig, run_type: str, tags: dict[str, str]) -> str:
    """What a run is, for the MLflow UI's description: game, model(s), seed, episodes,
    phase, and the profile, job, study, sweep or ablation it belongs to."""
    models = config.model if not config.opponent else f"{config.model} against {config.opponent}"
    kind = {"train": "training", "eval": "evaluation"}.get(run_type, run_type)
    parts = [f"{config.game.capitalize()}: {models}, seed {config.seed}, {kind}"]
    if run_type == "train":
        if config.is_scripted:
            parts.append(f"scripted players (a yardstick), {config.episodes:,} episodes")
        else:
            parts.append(f"{config.episodes:,} episodes")
            if config.game == "recipe" and config.train.recipe_pretrain_episodes:
                pre = config.train.recipe_pretrain_episodes
                parts.append(f"after {pre:,} of pre-training on the no-overlap variant")
    for tag, label in (
        ("somlab.profile", "profile"),
        ("somlab.job", "job"),
        ("somlab.study", "study"),
        ("somlab.sweep", "sweep"),
        ("somlab.ablation", "ablation"),
        ("somlab.source_run", "of run"),
    ):
        if tags.get(tag):
            parts.append(f"{label} {tags[tag]}")
    return "; ".join(parts) + "."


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


def owner_tags() -> dict[str, str]:
    """Who runs a run: this host and process (with its start time, so that a recycled pid
    is not taken for the owner) and a first heartbeat."""
    import psutil

    return {
        "somlab.host": socket.gethostname(),
        "somlab.pid": str(os.getpid()),
        "somlab.pid_started": f"{psutil.Process().create_time():.2f}",
        HEARTBEAT_TAG: f"{time.time():.3f}",
    }


def run_budget(run: Any) -> int:
    """The episodes ``run`` trains to (Recipe: of its adversarial phase): its
    :data:`BUDGET_TAG` where it was extended, else its ``episodes`` param (0 when neither)."""
    value = run.data.tags.get(BUDGET_TAG) or run.data.params.get("episodes") or 0
    return int(value)


def run_liveness(run: Any, stale_after_s: float = STALE_AFTER_S) -> str:
    """``"finished"``, ``"killed"``, ``"failed"`` (ended runs), ``"alive"`` or ``"stale"``.

    A RUNNING run whose owner is on this host is alive while that process (same pid, same
    start time) exists; MLflow itself never ends the run of a process killed with SIGKILL.
    On another host the heartbeat decides: stale after ``stale_after_s`` without one.
    """
    status = run.info.status
    if status in ("FINISHED", "KILLED", "FAILED"):
        return status.lower()
    tags = run.data.tags
    if tags.get("somlab.host") == socket.gethostname() and "somlab.pid" in tags:
        alive = _process_alive(int(tags["somlab.pid"]), tags.get("somlab.pid_started"))
        return "alive" if alive else "stale"
    last = float(tags.get(HEARTBEAT_TAG, (run.info.start_time or 0) / 1000))
    return "alive" if time.time() - last < stale_after_s else "stale"


def _process_alive(pid: int, started: str | None) -> bool:
    import psutil

    try:
        proc = psutil.Process(pid)
        if proc.status() == psutil.STATUS_ZOMBIE:  # dead, not yet reaped by its parent
            return False
        return started is None or abs(proc.create_time() - float(started)) < 1.0
    except psutil.NoSuchProcess:
        return False
    except psutil.AccessDenied:  # exists, under another user
        return True


def owner_description(run: Any) -> str:
    """``pid 123 on host-a, last heartbeat 40 s ago`` (for messages about a live run)."""
    tags = run.data.tags
    if "somlab.pid" not in tags:
        started = (run.info.start_time or 0) / 1000
        return f"no owner recorded; started {time.time() - started:.0f} s ago"
    beat = tags.get(HEARTBEAT_TAG)
    ago = f", last heartbeat {time.time() - float(beat):.0f} s ago" if beat else ""
    return f"pid {tags['somlab.pid']} on {tags.get('somlab.host', '?')}{ago}"


class RunBusy(RuntimeError):
    """Another process has claimed the run this one was to continue."""


CLAIM_PREFIX = "somlab.resume."
"""The params that claim a run for one writer: ``somlab.resume.<n>`` for its n-th
continuation, valued ``host pid pid_started unix_time`` of the claiming process."""


def claim_run(run_id: str) -> None:
    """Claims ``run_id`` for this process before it continues the run, or raises
    :class:`RunBusy` (one line) when another process holds it.

    MLflow params cannot change once logged, and the store enforces that with its primary
    key (SQLite, PostgreSQL, a tracking server on either): of the processes that log the
    same ``somlab.resume.<n>`` with different values, exactly one succeeds. A process
    resuming reads the claims so far; if the latest is held by a live process, the run is
    busy; else it logs the next one, and loses when another did first."""
    client = MlflowClient()
    params = store_call(client.get_run, run_id).data.params
    taken = sorted(int(k.removeprefix(CLAIM_PREFIX)) for k in params if _is_claim(k))
    if taken:
        holder = params[f"{CLAIM_PREFIX}{taken[-1]}"]
        if _claim_alive(holder):
            raise RunBusy(f"run {run_id} is being continued by {_claim_owner(holder)}")
    key = f"{CLAIM_PREFIX}{taken[-1] + 1 if taken else 0}"
    tags = owner_tags()
    mine = (
        f"{tags['somlab.host']} {tags['somlab.pid']} {tags['somlab.pid_started']} {time.time():.3f}"
    )
    try:
        store_call(client.log_param, run_id, key, mine)
    except mlflow.exceptions.MlflowException:
        holder = store_call(client.get_run, run_id).data.params.get(key)
        if holder == mine:  # our own write, whose answer was lost
            return
        if holder is None:
            raise
        raise RunBusy(
            f"run {run_id} was claimed first by {_claim_owner(holder)}, which continues it"
        ) from None


def _is_claim(key: str) -> bool:
    return key.startswith(CLAIM_PREFIX) and key.removeprefix(CLAIM_PREFIX).isdigit()


def _claim_owner(value: str) -> str:
    host, pid, *_ = value.split() + ["?", "?"]
    return f"pid {pid} on {host}"


def _claim_alive(value: str) -> bool:
    """Whether the process of a claim still runs (this host), or claimed within
    :data:`STALE_AFTER_S` (another host, whose processes cannot be asked)."""
    try:
        host, pid, started, at = value.split()
    except ValueError:
        return False
    if host == socket.gethostname():
        return _process_alive(int(pid), started)
    return time.time() - float(at) < STALE_AFTER_S


def local_artifact_dir(artifact_uri: str) -> Path | None:
    """The folder of a ``file:`` (or plain path) artifact URI; None for remote stores."""
    parsed = urlparse(artifact_uri)
    if parsed.scheme == "file" and parsed.netloc in ("", "localhost"):
        return Path(unquote(parsed.path))
    if parsed.scheme == "" and artifact_uri.startswith("/"):
        return Path(artifact_uri)
    return None


class DiskFull(OSError):
    """A checkpoint did not fit on its disk; the previous one is kept. One line: where, and
    how much was needed."""

    def __str__(self) -> str:
        return str(self.strerror)


def save_atomically(state: dict[str, Any], path: Path) -> None:
    """Writes ``torch.save(state)`` to ``path`` so that ``path`` always holds a complete
    checkpoint: the bytes go to a temporary file in the same folder, are flushed to disk,
    then renamed over ``path`` (atomic on POSIX), and the folder entry is flushed too.
    A failed write (full disk, signal) removes its temporary file and leaves ``path`` as it
    was; a full disk raises :class:`DiskFull`. A write killed outright leaves its temporary
    file behind, named with its process id; the next write removes those of processes
    that are gone, never one that another live writer is still writing."""
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    for leftover in path.parent.glob(f".{path.name}.*.tmp"):  # from a process killed mid-write
        if _abandoned(leftover.name.removeprefix(f".{path.name}.").removesuffix(".tmp")):
            leftover.unlink(missing_ok=True)
    buffer = io.BytesIO()
    torch.save(state, buffer)  # in memory first: its size is known before the disk is
    data = buffer.getbuffer()
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "xb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
            free = shutil.disk_usage(path.parent).free
            raise DiskFull(
                err.errno,
                f"no space left on {path.parent}: {len(data) / 1e6:.1f} MB needed, "
                f"{free / 1e6:.1f} MB free; the previous checkpoint is kept",
            ) from None
        raise
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)


def _abandoned(writer: str) -> bool:
    """Whether the temporary file of ``writer`` (``<pid>-<hex>``, or an older ``<hex>``
    without a pid) is no live process's: its process is gone, or it is this one's."""
    pid, sep, _ = writer.partition("-")
    if not sep or not pid.isdigit():
        return True
    if int(pid) == os.getpid():
        return True
    return not _process_alive(int(pid), None)


class TrainingRun:
    """An active MLflow run of somlab: params, metrics, config and checkpoint artifacts.

    The run is tagged with its owner (:func:`owner_tags`) when it starts or resumes, and
    every logged point renews the heartbeat, so :func:`run_liveness` can tell a live run
    from one left RUNNING by a dead process.

    On a tracking server, points, checkpoints and the run's end go through an
    :class:`~somlab.outbox.Outbox`: while the server is away the run keeps training, and
    they arrive in order once it is back. A checkpoint is first saved under
    ``$SOMLAB_HOME/outbox/<run id>/``, then uploaded. An outage longer than
    :func:`outage_limit_s` raises :class:`~somlab.outbox.ServerAway`.
    """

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
        uri = setup()
        self.client = MlflowClient(uri)
        remote = uri.startswith(("http://", "https://"))
        self.outbox = Outbox(outage_limit_s()) if remote else None
        if resume_run_id is not None:  # continue the same run: params and config are there
            claim_run(resume_run_id)  # before anything is written: one writer per run
            self.run = store_call(mlflow.start_run, run_id=resume_run_id)
            self.run_id = resume_run_id
            extended = config.episodes != run_budget(self.run)

            def resumed_writes() -> None:
                mlflow.set_tags(owner_tags())
                if extended:  # trained past its budget: the new one, and the config with it
                    mlflow.set_tag(BUDGET_TAG, str(config.episodes))
                    mlflow.log_text(config.to_json(), CONFIG_PATH)

            self._first_writes(resumed_writes)
            return
        exp = experiment_id(config.game)
        tags = {
            "game": config.game,
            "model": config.model,
            "opponent": config.opponent_model,
            "seed": str(config.seed),
            "git_commit": git_commit(),
            "somlab.type": run_type,
            **owner_tags(),
        }
        tags.update(extra_tags or {})
        tags.setdefault(NOTE_TAG, run_note(config, run_type, tags))
        if nested and mlflow.active_run() is not None:
            tags.setdefault("mlflow.parentRunId", mlflow.active_run().info.run_id)
        # the tags mlflow.start_run would add itself: user, source, ...
        tags = context_registry.resolve_tags(tags)
        made = create_run(exp, run_name or config.run_name, tags, self.client)
        self.run = mlflow.start_run(run_id=made.info.run_id, nested=nested)
        self.run_id = self.run.info.run_id

        def first_writes() -> None:
            mlflow.log_params({**config.flat(), **config.effective()})
            mlflow.log_text(config.to_json(), CONFIG_PATH)

        self._first_writes(first_writes)

    def _first_writes(self, writes) -> None:
        """``writes()`` through :func:`store_call`; if the store refuses them (a read-only
        artifacts folder, a full disk), the run is ended FAILED where the store still takes
        that, and the one-line error raised."""
        try:
            store_call(writes)
        except BaseException as err:
            try:
                with _FailFast():
                    mlflow.set_tag(FAILURE_TAG, first_line(err))
                    mlflow.end_run(status="FAILED")
            except Exception:  # the store takes nothing: its error below says why
                pass
            raise

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        """The point ``metrics`` at ``step`` (NaN dropped) and a new heartbeat, in one write."""
        now = time.time()
        points = [
            Metric(k, float(v), int(now * 1000), int(step)) for k, v in metrics.items() if v == v
        ]
        heartbeat = RunTag(HEARTBEAT_TAG, f"{now:.3f}")
        self._send(self.client.log_batch, self.run_id, metrics=points, tags=[heartbeat])

    def _send(self, call, *args, key: str | None = None, **kwargs) -> None:
        if self.outbox is None:
            store_call(call, *args, **kwargs)
        else:
            self.outbox.send(_fail_fast(call, *args, **kwargs), key=key)

    @property
    def local_checkpoint(self) -> Path:
        """Where a checkpoint for a tracking server is saved before its upload."""
        return project_root() / "outbox" / self.run_id / Path(CHECKPOINT_PATH).name

    def log_checkpoint(self, state: dict[str, Any]) -> None:
        """Saves ``state`` (with this run's id) as ``checkpoints/latest.pt``.

        On a local artifact store (the embedded default) the file is replaced atomically
        (:func:`save_atomically`): a crash or a full disk leaves the previous checkpoint.
        A remote store (S3, an MLflow server) gets a finished local file
        (:attr:`local_checkpoint`, saved atomically) uploaded; on a tracking server the
        upload waits behind the points logged before it, and a newer checkpoint replaces
        one still waiting. How a failed upload leaves the old object is up to that store.
        """
        state = dict(state, run_id=self.run_id)
        folder = local_artifact_dir(self.run.info.artifact_uri)
        if folder is not None:
            save_atomically(state, folder / CHECKPOINT_PATH)
            return
        save_atomically(state, self.local_checkpoint)
        parent = str(Path(CHECKPOINT_PATH).parent)
        self._send(
            self.client.log_artifact,
            self.run_id,
            str(self.local_checkpoint),
            parent,
            key="checkpoint",
        )

    def log_table(self, rows: list[dict[str, Any]], name: str) -> None:
        import pandas as pd

        mlflow.log_table(pd.DataFrame(rows), artifact_file=name)

    def log_dict(self, data: dict[str, Any], name: str) -> None:
        mlflow.log_dict(data, name)

    def end(self, status: str = "FINISHED") -> None:
        """Ends the run with ``status`` once everything waiting has been delivered (on a
        tracking server that is away: waits up to :func:`outage_limit_s`, then
        :class:`~somlab.outbox.ServerAway`); ``mlflow.end_run`` sets the status."""
        if self.outbox is not None:
            self.outbox.drain()
            self.local_checkpoint.unlink(missing_ok=True)
        mlflow.end_run(status=status)

    def abandon(self) -> None:
        """Leaves the run as the server has it (RUNNING, its heartbeat growing stale) and
        this process free to start another: after :class:`~somlab.outbox.ServerAway`."""
        try:
            with _FailFast():
                mlflow.end_run(status="KILLED")
        except Exception:  # the server is away; the active-run stack is cleared all the same
            pass


@dataclass
class LoadedRun:
    """A trained run read back: its id, config and networks (CPU unless told)."""

    run_id: str
    config: RunConfig
    agents: list
    info: Any


def get_run(run_id: str):
    """The MLflow run ``run_id``; :class:`RunNotFound` if the store has none."""
    setup()
    try:
        return store_call(MlflowClient().get_run, run_id)
    except mlflow.exceptions.MlflowException:
        where = tracking_uri().split("?", 1)[0]  # not the busy timeout of the SQLite URI
        raise RunNotFound(f"no MLflow run with id {run_id!r} in {where}") from None


def load_checkpoint(run_id: str, device: str = "cpu") -> tuple[RunConfig, dict[str, Any]]:
    """A learned run's config and its latest checkpoint (loaded with ``weights_only=True``).

    Raises :class:`RunNotFound` (one line) for a missing run, a scripted player's or
    another kind of run, and a missing, unreadable or foreign checkpoint.
    """
    run = get_run(run_id)
    run_type = run.data.tags.get("somlab.type", "train")
    if run_type != "train":
        raise RunNotFound(f"run {run_id} is not a training run (somlab.type={run_type!r})")
    if run.data.params.get("model", "") not in LEARNED_MODELS:
        model = run.data.params.get("model", "?")
        what = "a scripted player's run" if model in SCRIPTED_NAMES else "not a training run"
        raise RunNotFound(f"run {run_id} is {what} (model={model!r}); it has no networks")
    download = mlflow.artifacts.download_artifacts
    try:
        with tempfile.TemporaryDirectory() as tmp:
            cfg_path = store_call(download, run_id=run_id, artifact_path=CONFIG_PATH, dst_path=tmp)
            config = RunConfig.from_dict(json.loads(Path(cfg_path).read_text()))
            ckpt_path = store_call(
                download, run_id=run_id, artifact_path=CHECKPOINT_PATH, dst_path=tmp
            )
            data = Path(ckpt_path).read_bytes()
    except (OSError, ValueError, mlflow.exceptions.MlflowException) as err:
        raise RunNotFound(
            f"run {run_id} has no readable somlab config/checkpoint ({first_line(err)})"
        ) from None
    state = _unpickle_checkpoint(data, run_id, device)
    config.train.device = device
    return config, state


def _unpickle_checkpoint(data: bytes, run_id: str, device: str) -> dict[str, Any]:
    """The checkpoint in ``data``, checked to be a whole somlab checkpoint of ``run_id``."""
    import torch

    try:
        state = torch.load(io.BytesIO(data), map_location=device, weights_only=True)
    except Exception as err:  # torch raises many types on bad bytes (pickle, zip, EOF)
        raise RunNotFound(
            f"run {run_id}: {CHECKPOINT_PATH} is corrupt or not a somlab checkpoint "
            f"({type(err).__name__}); resume from an earlier copy or train again"
        ) from None
    missing = CHECKPOINT_KEYS - set(state) if isinstance(state, dict) else CHECKPOINT_KEYS
    if missing:
        raise RunNotFound(
            f"run {run_id}: {CHECKPOINT_PATH} is not a somlab checkpoint (no {sorted(missing)[0]})"
        )
    if state["run_id"] != run_id:
        raise RunNotFound(
            f"run {run_id}: {CHECKPOINT_PATH} belongs to run {state['run_id']}, not to this one"
        )
    return state


def load_run(run_id: str, device: str = "cpu") -> LoadedRun:
    """The config and trained networks of ``run_id``. A checkpoint that loads but does not
    fit (no agents or not a list of them, a weight of the wrong shape, networks sized for
    another game) raises :class:`RunNotFound` in one line, before anything is played."""
    from somlab.factories import NetworkDims, build_game, load_agents, make_generator

    config, state = load_checkpoint(run_id, device)
    try:
        if not isinstance(state["agents"], list) or not state["agents"]:
            raise ValueError("it holds no agents")
        game = build_game(config, make_generator(config), batch_size=1)
        needed = NetworkDims.of(game, config)
        if "net_dims" in state and tuple(NetworkDims(**state["net_dims"])) != tuple(needed):
            raise ValueError(f"its networks are sized {state['net_dims']}, its game needs {needed}")
        agents = load_agents(state, config)
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, RuntimeError) as err:
        raise RunNotFound(
            f"run {run_id}: {CHECKPOINT_PATH} does not fit the run's config "
            f"({first_line(err, 160)}); train it again"
        ) from None
    return LoadedRun(run_id, config, agents, get_run(run_id).info)


def end_stale_runs(experiment: str, filter_string: str, why: str) -> list[str]:
    """Ends as KILLED, tagged :data:`FAILURE_TAG` with ``why``, the RUNNING runs of
    ``experiment`` matching ``filter_string`` whose owner is gone (:func:`run_liveness`):
    what a killed evaluation leaves, which nothing would resume. Their ids."""
    client = MlflowClient()
    exp = store_call(client.get_experiment_by_name, experiment)
    if exp is None:
        return []
    found = store_call(
        client.search_runs,
        [exp.experiment_id],
        f"{filter_string} and attributes.status = 'RUNNING'",
        max_results=1000,
    )
    ended = []
    for run in found:
        if run_liveness(run) == "stale":
            store_call(client.set_tag, run.info.run_id, FAILURE_TAG, why)
            store_call(client.set_terminated, run.info.run_id, "KILLED")
            ended.append(run.info.run_id)
    return ended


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
    run = store_call(client.get_run, run_id)
    return {
        key: max(m.step for m in store_call(client.get_metric_history, run_id, key))
        for key in run.data.metrics
    }


WALL_KEY = "perf/wall_s"
"""Seconds since the training phase started in its process, at each logged point (so it
starts again from 0 when a run is continued from a checkpoint). Its namesake
``perf/episodes_per_s`` is the mean rate over those seconds, so a pause of the process
(SIGSTOP, a suspended machine) drags every later point of the sitting down."""
INTERVAL_RATE_KEY = "perf/interval_episodes_per_s"
"""Each log interval's own episodes per second, as the trainer logs it; for a run without
it, :func:`interval_rates` derives it from :data:`WALL_KEY`."""


def interval_rates(steps, wall_s) -> list[tuple[float, float]]:
    """``(episode count, episodes per second)`` of each log interval of a training run
    that did not log :data:`INTERVAL_RATE_KEY`, from its :data:`WALL_KEY` points (one per
    step, ascending): an interval in which the wall-clock grew, and the first point's own
    from 0. An interval across a continuation from a checkpoint is left out where the
    wall-clock starts again below where it was; one whose new wall-clock has already passed
    the old (a sitting shorter than the next one's first interval) reads too fast, and one
    across a pause too slow, which is why :func:`training_rate` takes the median."""
    pairs = list(zip(steps, wall_s, strict=True))
    out = [(pairs[0][0], pairs[0][0] / pairs[0][1])] if pairs and pairs[0][1] > 0 else []
    for (s0, w0), (s1, w1) in zip(pairs, pairs[1:], strict=False):
        if s1 > s0 and w1 > w0:
            out.append((s1, (s1 - s0) / (w1 - w0)))
    return out


def interval_rate_curve(history) -> list[tuple[float, float]]:
    """``(episode count, episodes per second)`` of each log interval of a training run, from
    its metric history (a frame with columns key, step and value, in logged order): its
    :data:`INTERVAL_RATE_KEY` points where it logged them, else :func:`interval_rates` of its
    :data:`WALL_KEY` points. One point per episode count (a step logged again after a
    continuation from a checkpoint: the later point counts), ascending. Both the ETA
    (:func:`training_rate`) and the report's per-episode cost read a run's rate from here."""

    def last(key):
        rows = history[history.key == key].drop_duplicates("step", keep="last")
        return rows.sort_values("step", kind="stable")

    rates = last(INTERVAL_RATE_KEY)
    if len(rates):
        return list(zip(rates.step.astype(float), rates.value.astype(float), strict=True))
    wall = last(WALL_KEY)
    return interval_rates(list(wall.step), list(wall.value))


def training_rate(history) -> float | None:
    """A training run's episodes per second: the median over its
    :func:`interval_rate_curve`, so that neither a pause nor a continuation moves it. None
    when it logged neither key."""
    import statistics

    found = [rate for _, rate in interval_rate_curve(history)]
    return statistics.median(found) if found else None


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
