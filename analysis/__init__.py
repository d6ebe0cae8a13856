"""The paper's figures (SPEC §5) and the claims report (SPEC §6), drawn from logged runs.

Each figure is a module with ``NAME``, ``TITLE`` and ``draw(out_dir) -> list[Path] |
Missing``; :func:`draw_all` draws them all, writes ``REPORT.md``/``report.json`` and logs
everything as artifacts of an MLflow run (tag ``somlab.type`` = report, experiment
"report"), with ``REPORT.html``, the report as one page with its figures inside
(:mod:`analysis.report_page`). Analysis reads runs through :mod:`analysis.source` only (the
MLflow store via :mod:`somlab.tracking`, or an export of it made by ``somlab export``); it
never trains.

    .venv/bin/python -m analysis --out figures
    .venv/bin/python -m analysis --runs runs/ --out figures   # from an export, no store
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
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
from analysis.claims import measure_claims
from analysis.plotting import DEFAULT_OUT, DrawResult, Missing, result_missing, result_paths
from analysis.report import write_report
from analysis.report_page import write_report_page
from analysis.runs import snapshot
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

__all__ = ["FIGURES", "Missing", "Reproduction", "draw_all", "write_report"]


@dataclass(frozen=True)
class Reproduction:
    """The reproduction a report belongs to: its profile, its plan (logged as params) and
    the ids of its training and evaluation runs (tagged with the report run's id)."""

    profile: str
    plan: dict[str, Any]
    run_ids: list[str]


def draw_all(
    out_dir: Path | str = DEFAULT_OUT,
    log_to_mlflow: bool = True,
    runs: RunSource | None = None,
    reproduction: Reproduction | None = None,
) -> dict[str, Any]:
    """Draws every figure into ``out_dir``, writes the report beside them, prints which
    figure lacks which runs, and (``log_to_mlflow``) logs figures and report as artifacts of
    a run in the experiment "report": the run of ``reproduction``'s profile, made once and
    updated by every later report of that profile, else a run named "report".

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
        run_id = _log_report(results, report, report_json, claims, reproduction)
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
    results: dict[str, DrawResult],
    report: Path,
    report_json: Path,
    claims: list,
    reproduction: Reproduction | None = None,
) -> str:
    """The FINISHED run in the experiment "report" holding the figures, REPORT.md,
    report.json and the claims as an MLflow table. A reproduction's report run is named and
    tagged after its profile, holds the plan as params, and is found and updated again when
    the profile is re-run; each of its runs is tagged ``somlab.report_run`` with its id."""
    import pandas as pd
    from mlflow.tracking import MlflowClient

    from somlab.tracking import NOTE_TAG, create_run, experiment_id, git_commit, setup

    client = MlflowClient(setup())
    exp = experiment_id(REPORT_EXPERIMENT)
    name = f"report-{reproduction.profile}" if reproduction else "report"
    tags = {"somlab.type": "report", "git_commit": git_commit()}
    run_id = None
    if reproduction is not None:
        tags["somlab.profile"] = reproduction.profile
        tags[NOTE_TAG] = (
            f"The figures and REPORT.md of the {reproduction.profile} profile of somlab "
            f"reproduce, from {len(reproduction.run_ids)} runs; filter the runs with "
            f"tags.somlab.profile = '{reproduction.profile}'."
        )
        found = client.search_runs(
            [exp],
            f"tags.`somlab.type` = 'report' and tags.`somlab.profile` = '{reproduction.profile}'",
            order_by=["attributes.start_time ASC"],
            max_results=1,
        )
        run_id = found[0].info.run_id if found else None
    if run_id is None:
        run_id = create_run(exp, name, tags, client).info.run_id
        if reproduction is not None:
            for key, value in reproduction.plan.items():
                client.log_param(run_id, f"plan.{key}", value)
    else:
        client.update_run(run_id, status="RUNNING")
        for key, value in tags.items():
            client.set_tag(run_id, key, value)
    try:
        for result in results.values():
            for path in result_paths(result):
                client.log_artifact(run_id, str(path), artifact_path="figures")
        client.log_artifact(run_id, str(report))
        client.log_artifact(run_id, str(report_json))
        with tempfile.TemporaryDirectory() as tmp:  # the report as one page, figures inside
            client.log_artifact(run_id, str(write_report_page(report, Path(tmp))))
        if reproduction is not None:
            client.log_dict(run_id, reproduction.plan, "plan.json")
        rows = [
            {
                "id": c.id,
                "verdict": c.verdict,
                "claim": c.claim,
                "checks_passed": sum(bool(v) for v in c.checks.values()),
                "checks": len(c.checks),
                "missing": len(c.missing),
            }
            for c in claims
        ]
        client.log_table(run_id, pd.DataFrame(rows), artifact_file="claims.json")
        step = len(client.get_metric_history(run_id, "report/claims_hold"))
        verdicts = [c.verdict for c in claims]
        metrics = {
            "report/claims_hold": sum(v == "holds" for v in verdicts),
            "report/claims_fail": sum(v == "does not hold" for v in verdicts),
            "report/figures_missing": sum(bool(result_missing(r)) for r in results.values()),
        }
        for key, value in metrics.items():
            client.log_metric(run_id, key, value, step=step)
        if reproduction is not None:
            for source in reproduction.run_ids:
                client.set_tag(source, "somlab.profile", reproduction.profile)
                client.set_tag(source, "somlab.report_run", run_id)
    except Exception:
        client.set_terminated(run_id, status="FAILED")
        raise
    client.set_terminated(run_id, status="FINISHED")
    return run_id
