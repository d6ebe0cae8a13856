"""The ``smoke`` profile of ``somlab reproduce`` end to end, on a real local MLflow store and
a real Optuna journal in a temporary folder: every figure and the report exist, the report's
numbers equal those recomputed from the runs, and a re-run duplicates nothing."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest

from analysis import FIGURES
from somlab.reproduce import plan


def somlab(home, *args):
    env = dict(os.environ, SOMLAB_HOME=str(home), OMP_NUM_THREADS="1")
    env.pop("MLFLOW_TRACKING_URI", None)
    return subprocess.run(
        [sys.executable, "-m", "somlab.cli", *args],
        env=env,
        cwd=home,
        capture_output=True,
        text=True,
        timeout=1200,
    )


def final(values: list[float]) -> float:
    """The report's definition: mean of the last 10% of logged points (at least one)."""
    n = max(1, math.ceil(0.1 * len(values)))
    return sum(values[-n:]) / n


@pytest.mark.slow
def test_smoke_profile_end_to_end(tmp_path):
    from mlflow.tracking import MlflowClient

    out = somlab(tmp_path, "reproduce", "--profile", "smoke", "--figures-dir", "figs")
    assert out.returncode == 0, out.stderr[-3000:]
    figs = tmp_path / "figs"
    for name in FIGURES:
        assert (figs / f"{name}.png").stat().st_size > 0, name
        assert (figs / f"{name}.pdf").stat().st_size > 0, name
    assert "## " in (figs / "REPORT.md").read_text()
    report = json.loads((figs / "report.json").read_text())
    assert report["claims"], "no claims measured"

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    checked = 0
    for claim in report["claims"]:
        for key, value in claim["values"].items():
            if not (key.startswith("reward/") and isinstance(value, dict) and value.get("run_ids")):
                continue
            per_run = []
            for run_id in value["run_ids"]:
                hist = sorted(
                    client.get_metric_history(run_id, "train/reward"), key=lambda m: m.step
                )
                per_run.append(final([m.value for m in hist]))
            assert per_run == pytest.approx(value["per_run"]), (claim["id"], key)
            assert sum(per_run) / len(per_run) == pytest.approx(value["mean"])
            checked += 1
    assert checked >= 4

    # every job ran exactly once; a re-run has nothing left and adds no training run
    exps = [e.experiment_id for e in client.search_experiments()]
    runs = client.search_runs(exps, "tags.`somlab.type` = 'train'", max_results=10_000)
    keys = [r.data.tags["somlab.job"] for r in runs]
    assert sorted(keys) == sorted(j.key for j in plan("smoke") if j.kind == "train")
    again = somlab(tmp_path, "reproduce", "--profile", "smoke", "--figures-dir", "figs")
    assert again.returncode == 0, again.stderr[-3000:]
    assert ", 0 left" in again.stdout
    runs_after = client.search_runs(exps, "tags.`somlab.type` = 'train'", max_results=10_000)
    assert len(runs_after) == len(runs)


def test_the_inference_steps_sweep_runs_each_game_around_its_own_default():
    # the main SOM runs are the sweep's points at the game's default (Recipe 5, else 10)
    jobs = [j for j in plan("paper") if j.kind == "train" and j.model == "som" and j.seed == 0]
    for game, default in (("coin", 10), ("door", 10), ("recipe", 5)):
        steps = sorted(
            j.config().num_inference_steps
            for j in jobs
            if j.game == game and dict(j.tags).get("somlab.sweep") == "ninf"
        )
        assert steps == [1, 5, 10, 20], game
        main = [
            j for j in jobs if j.game == game and "inference.num_steps" not in dict(j.overrides)
        ]
        assert {j.config().num_inference_steps for j in main} == {default}
