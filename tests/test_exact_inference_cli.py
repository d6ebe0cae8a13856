"""End to end: ``somlab train`` and ``somlab eval`` of SOM with ``inference.method=exact``.

The console script against a real MLflow store in a temporary folder (the helpers of
tests/test_cli.py: ``SOMLAB_HOME`` = the folder, no ``MLFLOW_TRACKING_URI``), no mocks: the
run finishes, logs the method as a param and SOM's inference metrics at every point, and
its evaluation plays with exact inference too (the config it loads). A bad method is one
line on stderr and exit status 2, with no run written.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from tests.test_cli import (
    assert_one_line_error,
    client,
    count,
    history,
    run_id_of,
    somlab,
)

TRAIN = ["train", "--game", "coin", "--model", "som", "--episodes", "64"]
SETS = ["inference.method=exact", "train.batch_size=32", "train.log_every=32"]


@pytest.mark.slow
def test_train_and_eval_som_with_exact_inference(tmp_path: Path):
    proc = somlab(tmp_path, *TRAIN, *(a for s in SETS for a in ("--set", s)))
    run_id = run_id_of(proc)
    c = client(tmp_path)
    run = c.get_run(run_id)
    assert run.info.status == "FINISHED"
    assert run.data.params["inference.method"] == "exact"
    accuracy = history(c, run_id, "som/inference_acc")
    assert [step for step, _ in accuracy] == [32, 64]
    assert all(0 <= value <= 1 for _, value in accuracy)
    t_inf = history(c, run_id, "som/t_inf_mean")
    assert [step for step, _ in t_inf] == [32, 64]
    assert all(math.isnan(v) or 1 <= v <= 20 for _, v in t_inf)  # a game step of Coin

    proc = somlab(tmp_path, "eval", run_id, "--episodes", "20")
    eval_id = run_id_of(proc)
    evaluation = c.get_run(eval_id)
    assert evaluation.info.status == "FINISHED"
    assert evaluation.data.params["inference.method"] == "exact"
    assert 0 <= evaluation.data.metrics["eval/som/inference_acc"] <= 1


def test_a_bad_method_is_one_line_and_exit_2(tmp_path: Path):
    proc = somlab(tmp_path, *TRAIN, "--set", "inference.method=bayes")
    assert_one_line_error(
        proc.returncode, proc.stderr, "inference.method must be 'sgd' or 'exact', got 'bayes'"
    )
    assert count(tmp_path, "runs") in (None, 0)
