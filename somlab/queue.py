"""The work queue that the Optuna studies (:mod:`somlab.study`) and the reproduction's
protocol (:mod:`somlab.reproduce`) share: an Optuna study whose enqueued trials are the
tickets, held by a storage that every worker can reach.

- **Storages.** A journal file (the default, safe for several processes on one machine) or a
  database URL (PostgreSQL, for workers on many machines). Workers open it *queue-only*:
  ``study.ask()`` pops an enqueued trial and never creates one of its own, so however many
  workers race for the last ticket, each ticket runs once and nothing else runs.
- **Tickets.** A queued trial carries its ticket in one user attribute (``ticket_attr``):
  ``"somlab.ticket"`` for a study's trials, ``"job"`` for the protocol's jobs.
- **Dead workers.** A worker records its host and pid on the trial it runs. On a database,
  Optuna's heartbeat fails a trial whose worker has been silent for the grace period; on a
  journal file, a worker fails the trials of dead processes of its own host. Either way the
  ticket is queued again with the same parameters (:func:`retry`), and its retry continues
  the dead attempt's MLflow run from its last checkpoint.
- **A database that restarts.** On a database, every storage call that fails because the
  server cannot be reached is retried (:class:`_ReconnectingRDBStorage`): a worker rides out a
  PostgreSQL restart and loses no ticket and no result, up to ``SOMLAB_DB_OUTAGE_S``.
- **One worker loop** (:func:`drain`): take a waiting ticket and run it; while only other
  workers' tickets run, wait (they may die and come back as retries); stop when none is left.

The few calls into Optuna's private API (reading and setting a stored trial's state by id)
are wrapped here, in :func:`stored` and :func:`set_state`: Optuna's public API gives no way
to fail another process's RUNNING trial, which a queue shared by processes needs. The
database storage's retries wrap the calls that Optuna's cache makes into it, private ones
included (:data:`_STORAGE_CALLS`).
"""

from __future__ import annotations

import copy
import functools
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from optuna.exceptions import StorageInternalError, UpdateFinishedTrialError
from optuna.storages import BaseStorage, JournalStorage, RDBStorage
from optuna.storages._heartbeat import BaseHeartbeat

POLL_S = 1.0
"""Longest wait between two looks at the queue while only other workers' tickets run."""


def default_storage() -> str:
    """``$SOMLAB_HOME/optuna.journal`` (the project folder without one)."""
    from somlab.tracking import project_root

    return str(project_root() / "optuna.journal")


def use_threads(threads: int | None) -> None:
    """Sets this process's torch threads for a queue worker's ``--threads`` (``somlab worker``
    and ``somlab study``): N threads; None, :data:`~somlab.config.DEFAULT_THREADS` for what
    runs between the runs (each run then sets its own ``train.threads``); 0 leaves torch's
    own choice (every core)."""
    if threads != 0:
        import torch

        from somlab.config import DEFAULT_THREADS

        torch.set_num_threads(threads or DEFAULT_THREADS)


class NoQueuedTrial(LookupError):
    """``study.ask()`` on a queue-only storage found no waiting (enqueued) trial."""


def _refuse_fresh_trial(template_trial) -> None:
    # ``study.ask()`` creates a trial without a template when no enqueued one is waiting;
    # ``enqueue_trial``, ``add_trial`` and Optuna's retries always pass one.
    if template_trial is None:
        raise NoQueuedTrial("no queued trial is waiting (another worker took the last one)")


DB_OUTAGE_S = 900.0
"""How long a worker waits for an unreachable database (``SOMLAB_DB_OUTAGE_S`` overrides)."""


def lost_database(err: BaseException) -> bool:
    """Whether a storage error says the database could not be reached (a restart, the
    network, no free connection), as opposed to refusing a write (a bug, or a race that
    Optuna reports itself)."""
    from sqlalchemy.exc import InterfaceError, OperationalError

    cause = err.__cause__ if isinstance(err, StorageInternalError) else err
    return isinstance(cause, OperationalError | InterfaceError)


_IN_CALL = threading.local()  # only the outermost storage call retries: calls nest


def _reconnecting(name: str, call: Callable) -> Callable:
    @functools.wraps(call)
    def retried(self, *args, **kwargs):
        depth = getattr(_IN_CALL, "n", 0)
        if depth:
            return call(self, *args, **kwargs)
        limit = float(os.environ.get("SOMLAB_DB_OUTAGE_S", DB_OUTAGE_S))
        lost_at, wait, tries = None, 1.0, 0
        while True:
            _IN_CALL.n = 1
            try:
                result = call(self, *args, **kwargs)
            except UpdateFinishedTrialError:
                if name == "set_trial_state_values" and tries:
                    return True  # the lost answer's write went through
                raise
            except Exception as err:
                if not lost_database(err):
                    raise
                now = time.monotonic()
                if lost_at is None:
                    lost_at = now
                    print(
                        f"somlab: the study's database is unreachable ({name}); retrying for "
                        f"up to {limit:.0f} s",
                        file=sys.stderr,
                        flush=True,
                    )
                if now - lost_at + wait > limit:
                    raise
                time.sleep(wait)
                wait, tries = min(2 * wait, 30.0), tries + 1
                continue
            finally:
                _IN_CALL.n = 0
            if lost_at is not None:
                print(
                    f"somlab: the study's database is back after "
                    f"{time.monotonic() - lost_at:.0f} s",
                    file=sys.stderr,
                    flush=True,
                )
            return result

    return retried


_STORAGE_CALLS = sorted(
    {
        name
        for base in (BaseStorage, BaseHeartbeat)
        for name, value in vars(base).items()
        if callable(value) and not name.startswith("__") and name != "remove_session"
    }
    # the calls that Optuna's cache in front of a database storage makes past the public ones
    | {"_create_new_trial", "_set_trial_param", "_get_best_trial_id", "_get_trials"}
)


class _ReconnectingRDBStorage(RDBStorage):
    """A database storage whose calls ride out an unreachable database: a call that fails
    with :func:`lost_database` is repeated after a backoff (1 s, doubling to 30 s) until it
    goes through, for at most ``SOMLAB_DB_OUTAGE_S`` seconds, then raises. The engine pings
    a connection before using it (Optuna's default), so once the server is back the next
    try gets a fresh one.

    A write whose answer was lost may have been applied. Setting a trial's final state is
    then seen to be done (its retry would raise :class:`UpdateFinishedTrialError`); a
    popped ticket whose answer was lost stays RUNNING without a worker, and the heartbeat
    queues it again. An outage longer than the grace period does the same to the running
    tickets: they go to the first worker that looks, and continue from their checkpoints.
    """


for _name in _STORAGE_CALLS:
    setattr(_ReconnectingRDBStorage, _name, _reconnecting(_name, getattr(RDBStorage, _name)))


class _QueueOnlyRDBStorage(_ReconnectingRDBStorage):
    """An RDB storage on which ``study.ask()`` only pops enqueued trials. Optuna's cache in
    front of an RDB storage creates trials through ``_create_new_trial``."""

    def _create_new_trial(self, study_id: int, template_trial=None):
        _refuse_fresh_trial(template_trial)
        return super()._create_new_trial(study_id, template_trial)


class _QueueOnlyJournalStorage(JournalStorage):
    """A journal storage on which ``study.ask()`` only pops enqueued trials."""

    def create_new_trial(self, study_id: int, template_trial=None) -> int:
        _refuse_fresh_trial(template_trial)
        return super().create_new_trial(study_id, template_trial)


PASSWORD_FILE = "servers/pgpass"
"""Where ``make servers`` keeps PostgreSQL's password (under ``$SOMLAB_HOME``), and so where
a worker looks for it unless ``PGPASSFILE`` names another libpq password file."""


def use_password_file() -> None:
    """Points libpq at ``$SOMLAB_HOME/servers/pgpass`` when ``PGPASSFILE`` is unset and that
    file exists: a worker beside ``make servers`` (or given a copy of its password file)
    logs in with no password in its URL. A password in the URL wins over the file."""
    path = os.path.join(os.environ.get("SOMLAB_HOME", os.getcwd()), PASSWORD_FILE)
    if "PGPASSFILE" not in os.environ and os.path.isfile(path):
        os.environ["PGPASSFILE"] = path


def open_storage(
    url: str,
    heartbeat_interval: int = 60,
    grace_period: int = 180,
    on_stale: Callable[[Any, Any], None] | None = None,
    queue_only: bool = False,
):
    """An Optuna storage: a journal file path or a database URL.

    On a database, trials run by ``study.optimize`` send a heartbeat every
    ``heartbeat_interval`` seconds; a RUNNING trial silent for ``grace_period`` seconds is
    failed by the next worker that looks, and handed to ``on_stale(study, trial)``.
    ``queue_only``: ``study.ask()`` takes enqueued trials only and raises
    :class:`NoQueuedTrial` instead of creating one.
    """
    from optuna.storages.journal import JournalFileBackend

    if "://" in url:
        use_password_file()
        rdb = _QueueOnlyRDBStorage if queue_only else _ReconnectingRDBStorage
        return rdb(
            url,
            heartbeat_interval=heartbeat_interval,
            grace_period=grace_period,
            heartbeat_stale_trial_callback=on_stale,
        )
    journal = _QueueOnlyJournalStorage if queue_only else JournalStorage
    return journal(JournalFileBackend(url))


# ----------------------------------------------------------------------------- tickets


def stored(study, trial):
    """The stored state of ``trial`` (a live ``Trial`` or a ``FrozenTrial``), with its
    system attributes (Optuna's private storage API: see the module docstring)."""
    return study._storage.get_trial(trial._trial_id)


def set_state(study, trial, state) -> bool:
    """Sets the state of a trial that another process may hold (private API, as above);
    False when the storage refused (the trial had finished)."""
    return study._storage.set_trial_state_values(trial._trial_id, state)


def tickets(study, states: Sequence, ticket_attr: str) -> list:
    """The study's queued trials (those carrying ``ticket_attr``) in ``states``."""
    return [
        t
        for t in study.get_trials(deepcopy=False, states=tuple(states))
        if ticket_attr in t.user_attrs
    ]


def mark_worker(trial) -> None:
    """Records this process as ``trial``'s worker (what :func:`worker_alive` reads)."""
    trial.set_user_attr("host", socket.gethostname())
    trial.set_user_attr("pid", os.getpid())


def worker_alive(trial) -> bool:
    """False only for a trial whose recorded worker is a dead process of this host."""
    host, pid = trial.user_attrs.get("host"), trial.user_attrs.get("pid")
    if host != socket.gethostname() or pid is None:
        return True  # another machine's worker (or not started yet): trust it
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's process
        return True
    return True


def retry(study, trial, ticket_attr: str) -> None:
    """Queues a retry of a ticket whose worker died or was interrupted: the same parameters
    and ticket, the lineage in its system attributes (Optuna's
    ``RetryHeartbeatStaleTrialCallback``), the intermediate values kept for the pruner."""
    from optuna.storages import RetryHeartbeatStaleTrialCallback

    if ticket_attr not in trial.user_attrs:
        return
    trial = copy.deepcopy(trial)
    for key in ("host", "pid"):  # the retry's worker records its own
        trial.user_attrs.pop(key, None)
    RetryHeartbeatStaleTrialCallback(inherit_intermediate_values=True)(study, trial)


def fail_dead(study, ticket_attr: str, heartbeat: bool) -> None:
    """Fails the running tickets whose worker is gone and queues their retries: by heartbeat
    on a database (Optuna calls the storage's ``on_stale``), by process id (this host's
    workers) on a journal file."""
    import optuna
    from optuna.trial import TrialState

    if heartbeat:
        optuna.storages.fail_stale_trials(study)
        return
    for t in tickets(study, (TrialState.RUNNING,), ticket_attr):
        if worker_alive(t):
            continue
        try:
            if set_state(study, t, TrialState.FAIL):
                retry(study, stored(study, t), ticket_attr)
        except optuna.exceptions.UpdateFinishedTrialError:
            pass  # another worker failed it first and queued the retry


def drain(
    study,
    objective: Callable[[Any], float],
    ticket_attr: str,
    heartbeat: bool,
    catch: tuple[type[Exception], ...] = (),
    poll_s: float = POLL_S,
) -> int:
    """The worker loop: runs ``objective`` on waiting tickets (one ``study.optimize`` trial
    each, so a database storage gets its heartbeat) until none is waiting or running, and
    returns how many it ran to their end. While only other workers' tickets run, it waits:
    they may die and be queued again. Exceptions in ``catch`` fail the trial and go on."""
    from optuna.exceptions import TrialPruned
    from optuna.trial import TrialState

    finished = 0

    def counted(trial) -> float:
        nonlocal finished
        try:
            value = objective(trial)
        except TrialPruned:
            finished += 1
            raise
        finished += 1
        return value

    while True:
        fail_dead(study, ticket_attr, heartbeat)
        if tickets(study, (TrialState.WAITING,), ticket_attr):
            try:
                study.optimize(counted, n_trials=1, catch=catch)
            except NoQueuedTrial:
                pass  # another worker took it
        elif tickets(study, (TrialState.RUNNING,), ticket_attr):
            time.sleep(poll_s)
        else:
            return finished
