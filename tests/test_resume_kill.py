"""A real training process killed with SIGKILL, or stopped with SIGTERM, and resumed with
``somlab train --resume`` ends with the parameters and metrics of an uninterrupted run of
the same seed. A SIGKILLed run, left RUNNING by the dead process, is known as stale (not
alive, not finished) until then; a SIGTERMed one stops on a batch boundary, KILLED."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time

import mlflow
import pytest

from somlab import tracking
from tests.cli_helpers import set_options

ARGS = [
    "train",
    "--game",
    "coin",
    "--model",
    "nom",
    "--seed",
    "3",
    "--episodes",
    "480",
    *set_options(
        "train.batch_size=8",
        "train.log_every=16",
        "train.checkpoint_every=32",
        "net.hidden_size=8",
        "train.ppo_epochs=1",
        "train.threads=1",
    ),
]


def somlab(home, *args, wait=True):
    env = dict(os.environ, SOMLAB_HOME=str(home), OMP_NUM_THREADS="1")
    env.pop("MLFLOW_TRACKING_URI", None)
    cmd = [sys.executable, "-m", "somlab.cli", *args]
    if not wait:
        return subprocess.Popen(
            cmd, env=env, cwd=home, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
    return subprocess.run(cmd, env=env, cwd=home, capture_output=True, text=True, timeout=600)


def store(home):
    from mlflow.tracking import MlflowClient

    return MlflowClient(f"sqlite:///{home / 'mlflow.db'}")


def checkpoint(home, run_id):
    import torch

    path = home / "mlartifacts" / "coin" / run_id / "artifacts" / "checkpoints" / "latest.pt"
    return torch.load(path, weights_only=True)


def param_hash(home, run_id):
    state = checkpoint(home, run_id)
    h = hashlib.sha256()
    for agent in state["agents"]:
        for name, tensor in sorted(agent.items()):
            h.update(name.encode() + tensor.numpy().tobytes())
    return h.hexdigest()


def history(client, run_id, key="train/reward"):
    return [
        (m.step, m.value)
        for m in sorted(client.get_metric_history(run_id, key), key=lambda m: (m.step, m.timestamp))
    ]


def wait_for_step(client, step: int = 80, within_s: float = 300) -> str | None:
    """The id of the run in ``client``'s store once it has logged ``train/reward`` at
    ``step`` or later (with ``ARGS``, past two checkpoints: mid-run), polled for at most
    ``within_s`` seconds; None if no run has started by then."""
    run_id = None
    deadline = time.time() + within_s
    while time.time() < deadline:
        time.sleep(0.2)
        runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
        if runs:
            run_id = runs[0].info.run_id
            steps = [s for s, _ in history(client, run_id)]
            if steps and max(steps) >= step:
                break
    return run_id


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of ``ARGS``: (home, run id)."""
    home = tmp_path_factory.mktemp("ref")
    store(home).search_experiments()
    ref = somlab(home, *ARGS)
    assert ref.returncode == 0, ref.stderr[-2000:]
    return home, ref.stdout.strip().splitlines()[-1].split()[-1]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["sigkill", "sigterm"])
def test_stop_then_resume_matches_uninterrupted(sig, reference, tmp_path, monkeypatch):
    """SIGKILL: the run is left RUNNING (stale) and resumes from its last periodic
    checkpoint. SIGTERM: the trainer stops after its current batch, checkpoints there and
    marks the run KILLED. Either way the resumed run equals the uninterrupted one."""
    ref_home, ref_id = reference
    home = tmp_path / "stopped"
    home.mkdir()
    store(home).search_experiments()  # create the store before the process touches it
    proc = somlab(home, *ARGS, wait=False)
    client = store(home)
    run_id = wait_for_step(client)  # stop after the second checkpoint, mid-run
    assert run_id is not None and proc.poll() is None, "the run finished before it was stopped"
    assert tracking.run_liveness(client.get_run(run_id)) == "alive"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    run = client.get_run(run_id)
    if sig == signal.SIGKILL:
        assert run.info.status == "RUNNING"  # left behind by the dead process
        assert tracking.run_liveness(run) == "stale"
        assert run.data.tags["somlab.pid"] == str(proc.pid)
        with monkeypatch.context() as m:  # the analysis's view: not a finished run
            m.setenv("MLFLOW_TRACKING_URI", "")
            m.setenv("SOMLAB_HOME", str(home))
            assert tracking.runs_frame("coin").empty
            assert list(tracking.runs_frame("coin", status=None).status) == ["RUNNING"]
            mlflow.set_tracking_uri(None)
    else:
        assert proc.returncode == 130, err[-2000:]
        assert run.info.status == "KILLED"
        stopped_at = checkpoint(home, run_id)["episodes_done"]["train"]
        assert 80 <= stopped_at < 480 and stopped_at % 8 == 0  # a batch boundary, mid-run

    resumed = somlab(home, "train", "--resume", run_id)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert client.get_run(run_id).info.status == "FINISHED"
    assert param_hash(home, run_id) == param_hash(ref_home, ref_id)
    got, want = history(client, run_id), history(store(ref_home), ref_id)
    steps = [s for s, _ in got]
    assert steps == sorted(set(steps)), "metric steps repeated or out of order"
    assert got == want


def test_resume_of_a_finished_or_unknown_run_is_a_one_line_error(tmp_path):
    out = somlab(tmp_path, "train", "--resume", "0" * 32)
    assert out.returncode == 2
    assert out.stderr.strip().startswith("somlab: error:")
    assert len(out.stderr.strip().splitlines()) == 1
