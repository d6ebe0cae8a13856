"""``python -m analysis [--out DIR] [--no-mlflow] [--runs EXPORT]`` is ``somlab figures``:
draw the figures and write the report, from the MLflow store or (``--runs``) from an export
made by ``somlab export``. An entry point, so it sits at the command line's layer."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    from somlab.cli import main as somlab_main

    try:
        return somlab_main(["figures", *(sys.argv[1:] if argv is None else argv)])
    except SystemExit as stop:  # bad input: somlab printed its one line
        return stop.code if isinstance(stop.code, int) else 1


if __name__ == "__main__":
    raise SystemExit(main())
