"""The paper's whole protocol as a queue of runs held by Optuna's storage (SPEC §5, §7).

Each job — one training run, one scripted yardstick, or one 1000-episode evaluation of a
trained SOM run — is an *enqueued trial* of the study ``reproduce-<profile>``: the storage is
the queue, so ``--workers N`` on one machine (journal file) or workers on several machines
(one PostgreSQL storage, one MLflow tracking server) drain it together. A job whose trial is
COMPLETE is never run again; a FAILED job, or one left RUNNING by a dead process on this
host, is enqueued again when the command is re-run. The figures and the report follow.

Profiles: ``overnight`` (the default: every figure and claim, Coin to the paper's 3M; 11 h
on 2 idle cores by its dry run, over sittings), ``paper`` (the paper's protocol and
budgets), ``quick`` (about an hour; Coin learns) and ``smoke`` (minutes; used by a test).
docs/DECISIONS.md gives the budgets and the curves behind them.

``from somlab import reproduce``; the names other code uses are listed here, each lives in
the module of its concern (imports run down this list's reverse: the command imports the
others, the profiles import none of them):

- :mod:`~somlab.reproduce.profiles`: the profiles (:class:`Profile`, :data:`PROFILES`), a
  job (:class:`Job`), the plan of a profile's jobs in the queue's order (:func:`plan`), the
  episodes a job plays (:func:`job_episodes`);
- :mod:`~somlab.reproduce.worker`: the jobs on the queue: the job study, syncing the queue
  (:func:`sync_queue`, :func:`sync_for_worker`), finished runs and budgets
  (:func:`finished_run_ids`), running a job, a worker (:func:`work`) and a worker process
  with its stop;
- :mod:`~somlab.reproduce.probe`: the throughput probe (:func:`measure_throughput`,
  :class:`~somlab.reproduce.probe.Throughput`, :data:`REFERENCE_RATES`);
- :mod:`~somlab.reproduce.eta`: the ETA's arithmetic (:func:`job_seconds`,
  :func:`makespan`, :func:`workers_for`, :func:`remaining_seconds`, the plan table);
- :mod:`~somlab.reproduce.command`: the ``somlab reproduce`` command (:func:`reproduce`):
  the first screen, the worker processes, the progress bar, the stop's line, how far the
  unfinished runs are (:func:`running_fractions`).

A test that replaces a name (``monkeypatch.setattr``) patches the module that looks it up
(:func:`work` reads ``plan`` and ``_job_study`` from :mod:`~somlab.reproduce.worker`), not
this package.
"""

from __future__ import annotations

from somlab.reproduce.command import continues_line, reproduce, running_fractions
from somlab.reproduce.eta import (
    RUN_OVERHEAD_S,
    job_seconds,
    makespan,
    remaining_seconds,
    workers_for,
)
from somlab.reproduce.probe import REFERENCE_RATES, measure_throughput
from somlab.reproduce.profiles import ABLATIONS, PROFILES, Job, Profile, job_episodes, plan
from somlab.reproduce.worker import (
    JOB,
    adopt_finished,
    finished_run_ids,
    queued_jobs,
    sync_for_worker,
    sync_queue,
    work,
)

__all__ = [
    "ABLATIONS",
    "JOB",
    "PROFILES",
    "REFERENCE_RATES",
    "RUN_OVERHEAD_S",
    "Job",
    "Profile",
    "continues_line",
    "finished_run_ids",
    "job_episodes",
    "job_seconds",
    "makespan",
    "measure_throughput",
    "plan",
    "remaining_seconds",
    "reproduce",
    "running_fractions",
    "sync_for_worker",
    "sync_queue",
    "adopt_finished",
    "queued_jobs",
    "work",
    "workers_for",
]
