"""``somlab figures``, ``export`` and ``import``: the figures and REPORT.md from logged runs,
an export, and an export read back into a store.

``figures`` draws from the MLflow store or from an export (``--runs``), refusing in one line
when there is no run to draw; ``export`` writes the runs the figures read into a folder
small enough to commit; ``import`` writes an export's runs into the store and marks their
jobs finished in the protocol's queue. The only verbs that import :mod:`analysis` besides
``reproduce``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from somlab.cli.common import fail, verb
from somlab.config import GAME_NAMES


def cmd_figures(args: argparse.Namespace) -> int:
    """Redraw every figure from whatever runs MLflow has (or an export of them, --runs), write
    REPORT.md, and say which figure lacks which runs. Also `python -m analysis`."""
    import analysis
    from analysis.export_format import ExportError
    from analysis.source import ExportSource
    from somlab import tracking
    from somlab.tracking import StoreError

    out = args.out or str(tracking.project_root() / "figures")
    try:
        runs = ExportSource(args.runs) if args.runs else None
        _has_runs(runs)
        result = analysis.draw_all(out, log_to_mlflow=not args.no_mlflow, runs=runs)
    except (ExportError, StoreError) as err:
        fail(str(err))
    print(f"report: {result['report']}")
    if result["run_id"]:
        print(f"MLflow run: {result['run_id']} (experiment 'report')")
    return 0


def _has_runs(runs: Any) -> None:
    """Fails (one line, exit 2) when the figures would have no run to draw: an MLflow store
    that does not exist yet (it is not created) or holds no finished training run, or an
    export without one."""
    from analysis.source import MlflowSource
    from somlab import tracking

    uri = tracking.tracking_uri()
    if runs is not None:
        where = f"the export {runs.folder}"
    else:
        where = f"the MLflow store {uri.split('?', 1)[0]}"
    hint = "train runs first (somlab train, somlab reproduce) or give an export with --runs"
    if runs is None:
        path = uri.removeprefix("sqlite:///").split("?", 1)[0]
        if uri.startswith("sqlite:///") and not os.path.exists(path):
            fail(f"no runs to draw: {where} does not exist; {hint}")
        runs = MlflowSource()
    if all(not len(runs.finished_runs(game, "train")) for game in GAME_NAMES):
        fail(f"no runs to draw: {where} holds no finished training run; {hint}")


def cmd_export(args: argparse.Namespace) -> int:
    """Write what the figures and REPORT.md read from the MLflow store (MLFLOW_TRACKING_URI,
    else $SOMLAB_HOME/mlflow.db) into DIR, small enough to commit, so that `somlab figures
    --runs DIR` redraws them with no store: the FINISHED train and eval runs of coin, recipe and
    door without Optuna trials (runs.csv.gz: params, tags, last metrics), every logged point of
    their metrics (metrics.csv.gz), the eval runs' trace tables (eval_traces.csv.gz) and
    manifest.json (date, git commit, store, counts, sizes, SHA-256). Floats round-trip exactly.
    DIR must be new, empty or an earlier export (replaced); it is written beside and renamed
    into place, so a failure leaves it as it was."""
    from analysis.export import export_runs
    from analysis.export_format import ExportError
    from somlab.tracking import StoreError

    try:
        manifest = export_runs(args.out, keep_personal=args.keep_personal)
    except (ExportError, StoreError) as err:
        fail(str(err))
    counts = manifest["counts"]
    runs = sum(n for by_type in counts["runs"].values() for n in by_type.values())
    size = sum(f["bytes"] for f in manifest["files"].values())
    print(
        f"exported {runs} runs ({counts['metric_points']} metric points, "
        f"{counts['eval_traces']} eval traces) from {manifest['tracking_uri']} to "
        f"{args.out} ({size / 1e6:.2f} MB)"
    )
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    """Write the runs of an export (`somlab export`) into the MLflow store (MLFLOW_TRACKING_URI,
    else $SOMLAB_HOME/mlflow.db) as FINISHED runs: params, tags, every metric point, the
    evaluations' trace tables, each tagged somlab.imported_from with its exported id. The MLflow
    UI then shows a committed reproduction, and a reproduction that lost its machine goes on
    from what was committed: the protocol's jobs among the runs (tag somlab.job) are marked
    finished in its queue (--storage), so `somlab reproduce` runs only the rest. Agents files
    (--agents) give their runs networks to play (`somlab eval`, the protocol's evaluations);
    such a run does not train on. A run imported before is not imported again, nor a job that
    the queue already has."""
    from analysis.export_format import ExportError
    from analysis.restore import import_runs
    from somlab import queue, reproduce, tracking

    agents = []
    for folder in args.agents or []:
        if not os.path.isdir(folder):
            fail(f"--agents {folder}: no such folder")
        agents += sorted(Path(folder).glob("*.pt"))
    storage = args.storage or queue.default_storage()
    held: dict[str, set[str]] = {}

    def skip(row: Any) -> bool:
        profile, job = row.get("tags.somlab.profile"), row.get("tags.somlab.job")
        if not profile or not job or profile not in reproduce.PROFILES:
            return False
        if profile not in held:
            held[profile] = reproduce.queued_jobs(storage, profile)
        return job in held[profile]

    try:
        done = import_runs(args.runs, agents, skip)
    except (ExportError, tracking.StoreError, tracking.RunNotFound) as err:
        fail(str(err))
    tickets: dict[str, list[tuple[str, str, int]]] = {}
    for run in done.runs:
        if run.job and run.profile in reproduce.PROFILES:
            tickets.setdefault(run.profile, []).append((run.job, run.run_id, run.episodes))
    trains = sum(r.run_type == "train" for r in done.runs)
    networks = sum(r.networks for r in done.runs)
    print(
        f"imported {len(done.runs)} runs ({trains} training, {len(done.runs) - trains} "
        f"evaluations; {networks} with networks from --agents) into "
        f"{tracking.tracking_uri().split('?', 1)[0]}"
    )
    if done.already or done.skipped:
        print(
            f"left out {done.already} runs imported before and {len(done.skipped)} whose job "
            f"the queue {storage} already has"
        )
    for profile, finished in sorted(tickets.items()):
        added = reproduce.adopt_finished(storage, profile, finished)
        print(
            f"queue reproduce-{profile} in {storage}: {added} jobs marked finished; "
            f"`somlab reproduce --profile {profile}` runs the rest"
        )
    for path in done.unmatched_agents:
        print(f"{path}: its run is not in the export; not used")
    return 0


def add_parsers(sub: Any) -> None:
    """The ``figures``, ``export`` and ``import`` verbs."""
    f = verb(sub, cmd_figures, "redraw the paper's figures from the logged runs")
    f.add_argument(
        "--runs",
        metavar="DIR",
        help="read the runs from this export (made by `somlab export`) instead of MLflow: "
        "no store is opened or created and no report run is logged",
    )
    f.add_argument("--out", default=None, help="output folder (default $SOMLAB_HOME/figures/)")
    f.add_argument(
        "--no-mlflow", action="store_true", help="do not log the figures as an MLflow run"
    )

    x = verb(sub, cmd_export, "write the runs the figures read as a compact export (to commit)")
    x.add_argument("--out", required=True, metavar="DIR", help="the export folder to write")
    x.add_argument(
        "--keep-personal",
        action="store_true",
        help="keep user names, host names and absolute paths (tags mlflow.user, somlab.host, "
        "mlflow.source.*, the store's folder), which are left out by default",
    )

    i = verb(sub, cmd_import, "write an export's runs into the MLflow store (and the queue)")
    i.add_argument("--runs", required=True, metavar="DIR", help="the export to read")
    i.add_argument(
        "--agents",
        action="append",
        metavar="DIR",
        help="a folder of agents files (somlab save-agents); each gives its run networks "
        "(repeatable)",
    )
    i.add_argument(
        "--storage",
        default=None,
        help="the protocol's queue, where the imported jobs are marked finished: a journal "
        "file (default $SOMLAB_HOME/optuna.journal) or a postgresql:// URL",
    )
