"""``somlab figures`` and ``export``: the figures and REPORT.md from logged runs, and an export.

``figures`` draws from the MLflow store or from an export (``--runs``), refusing in one line
when there is no run to draw; ``export`` writes the runs the figures read into a folder
small enough to commit. The only verbs that import :mod:`analysis` besides ``reproduce``.
"""

from __future__ import annotations

import argparse
import os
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


def add_parsers(sub: Any) -> None:
    """The ``figures`` and ``export`` verbs."""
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
