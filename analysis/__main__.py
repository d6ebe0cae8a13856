"""``python -m analysis [--out DIR] [--no-mlflow]``: draw the figures and write the report."""

from __future__ import annotations

import argparse

from analysis import draw_all


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m analysis",
        description="Draw the paper's figures from the runs in MLflow and write REPORT.md.",
    )
    parser.add_argument("--out", default="figures", help="output folder (default: figures)")
    parser.add_argument(
        "--no-mlflow", action="store_true", help="do not log the figures as an MLflow run"
    )
    args = parser.parse_args(argv)
    result = draw_all(args.out, log_to_mlflow=not args.no_mlflow)
    print(f"report: {result['report']}")
    if result["run_id"]:
        print(f"MLflow run: {result['run_id']} (experiment 'report')")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
