"""A store that cannot be used is not a server that is away: a read-only or full SQLite
store (and its artifacts folder) fails at once with one line naming the path and the cause,
where MLflow's TEMPORARILY_UNAVAILABLE once kept ``create_run`` retrying for the 900 s of
``SOMLAB_SERVER_OUTAGE_S``; an unreachable tracking server fails within that limit, with
one line. Real stores, real child processes; the read-only and full folders are a
read-only bind mount and a small tmpfs (root), or the folder's mode (anyone else)."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest

from tests.cli_helpers import assert_one_line_error, run_somlab
from tests.test_servers import free_port

pytestmark = pytest.mark.slow
QUICK_S = 120  # far below the 900 s outage limit: a child's start on a busy machine, then one try
TRAIN = ("train", "--game", "coin", "--model", "nom", "--episodes", "16")


def mount(*args: str) -> bool:
    return subprocess.run(["mount", *args], capture_output=True).returncode == 0


def tmpfs_at(folder: Path, size: str) -> None:
    """Makes ``folder`` and mounts a tmpfs of ``size`` (``mount``'s spelling) on it, for a
    disk that fills up; skips the test unless root may mount it."""
    if os.getuid() != 0:
        pytest.skip("a full disk needs a tmpfs mount (root)")
    folder.mkdir()
    if not mount("-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)):
        pytest.skip("cannot mount a tmpfs here")


def trained(home: Path) -> str:
    """A short NOM run (:data:`TRAIN`) in ``home``'s store; its run id."""
    done = run_somlab(home, *TRAIN)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout.strip().splitlines()[-1].split()[-1]


def assert_refused_at_once(home: Path, run_id: str, causes: tuple[str, ...]) -> None:
    """A new run (:data:`TRAIN`) and an evaluation of ``run_id`` in ``home`` each fail
    within :data:`QUICK_S` with one line naming ``home`` and one of ``causes``."""
    for args in (TRAIN, ("eval", run_id, "--episodes", "8")):
        start = time.monotonic()
        refused = run_somlab(home, *args, timeout=QUICK_S)
        assert time.monotonic() - start < QUICK_S
        assert_one_line_error(refused.returncode, refused.stderr, str(home))
        assert any(cause in refused.stderr for cause in causes), refused.stderr


@pytest.fixture
def read_only_home(tmp_path):
    """A project folder with a store and a finished run, then made read-only; the run id."""
    home = tmp_path / "home"
    home.mkdir()
    run_id = trained(home)
    if os.getuid() == 0:
        if not (
            mount("--bind", str(home), str(home)) and mount("-o", "remount,bind,ro", str(home))
        ):
            pytest.skip("cannot make a read-only bind mount here")
        yield home, run_id
        subprocess.run(["umount", str(home)], check=True)
    else:
        for path in [home, *home.rglob("*")]:
            path.chmod(path.stat().st_mode & ~0o222)
        yield home, run_id
        for path in [home, *home.rglob("*")]:
            path.chmod(path.stat().st_mode | 0o200)


def test_a_read_only_store_fails_at_once_with_one_line(read_only_home):
    home, run_id = read_only_home
    assert_refused_at_once(home, run_id, causes=("readonly", "Read-only"))


@pytest.fixture
def full_home(tmp_path):
    """A project folder on a 64 MB tmpfs with a store and a finished run, then filled up."""
    home = tmp_path / "full"
    tmpfs_at(home, "64m")
    try:
        run_id = trained(home)
        with open(home / "filler", "wb") as filler:  # every free block
            try:
                while True:
                    filler.write(b"\0" * 65536)
                    filler.flush()
            except OSError:
                pass
        yield home, run_id
    finally:
        subprocess.run(["umount", str(home)], check=True)


def test_a_full_store_fails_at_once_with_one_line(full_home):
    home, run_id = full_home
    assert_refused_at_once(home, run_id, causes=("full", "No space left"))


def test_an_unreachable_server_fails_within_the_outage_limit_with_one_line(tmp_path):
    uri = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    for args in (TRAIN, ("eval", "0123456789abcdef0123456789abcdef", "--episodes", "8")):
        start = time.monotonic()
        away = run_somlab(
            tmp_path, *args, MLFLOW_TRACKING_URI=uri, SOMLAB_SERVER_OUTAGE_S="8", timeout=QUICK_S
        )
        took = time.monotonic() - start
        lines = away.stderr.splitlines()
        assert away.returncode == 1, away.stderr[-3000:]
        assert len(lines) == 1, away.stderr[-3000:]
        assert lines[0].startswith(f"somlab: the tracking server {uri} has not answered for ")
        assert "the limit is 8 s" in lines[0]
        assert 8 <= took < 8 + 60, took  # the limit, plus the child's start


@pytest.fixture
def full_artifacts(somlab_home):
    """``somlab_home`` whose artifacts folder is a 2 MB tmpfs (the store beside it is not)."""
    folder = somlab_home / "mlartifacts"
    tmpfs_at(folder, "2m")
    yield somlab_home
    subprocess.run(["umount", str(folder)], check=True)


def fill(folder: Path, leave: int) -> None:
    """Takes every free block of ``folder``'s disk but ``leave`` bytes."""
    import shutil

    with open(folder / "filler", "wb") as filler:
        filler.write(b"\0" * max(0, shutil.disk_usage(folder).free - leave))


def test_a_full_disk_mid_run_keeps_the_last_checkpoint_and_says_so(full_artifacts, capsys):
    import hashlib

    import mlflow

    from somlab import tracking, train
    from somlab.runs import train_run
    from tests.test_reliability import tiny

    trainer = train.Trainer(tiny(episodes=8))
    trainer.run()
    good = trainer.state_dict()
    run = tracking.TrainingRun(tiny(episodes=8))
    run.log_checkpoint(good)
    latest = next((full_artifacts / "mlartifacts").rglob("latest.pt"))
    before = hashlib.sha256(latest.read_bytes()).hexdigest()
    fill(full_artifacts / "mlartifacts", leave=latest.stat().st_size // 2)
    with pytest.raises(tracking.DiskFull) as full:
        run.log_checkpoint(dict(good, episodes_done={"train": 16}))
    run.end("KILLED")
    assert str(full.value).startswith(f"no space left on {latest.parent}: ")
    assert " MB needed, " in str(full.value)
    assert hashlib.sha256(latest.read_bytes()).hexdigest() == before  # the last good one
    assert sorted(p.name for p in latest.parent.iterdir()) == ["latest.pt"]  # no temp file

    # a run whose periodic checkpoint meets the full disk ends FAILED, tagged, in one line
    started = []
    with pytest.raises(tracking.DiskFull, match="no space left on .*MB needed"):
        train_run(tiny(episodes=16), on_start=started.append)
    failed = mlflow.tracking.MlflowClient().get_run(started[0])
    assert failed.info.status == "FAILED"
    assert failed.data.tags[tracking.FAILURE_TAG].startswith("no space left on ")
