"""Every interrupt message says what actually happened (#32 item 9): a real ``somlab`` child
process, signalled by its pid at a known point, on a throwaway ``SOMLAB_HOME``; its last
line on stderr and what it left in the store are checked against each other."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.cli_helpers import MODULE, run_somlab, somlab_env

pytestmark = pytest.mark.slow

TINY = ("--set", "train.batch_size=32", "--set", "train.compile=off")


def _start(home: Path, logs: Path, *args: str, **env: str) -> subprocess.Popen:
    """``somlab *args`` as a child in ``home``, its stdout and stderr in files under
    ``logs`` (outside ``home``, so that ``home`` holds only what somlab wrote)."""
    logs.mkdir(exist_ok=True)
    return subprocess.Popen(
        [*MODULE, *args],
        cwd=home,
        env=somlab_env(home, **env),
        stdout=(logs / "stdout").open("w"),
        stderr=(logs / "stderr").open("w"),
        text=True,
    )


def _wait_for(child: subprocess.Popen, ready: Callable[[], bool], timeout: float = 240) -> None:
    """Waits until ``ready()``; fails if the child ends first or it takes ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not ready():
        assert child.poll() is None, f"the child ended first (exit {child.returncode})"
        assert time.monotonic() < deadline, "the child never reached the point to signal"
        time.sleep(0.5)


def _signal(child: subprocess.Popen, signum: int, logs: Path) -> tuple[int, str]:
    """Sends ``signum`` to the child by its pid; its exit status and its stderr."""
    child.send_signal(signum)
    code = child.wait(timeout=120)
    return code, (logs / "stderr").read_text()


def _runs(home: Path) -> list[tuple[str, str]]:
    """``(run name, status)`` of every MLflow run in ``home``'s store (none: no store yet,
    or one whose tables MLflow is still creating: the file appears before its schema)."""
    db = home / "mlflow.db"
    if not db.exists():
        return []
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
        if not con.execute("select 1 from sqlite_master where name = 'runs'").fetchone():
            return []
        return con.execute("select name, status from runs").fetchall()


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A project folder holding one tiny finished training run, and its id."""
    home = tmp_path_factory.mktemp("trained")
    done = run_somlab(home, "train", "--game", "coin", "--model", "nom", "--episodes", "64", *TINY)
    assert done.returncode == 0, done.stderr
    return home, done.stdout.strip().splitlines()[-1].removeprefix("run id: ")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["sigterm", "sigint"])
def test_a_stopped_eval_ends_its_run_killed_and_says_so(
    trained: tuple[Path, str], signum: int, tmp_path: Path
) -> None:
    home, run_id = trained
    before = len(_runs(home))
    child = _start(home, tmp_path, "eval", run_id, "--episodes", "50000000")
    _wait_for(child, lambda: len(_runs(home)) > before)  # the eval run exists, playing
    time.sleep(2)
    code, stderr = _signal(child, signum, tmp_path)
    assert code == 130, stderr
    line = stderr.strip().splitlines()[-1]
    assert line.startswith("somlab: stopped: the evaluation run "), line
    assert "was marked KILLED; nothing to resume, run it again" in line, line
    assert "checkpointed" not in stderr
    evals = [status for name, status in _runs(home)[before:] if name.endswith("-eval")]
    assert evals == ["KILLED"]  # not FAILED, and not left RUNNING


@pytest.mark.parametrize("when", ["at-start", "in-probe"])
def test_a_stopped_dry_run_says_it_wrote_nothing(when: str, tmp_path: Path) -> None:
    home, logs = tmp_path / "home", tmp_path / "logs"
    home.mkdir()
    child = _start(home, logs, "reproduce", "--profile", "quick", "--dry-run")
    needle = "profile quick:" if when == "at-start" else "measuring throughput"
    _wait_for(child, lambda: needle in (logs / "stdout").read_text())
    code, stderr = _signal(child, signal.SIGTERM, logs)
    assert code == 130, stderr
    assert stderr.strip().splitlines()[-1] == (
        "somlab: stopped: a dry run writes nothing, and nothing was written"
    )
    assert sorted(p.name for p in home.iterdir()) == []  # no store, no queue, no figures


def test_a_train_stopped_before_its_run_exists_says_nothing_was_checkpointed(
    tmp_path: Path,
) -> None:
    """A tracking store that does not answer (here a closed port; before #32 item 2, a
    read-only SQLite store too) keeps ``train`` retrying before any run exists: stopped
    there, it has nothing to checkpoint and must not claim it has."""
    home, logs = tmp_path / "home", tmp_path / "logs"
    home.mkdir()
    args = ("train", "--game", "coin", "--model", "nom", "--episodes", "64", *TINY)
    env = {"MLFLOW_TRACKING_URI": "http://127.0.0.1:9", "SOMLAB_SERVER_OUTAGE_S": "300"}
    child = _start(home, logs, *args, **env)
    _wait_for(child, lambda: '"game"' in (logs / "stdout").read_text())  # config printed
    time.sleep(3)  # retrying the server
    code, stderr = _signal(child, signal.SIGTERM, logs)
    assert stderr.strip().splitlines()[-1] == (
        "somlab: stopped before the run was made: nothing was trained or checkpointed"
    ), stderr
    assert code == 130, stderr


def test_a_stopped_train_names_its_checkpointed_killed_run(tmp_path: Path) -> None:
    home, logs = tmp_path / "home", tmp_path / "logs"
    home.mkdir()
    args = ("train", "--game", "coin", "--model", "nom", "--episodes", "10000000", *TINY)
    child = _start(home, logs, *args, "--set", "train.log_every=32")
    _wait_for(child, lambda: bool(_runs(home)))
    time.sleep(3)
    code, stderr = _signal(child, signal.SIGTERM, logs)
    assert code == 130, stderr
    (name, status), *_ = _runs(home)
    assert status == "KILLED"
    with sqlite3.connect(f"file:{home / 'mlflow.db'}?mode=ro", uri=True) as con:
        (run_id,) = con.execute("select run_uuid from runs").fetchone()
    assert stderr.strip().splitlines()[-1] == (
        f"somlab: stopped: run {run_id} was checkpointed and marked KILLED "
        f"(somlab train --resume {run_id} continues it)"
    )
    assert list(home.glob(f"mlartifacts/*/{run_id}/artifacts/checkpoints/latest.pt"))
