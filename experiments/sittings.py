"""How long a reproduction took on its machine, summed over its sittings, from its runs.

    .venv/bin/python experiments/sittings.py STORE [--profile overnight] [--pauses F] [--workers N]
        [--rates]

A reproduction that outlasts a sitting is continued by re-running ``somlab reproduce``, so
no single process saw its whole wall-clock. Its runs did. A training run logs a point every
``train.log_every`` episodes; it was running between two consecutive points unless the gap
between them is much longer than its usual one (over ``--gap`` seconds and three times the
run's median gap): then it had been killed with its sitting and was continued later from a
checkpoint, in the same MLflow run. An evaluation run counts from its start to its end. A
run still running counts to now. A sitting is a stretch of time in which at least one run
of the profile (tag ``somlab.profile``) was running, or a worker was between two of them
(less than ``--join`` seconds apart), and the reproduction's wall-clock is the sum of the
sittings.

A sitting in which fewer runs ran side by side than the machine has workers for (one worker
beside another experiment, say) is longer than the reproduction needs. So each sitting also
shows its run-hours (the sum of its runs' stretches) and how many ran at once on average,
and the last line says how long those run-hours take with ``--workers`` runs at once
throughout: the measured counterpart of the dry run's ETA.

Time in which the queue was stopped on purpose (SIGSTOP, to time a benchmark on a quiet
machine) is left out where it shows as such a gap; a shorter stop is not, unless
``--pauses`` gives it: one per line, ``START END [what]`` in ISO 8601, UTC unless a zone is
given (``2026-12-18T00:24:20``); ``#`` starts a comment. What of them lies inside a sitting
is subtracted, overlapping pauses once.

Runs brought in by ``somlab import`` (tag ``somlab.imported_from``) are left out, and their
count is printed: an export keeps no metric timestamps, so their sittings are those measured
in the store they were exported from (a reproduction that moved machines adds the two).

``--rates`` adds, for each training run, the median of the training rates it logged
(``perf/interval_episodes_per_s``, pre-training's too) in each sitting, and how many: the
same run in a sitting shared with other work and in a quiet one shows what the sharing cost.

A store is an MLflow tracking URI or a folder holding ``mlflow.db`` (a ``SOMLAB_HOME``).
Exit status 2 (one line) when the store has no run of the profile or a pause is malformed.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

from mlflow.tracking import MlflowClient

Interval = tuple[float, float]  # seconds since the epoch


def client_of(store: str) -> MlflowClient:
    if "://" in store:
        return MlflowClient(store)
    return MlflowClient(f"sqlite:///{Path(store).resolve() / 'mlflow.db'}")


IMPORTED_TAG = "somlab.imported_from"


def run_intervals(
    client: MlflowClient, profile: str, gap_s: float, imported: list[str] | None = None
) -> list[Interval]:
    """The stretches in which each run tagged with ``profile`` was running; the ids of the
    imported runs, which are left out, go to ``imported``."""
    now = time.time()
    out: list[Interval] = []
    for exp in client.search_experiments():
        for run in client.search_runs(
            [exp.experiment_id], f"tags.`somlab.profile` = '{profile}'", max_results=50_000
        ):
            if IMPORTED_TAG in run.data.tags:
                if imported is not None:
                    imported.append(run.info.run_id)
                continue
            out += running_stretches(client, run, gap_s, now)
    return out


def running_stretches(client: MlflowClient, run, gap_s: float, now: float) -> list[Interval]:
    """``run``'s stretches between its start, its logged points and its end (now, while it
    runs), cut where two of them lie more than ``gap_s`` and three median gaps apart."""
    start = run.info.start_time / 1000
    if run.info.status == "RUNNING":
        end: float | None = now
    elif run.info.status == "FINISHED":
        end = run.info.end_time / 1000 if run.info.end_time else None
    else:  # KILLED or FAILED: ended when it was found dead, not when it died
        end = None
    if run.data.tags.get("somlab.type") == "eval":  # logs no points along the way
        return [(start, end)] if end is not None else []
    stamps = {start}
    for key in run.data.metrics:
        stamps.update(m.timestamp / 1000 for m in client.get_metric_history(run.info.run_id, key))
    if end is not None:
        stamps.add(end)
    times = sorted(stamps)
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    # the run's usual gap, from those that are surely not a stop (a run of few points with
    # one long stop would otherwise take the stop for usual)
    usual = [g for g in gaps if g <= gap_s]
    limit = max(gap_s, 3 * statistics.median(usual)) if usual else gap_s
    return [(a, b) for a, b in zip(times, times[1:], strict=False) if b - a <= limit]


RATE_KEYS = ("perf/interval_episodes_per_s", "pretrain/perf/interval_episodes_per_s")


def run_rates(client: MlflowClient, profile: str) -> dict[str, list[tuple[float, float]]]:
    """Each training run's logged interval rates (time, episodes/s), by ``game/run name``
    (the run id's first 8 characters after it where two runs share a name); imported runs
    and evaluations are left out."""
    out: dict[str, list[tuple[float, float]]] = {}
    for exp in client.search_experiments():
        for run in client.search_runs(
            [exp.experiment_id], f"tags.`somlab.profile` = '{profile}'", max_results=50_000
        ):
            tags = run.data.tags
            if IMPORTED_TAG in tags or tags.get("somlab.type") == "eval":
                continue
            points = [
                (m.timestamp / 1000, m.value)
                for key in RATE_KEYS
                for m in client.get_metric_history(run.info.run_id, key)
            ]
            if not points:
                continue
            name = f"{run.data.params.get('game', exp.name)}/{tags.get('mlflow.runName', '?')}"
            if name in out:
                name = f"{name} {run.info.run_id[:8]}"
            out[name] = sorted(points)
    return out


def union(intervals: list[Interval], join_s: float = 0.0) -> list[Interval]:
    """The intervals merged where they overlap, touch or lie less than ``join_s`` apart, in
    order."""
    merged: list[list[float]] = []
    for start, end in sorted(intervals):
        if merged and start <= merged[-1][1] + join_s:
            merged[-1][1] = max(merged[-1][1], end)
        else:
            merged.append([start, end])
    return [(a, b) for a, b in merged]


def overlap(a: Interval, b: Interval) -> float:
    return max(0.0, min(a[1], b[1]) - max(a[0], b[0]))


def read_pauses(path: Path) -> list[tuple[Interval, str]]:
    """``START END [what]`` lines (ISO 8601, UTC) -> intervals; ValueError on a bad line."""
    out = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split(maxsplit=2)
        try:
            start, end = (_utc(datetime.fromisoformat(p)).timestamp() for p in parts[:2])
        except (ValueError, IndexError) as exc:
            raise ValueError(f"{path}:{number}: expected 'START END [what]' in ISO 8601") from exc
        if end < start:
            raise ValueError(f"{path}:{number}: the pause ends before it starts")
        out.append(((start, end), parts[2] if len(parts) > 2 else ""))
    return out


def _utc(t: datetime) -> datetime:
    """A time without a zone is UTC; one with a zone is converted, not relabelled."""
    return t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)


def hours(seconds: float) -> str:
    return f"{seconds / 3600:.2f} h"


def stamp(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).strftime("%Y-%m-%d %H:%M")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("store", help="MLflow tracking URI or SOMLAB_HOME folder")
    parser.add_argument("--profile", default="overnight", help="default overnight")
    parser.add_argument("--pauses", type=Path, help="stretches the queue was stopped on purpose")
    parser.add_argument(
        "--workers",
        type=int,
        default=2,
        help="runs at once for the last line's time (default 2, the overnight plan's)",
    )
    parser.add_argument(
        "--rates",
        action="store_true",
        help="also each training run's median logged rate in each sitting",
    )
    parser.add_argument(
        "--join",
        type=float,
        default=120.0,
        help="seconds between two runs within which they are one sitting (a worker between "
        "two runs; default 120)",
    )
    parser.add_argument(
        "--gap",
        type=float,
        default=900.0,
        help="seconds between two points of a run beyond which it was not running (default 900)",
    )
    args = parser.parse_args(argv)
    try:
        pauses = read_pauses(args.pauses) if args.pauses else []
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.workers < 1:
        print(f"error: --workers must be at least 1, got {args.workers}", file=sys.stderr)
        return 2
    imported: list[str] = []
    stretches = run_intervals(client_of(args.store), args.profile, args.gap, imported)
    sittings = union(stretches, args.join)
    if not sittings:
        print(f"error: no run of profile {args.profile!r} in {args.store}", file=sys.stderr)
        return 2
    if imported:
        print(
            f"left out {len(imported)} imported runs (somlab import): their sittings are "
            "measured in the store they were exported from"
        )
    stops = union([p for p, _ in pauses])  # overlapping pauses count once
    total = paused = run_total = 0.0
    print(
        f"{'sitting':<8}{'start (UTC)':<18}{'end (UTC)':<18}{'length':>9}{'paused':>9}"
        f"{'run-hours':>11}{'at once':>9}"
    )
    for i, sitting in enumerate(sittings, 1):
        length = sitting[1] - sitting[0]
        stopped = sum(overlap(sitting, p) for p in stops)
        ran = sum(
            (b - a) - sum(overlap((a, b), p) for p in stops)
            for a, b in stretches
            if sitting[0] <= a and b <= sitting[1]
        )
        total, paused, run_total = total + length, paused + stopped, run_total + ran
        at_once = f"{ran / (length - stopped):.1f}" if length - stopped > 0 else "-"
        print(
            f"{i:<8}{stamp(sitting[0]):<18}{stamp(sitting[1]):<18}"
            f"{hours(length):>9}{hours(stopped):>9}{hours(ran):>11}{at_once:>9}"
        )
    print(
        f"{len(sittings)} sitting(s): {hours(total)} with runs running, {hours(paused)} of it "
        f"paused on purpose, {hours(total - paused)} of reproduction"
    )
    print(
        f"{hours(run_total)} of runs (run-hours, less the pauses): "
        f"{hours(run_total / args.workers)} with {args.workers} running at once throughout"
    )
    if args.rates:
        print_rates(run_rates(client_of(args.store), args.profile), sittings)
    return 0


def print_rates(rates: dict[str, list[tuple[float, float]]], sittings: list[Interval]) -> None:
    """One row per run: the median of its rates logged in each sitting (episodes/s) and, in
    brackets, how many; "-" where it logged none there."""
    print("\nepisodes/s: the median of each run's logged interval rates in each sitting (count)")
    print(f"{'run':<34}" + "".join(f"{i:>12}" for i in range(1, len(sittings) + 1)))
    for name, points in sorted(rates.items()):
        cells = []
        for a, b in sittings:
            inside = [v for t, v in points if a <= t <= b]
            cells.append(f"{statistics.median(inside):.0f} ({len(inside)})" if inside else "-")
        print(f"{name:<34}" + "".join(f"{c:>12}" for c in cells))


if __name__ == "__main__":
    sys.exit(main())
