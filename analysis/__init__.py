"""The paper's figures (SPEC §5) and the claims report (SPEC §6), drawn from logged runs.

Each figure is a module with ``NAME``, ``TITLE`` and ``draw(out_dir) -> list[Path] |
Missing``; :func:`draw_all` draws them all, writes ``REPORT.md``/``report.json`` and logs
everything as artifacts of an MLflow run (tag ``somlab.type`` = report, experiment
"report"). Analysis reads runs through :mod:`analysis.source` only (the MLflow store via
:mod:`somlab.tracking`, or an export of it made by ``somlab export``); it never trains.

    .venv/bin/python -m analysis --out figures
    .venv/bin/python -m analysis --runs runs/ --out figures   # from an export, no store
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import Any

from analysis import (
    coin_reward,
    coin_strategy,
    door_success,
    inference_accuracy,
    inference_cdf,
    inference_steps,
    recipe_win,
)
from analysis.common import (
    DEFAULT_OUT,
    DrawResult,
    Missing,
    result_missing,
    result_paths,
    snapshot,
)
from analysis.report import measure_claims, write_report
from analysis.source import MlflowSource, RunSource, use_source

FIGURES: dict[str, ModuleType] = {
    module.NAME: module
    for module in (
        coin_reward,
        coin_strategy,
        recipe_win,
        door_success,
        inference_accuracy,
        inference_cdf,
        inference_steps,
    )
}
"""Figure name -> module, in the order of SPEC §5 (Figures 1–7)."""

REPORT_EXPERIMENT = "report"

__all__ = ["FIGURES", "Missing", "draw_all", "write_report"]


def draw_all(
    out_dir: Path | str = DEFAULT_OUT, log_to_mlflow: bool = True, runs: RunSource | None = None
) -> dict[str, Any]:
    """Draws every figure into ``out_dir``, writes the report beside them, prints which
    figure lacks which runs, and (``log_to_mlflow``) logs figures and report as artifacts of
    a new run in the experiment "report".

    ``runs``: where the runs are read, by default the MLflow store (:class:`MlflowSource`).
    From an export (:class:`analysis.source.ExportSource`) nothing is logged whatever
    ``log_to_mlflow`` says: there is no store to log into, and none is created.

    Returns ``{"figures": {name: list[Path] | Missing}, "claims": [Claim], "report":
    Path (REPORT.md), "report_json": Path, "run_id": str | None}``.
    """
    out = Path(out_dir)
    source = runs if runs is not None else MlflowSource()
    with use_source(source):
        with snapshot():
            results = _draw_figures(out)
            claims = measure_claims()
        report = write_report(out, results, claims)
    report_json = out / "report.json"
    run_id = None
    if log_to_mlflow and isinstance(source, MlflowSource):
        run_id = _log_report(results, report, report_json, claims)
    return {
        "figures": results,
        "claims": claims,
        "report": report,
        "report_json": report_json,
        "run_id": run_id,
    }


def _draw_figures(out: Path) -> dict[str, DrawResult]:
    results: dict[str, DrawResult] = {}
    for name, module in FIGURES.items():
        results[name] = module.draw(out)
        if isinstance(results[name], Missing):
            print(f"{name}: {'partly drawn' if results[name].paths else 'not drawn'}, lacks:")
            for item in results[name].items:
                print(f"  - {item}")
        else:
            print(f"{name}: drawn")
    return results


def _log_report(
    results: dict[str, DrawResult], report: Path, report_json: Path, claims: list
) -> str:
    """A FINISHED run in the experiment "report" holding the figures and the report."""
    from mlflow.tracking import MlflowClient

    from somlab.tracking import experiment_id, git_commit, setup

    client = MlflowClient(setup())
    tags = {"somlab.type": "report", "git_commit": git_commit()}
    run = client.create_run(experiment_id(REPORT_EXPERIMENT), run_name="report", tags=tags)
    run_id = run.info.run_id
    try:
        for result in results.values():
            for path in result_paths(result):
                client.log_artifact(run_id, str(path), artifact_path="figures")
        client.log_artifact(run_id, str(report))
        client.log_artifact(run_id, str(report_json))
        verdicts = [c.verdict for c in claims]
        client.log_metric(run_id, "report/claims_hold", sum(v == "holds" for v in verdicts))
        client.log_metric(run_id, "report/claims_fail", sum(v == "does not hold" for v in verdicts))
        client.log_metric(
            run_id, "report/figures_missing", sum(bool(result_missing(r)) for r in results.values())
        )
    except Exception:
        client.set_terminated(run_id, status="FAILED")
        raise
    client.set_terminated(run_id, status="FINISHED")
    return run_id
