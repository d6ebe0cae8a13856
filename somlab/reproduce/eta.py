"""The ETA's arithmetic: the seconds of each job, and the wall-clock of the queue.

:func:`job_seconds` costs a job at the measured rates (:mod:`~somlab.reproduce.probe`),
:func:`makespan` is the wall-clock of a queue drained in order by N workers,
:func:`workers_for` the fewest workers that drain it within some hours,
:func:`remaining_seconds` what the unfinished jobs have left, and :func:`describe` the
first screen's plan table. Pure arithmetic: nothing here reads the store or the queue.
"""

from __future__ import annotations

from typing import Any

from somlab.reproduce.profiles import Job, job_episodes

RUN_OVERHEAD_S = 3.0  # MLflow run creation, artifacts, process start (measured: 2-4 s)


def job_seconds(job: Job, eps_per_s: dict[tuple[str, str], float]) -> float:
    """The seconds ``job`` takes at the measured rate (100 episodes/s where none is). A
    Recipe run's pre-training is costed at the rate of its adversarial phase, which the
    probe measures: a bound from above for SOM, which pre-trains as NOM."""
    rate = eps_per_s.get((job.game, job.model), 0.0) or 100.0
    return job_episodes(job) / rate + RUN_OVERHEAD_S


def makespan(seconds: list[float], workers: int) -> float:
    """The wall-clock of a queue drained in order by ``workers`` workers, each taking the next
    job as soon as it is free (evaluations wait for their training run; they are short)."""
    free = [0.0] * max(1, workers)
    for s in seconds:
        i = free.index(min(free))
        free[i] += s
    return max(free)


def workers_for(seconds: list[float], hours: float) -> int | None:
    """The fewest workers that drain the queue within ``hours``; None when its longest job
    alone takes longer (no number of workers splits one run)."""
    if max(seconds, default=0.0) > hours * 3600:
        return None
    n = 1
    while makespan(seconds, n) > hours * 3600:
        n += 1
    return n


def describe(
    jobs: list[Job],
    state: dict[str, str],
    eps_per_s: dict[tuple[str, str], float],
    fractions: dict[str, float] | None = None,
) -> tuple[str, list[float]]:
    """A plan table (per game and kind: runs, episodes, the 1-worker hours of them all, the
    runs left and their 1-worker hours) and the seconds of each job not yet complete, in
    queue order. A run resumed from its checkpoint counts only the share of its episodes it
    has left (``fractions``, as :func:`remaining_seconds`)."""
    fractions = fractions or {}
    rows: dict[tuple[str, str], list[float]] = {}
    left_s: list[float] = []
    for job in jobs:
        row = rows.setdefault((job.game, job.kind), [0, 0, 0.0, 0, 0.0])
        seconds = job_seconds(job, eps_per_s)
        row[0] += 1
        row[1] += job_episodes(job)
        row[2] += seconds / 3600
        if state.get(job.key) != "COMPLETE":
            row[3] += 1
            row[4] += (1.0 - fractions.get(job.key, 0.0)) * seconds / 3600
            left_s.append(seconds)
    lines = [
        f"{'game':<8}{'kind':<7}{'runs':>6}{'episodes':>14}{'1-worker h':>12}{'left':>6}"
        f"{'h left':>8}"
    ]
    for (game, kind), (n, eps, hours, left, hours_left) in sorted(rows.items()):
        lines.append(f"{game:<8}{kind:<7}{n:>6}{eps:>14,}{hours:>12.1f}{left:>6}{hours_left:>8.1f}")
    return "\n".join(lines), left_s


def remaining_seconds(
    keys: list[str],
    finished: Any,
    fractions: dict[str, float],
    seconds: dict[str, float],
) -> list[float]:
    """The seconds each job of ``keys`` (in queue order) not in ``finished`` still takes:
    its ``seconds`` (:func:`job_seconds`), a resumed one only the share of its episodes it
    has left. The first screen's ETA and the progress bar's both come from here
    (:func:`makespan`), so they agree."""
    return [(1.0 - fractions.get(k, 0.0)) * seconds[k] for k in keys if k not in finished]
