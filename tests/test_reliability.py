"""Faults injected into real runs against a real MLflow store, and what survives them: a
checkpoint write that fails halfway (a full disk, a signal), SIGTERM to a real training
process, a run left RUNNING by a process that is gone, and a NaN in training.

(tests/test_resume_kill.py kills a real process with SIGKILL and resumes it bit-exactly.)
"""

from __future__ import annotations

import errno
import hashlib
import io
import itertools
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import psutil
import pytest
import torch
from mlflow.tracking import MlflowClient

from somlab import cli, learner, tracking, train
from somlab.config import RunConfig, apply_overrides

SMALL = [
    "train.batch_size=4",
    "train.ppo_minibatches=1",
    "train.ppo_epochs=1",
    "train.log_every=4",
    "train.checkpoint_every=8",
    "inference.num_steps=1",
    "net.hidden_size=8",
    "train.threads=1",
]


def tiny(episodes: int = 32, seed: int = 0) -> RunConfig:
    return apply_overrides(RunConfig(game="coin", model="nom", seed=seed, episodes=episodes), SMALL)


@pytest.fixture(scope="module")
def home(tmp_path_factory) -> Path:
    """One store for the module (each test makes its own runs in it)."""
    folder = tmp_path_factory.mktemp("home")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", "")
        mp.setenv("SOMLAB_HOME", str(folder))
        tracking.setup()
        mlflow.set_tracking_uri(None)
    return folder


@pytest.fixture
def project(home, monkeypatch) -> Path:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "")
    monkeypatch.setenv("SOMLAB_HOME", str(home))
    monkeypatch.chdir(home)
    tracking.setup()
    yield home
    mlflow.set_tracking_uri(None)


def checkpoint_dir(home: Path, run_id: str) -> Path:
    return home / "mlartifacts" / "coin" / run_id / "artifacts" / "checkpoints"


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main_exit(argv: list[str]) -> int:
    try:
        return cli.main(argv)
    except SystemExit as stop:
        return stop.code


# --------------------------------------------------------------------------- atomic checkpoints
@pytest.mark.parametrize(
    ("uri", "folder"),
    [
        ("file:///tmp/a%20b/artifacts", Path("/tmp/a b/artifacts")),
        ("file://localhost/tmp/x", Path("/tmp/x")),
        ("/tmp/plain", Path("/tmp/plain")),
        ("s3://bucket/1/abc/artifacts", None),
        ("mlflow-artifacts:/1/abc/artifacts", None),
        ("file://otherhost/tmp/x", None),
    ],
)
def test_only_local_artifact_stores_are_written_in_place(uri, folder):
    assert tracking.local_artifact_dir(uri) == folder


@pytest.mark.parametrize(
    "fault",
    [OSError(errno.ENOSPC, "No space left on device"), KeyboardInterrupt("signal 15")],
    ids=["disk-full", "signal"],
)
def test_a_checkpoint_write_failing_halfway_leaves_the_previous_one(project, monkeypatch, fault):
    trainer = train.Trainer(tiny(episodes=8))
    trainer.run()
    good = trainer.state_dict()
    run = tracking.TrainingRun(tiny(episodes=8))
    run.log_checkpoint(good)
    latest = checkpoint_dir(project, run.run_id) / "latest.pt"
    before = digest(latest)
    real_save = torch.save

    def save_half_then_fail(obj, f, *args, **kwargs):
        whole = io.BytesIO()
        real_save(obj, whole, *args, **kwargs)
        f.write(whole.getvalue()[: len(whole.getvalue()) // 2])
        raise fault

    newer = dict(good, episodes_done={"train": 16})
    with monkeypatch.context() as patch:
        patch.setattr(torch, "save", save_half_then_fail)
        with pytest.raises(type(fault)):
            run.log_checkpoint(newer)
    run.end("KILLED")

    assert digest(latest) == before
    assert sorted(p.name for p in latest.parent.iterdir()) == ["latest.pt"]  # no temp file
    _, state = tracking.load_checkpoint(run.run_id)
    assert state["episodes_done"] == {"train": 8}
    assert state["run_id"] == run.run_id
    for saved, kept in zip(good["agents"], state["agents"], strict=True):
        assert all(torch.equal(saved[k], kept[k]) for k in saved)


def test_a_write_killed_outright_leaves_a_temp_file_the_next_write_removes(project):
    trainer = train.Trainer(tiny(episodes=4))
    run = tracking.TrainingRun(tiny(episodes=4))
    folder = checkpoint_dir(project, run.run_id)
    folder.mkdir(parents=True)
    (folder / ".latest.pt.0123abcd.tmp").write_bytes(b"half a checkpoint")  # SIGKILL mid-write
    run.log_checkpoint(trainer.state_dict())
    run.end()
    assert sorted(p.name for p in folder.iterdir()) == ["latest.pt"]
    tracking.load_checkpoint(run.run_id)


def test_a_checkpoint_holds_everything_a_resume_needs(project):
    trainer = train.Trainer(tiny(episodes=8))
    trainer.run()
    run = tracking.TrainingRun(tiny(episodes=8))
    run.log_checkpoint(trainer.state_dict())
    run.end()
    _, state = tracking.load_checkpoint(run.run_id)
    assert set(state) >= tracking.CHECKPOINT_KEYS
    assert state["episodes_done"] == {"train": 8}
    assert torch.equal(state["generator_state"], trainer.generator.get_state())
    assert torch.equal(state["torch_rng_state"], torch.get_rng_state())
    assert len(state["optimizers"]) == len(state["agents"]) == 2
    assert state["optimizers"][0]["state"], "no Adam moments after training"


# --------------------------------------------------------------------------- liveness
def test_run_liveness_tells_live_runs_from_stale_and_ended_ones(project):
    client = MlflowClient(tracking.setup())
    exp = tracking.experiment_id("coin")
    me = tracking.owner_tags()
    gone = subprocess.Popen([sys.executable, "-c", ""])
    gone.wait()
    zombie = subprocess.Popen(["true"])
    deadline = time.time() + 30
    while psutil.Process(zombie.pid).status() != psutil.STATUS_ZOMBIE:  # exited, not reaped
        assert time.time() < deadline
        time.sleep(0.01)
    zombie_started = f"{psutil.Process(zombie.pid).create_time():.2f}"
    an_hour_ago = f"{time.time() - 2 * tracking.STALE_AFTER_S:.3f}"
    cases = {
        "this process": (me, None, "alive"),
        "a process that is gone": ({**me, "somlab.pid": str(gone.pid)}, None, "stale"),
        "a recycled pid": ({**me, "somlab.pid_started": "1.00"}, None, "stale"),
        "a zombie": (
            {**me, "somlab.pid": str(zombie.pid), "somlab.pid_started": zombie_started},
            None,
            "stale",
        ),
        "another host, recent heartbeat": ({**me, "somlab.host": "elsewhere"}, None, "alive"),
        "another host, old heartbeat": (
            {**me, "somlab.host": "elsewhere", tracking.HEARTBEAT_TAG: an_hour_ago},
            None,
            "stale",
        ),
        "finished": (me, "FINISHED", "finished"),
        "killed": (me, "KILLED", "killed"),
        "failed": (me, "FAILED", "failed"),
    }
    try:
        for name, (tags, end, expected) in cases.items():
            run_id = client.create_run(exp, tags=tags).info.run_id
            if end:
                client.set_terminated(run_id, end)
            assert tracking.run_liveness(client.get_run(run_id)) == expected, name
    finally:
        zombie.wait()


def test_resume_refuses_a_run_whose_process_is_alive(project, capsys):
    trainer = train.Trainer(tiny(episodes=4))
    run = tracking.TrainingRun(tiny(episodes=4))  # owned by this (live) process
    run.log_checkpoint(trainer.state_dict())
    try:
        assert main_exit(["train", "--resume", run.run_id]) == 2
    finally:
        run.end("KILLED")
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "still running" in lines[0], lines
    assert f"pid {os.getpid()} on {socket.gethostname()}" in lines[0]
    assert MlflowClient().get_run(run.run_id).info.status == "KILLED"  # left as it was


# --------------------------------------------------------------------------- NaN
def test_a_nan_fails_the_run_and_keeps_the_last_good_checkpoint(project, monkeypatch, capsys):
    """Episodes 1-12 train (a checkpoint at 8); the 4th batch's rewards are NaN, so its
    loss is; then ``--resume`` (a FAILED run is resumable) finishes the run from episode 8.
    """
    batches = itertools.count(1)
    real_play = learner.play_batch

    def poisoned(*args, **kwargs):
        rollout = real_play(*args, **kwargs)
        if next(batches) == 4:  # episodes 13-16
            rollout.rewards = torch.full_like(rollout.rewards, math.nan)
        return rollout

    monkeypatch.setattr(learner, "play_batch", poisoned)  # the pooled backend's rollout
    argv = ["train", "--game", "coin", "--model", "nom", "--seed", "5", "--episodes", "32"]
    argv += [a for s in SMALL for a in ("--set", s)]
    capsys.readouterr()
    assert main_exit(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "non-finite loss" in err[0], err
    run_id = err[0].split()[2]

    client = MlflowClient()
    run = client.get_run(run_id)
    assert run.info.status == "FAILED"
    assert tracking.run_liveness(run) == "failed"
    assert "non-finite loss" in run.data.tags["somlab.failure"]
    assert [m.step for m in client.get_metric_history(run_id, "train/reward")] == [4, 8, 12]
    _, state = tracking.load_checkpoint(run_id)
    assert state["episodes_done"] == {"train": 8}
    assert all(torch.isfinite(t).all() for agent in state["agents"] for t in agent.values())

    assert main_exit(["train", "--resume", run_id]) == 0
    assert client.get_run(run_id).info.status == "FINISHED"
    assert tracking.load_checkpoint(run_id)[1]["episodes_done"] == {"train": 32}
    steps = [m.step for m in client.get_metric_history(run_id, "train/reward")]
    assert steps == list(range(4, 33, 4))


# --------------------------------------------------------------------------- SIGTERM
def somlab(home: Path, *args: str) -> subprocess.Popen:
    """``python -m somlab.cli *args`` started in ``home`` (its store), not waited for."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env.update(SOMLAB_HOME=str(home), OMP_NUM_THREADS="1")
    return subprocess.Popen(
        [sys.executable, "-m", "somlab.cli", *args],
        cwd=home,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_sigterm_checkpoints_marks_killed_and_resume_finishes(project, capsys):
    """A real ``somlab train`` gets SIGTERM once it has a checkpoint: it exits 130, the run
    is KILLED with a loadable checkpoint, and ``somlab train --resume`` (here in-process:
    this process becomes the owner) finishes it. The budget (100 batches) is long beside
    the first checkpoint (2 batches), so the signal lands mid-run; the trainer stops after
    its current batch."""
    argv = ["train", "--game", "coin", "--model", "nom", "--seed", "9", "--episodes", "400"]
    argv += [a for s in SMALL for a in ("--set", s)]
    known = set(project.glob("mlartifacts/coin/*/artifacts/checkpoints/latest.pt"))
    proc = somlab(project, *argv)
    try:
        deadline = time.time() + 120
        new: set[Path] = set()
        while not new:
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            assert time.time() < deadline, "no checkpoint after 120 s"
            time.sleep(0.05)
            new = set(project.glob("mlartifacts/coin/*/artifacts/checkpoints/latest.pt")) - known
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err[-2000:]
    assert "marked KILLED" in err.strip().splitlines()[-1]
    (path,) = new
    run_id = path.parents[2].name

    client = MlflowClient()
    run = client.get_run(run_id)
    assert run.info.status == "KILLED"
    assert tracking.run_liveness(run) == "killed"
    assert run.data.tags["somlab.pid"] == str(proc.pid)
    _, state = tracking.load_checkpoint(run_id)
    killed_at = state["episodes_done"]["train"]
    assert killed_at >= 8

    capsys.readouterr()
    assert main_exit(["train", "--resume", run_id]) == 0
    assert f"run id: {run_id}" in capsys.readouterr().out
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    assert run.data.tags["somlab.pid"] == str(os.getpid())
    assert tracking.load_checkpoint(run_id)[1]["episodes_done"]["train"] > killed_at
