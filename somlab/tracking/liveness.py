"""Whether a run's owner is alive: owner tags and heartbeats, stale runs, one writer per run.

A run is tagged with its owner (host, process and its start time) when it starts or
resumes, and every logged point renews its heartbeat, so that a run left RUNNING by a dead
process (MLflow never ends the run of a process killed with SIGKILL) is known as stale.
A process that continues a run first claims it (:func:`claim_run`): of two processes that
try, exactly one wins, so a run never has two writers.
"""

from __future__ import annotations

import os
import socket
import time
from typing import Any

import mlflow
from mlflow.tracking import MlflowClient

from somlab.tracking.store import store_call

HEARTBEAT_TAG = "somlab.heartbeat"
FAILURE_TAG = "somlab.failure"
"""Why a FAILED run failed, in one line."""
STALE_AFTER_S = 3600.0
"""A RUNNING run owned by another host (whose process cannot be asked) counts as stale once
its heartbeat, renewed at every logged point, is older than this."""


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
        alive = process_alive(int(tags["somlab.pid"]), tags.get("somlab.pid_started"))
        return "alive" if alive else "stale"
    last = float(tags.get(HEARTBEAT_TAG, (run.info.start_time or 0) / 1000))
    return "alive" if time.time() - last < stale_after_s else "stale"


def process_alive(pid: int, started: str | None) -> bool:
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
        return process_alive(int(pid), started)
    return time.time() - float(at) < STALE_AFTER_S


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
