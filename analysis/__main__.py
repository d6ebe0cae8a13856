"""``python -m analysis [--out DIR] [--no-mlflow] [--runs EXPORT]``: draw the figures and write
the report, from the MLflow store or (``--runs``) from an export made by ``somlab export``."""

from __future__ import annotations

import argparse
import sys

from analysis import draw_all
from analysis.source import ExportError, ExportSource


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m analysis",
        description="Draw the paper's figures from the runs in MLflow (or in an export of "
        "them) and write REPORT.md.",
    )
    parser.add_argument("--out", default="figures", help="output folder (default: figures)")
    parser.add_argument(
        "--no-mlflow", action="store_true", help="do not log the figures as an MLflow run"
    )
    parser.add_argument(
        "--runs",
        metavar="EXPORT",
        help="read the runs from this export folder (`somlab export`) instead of MLflow; "
        "no store is opened and nothing is logged",
    )
    args = parser.parse_args(argv)
    try:
        runs = ExportSource(args.runs) if args.runs else None
    except ExportError as err:
        print(f"python -m analysis: error: {err}", file=sys.stderr)
        return 2
    result = draw_all(args.out, log_to_mlflow=not args.no_mlflow, runs=runs)
    print(f"report: {result['report']}")
    if result["run_id"]:
        print(f"MLflow run: {result['run_id']} (experiment 'report')")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
