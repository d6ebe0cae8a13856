"""Stopping ``somlab reproduce --workers 2`` (the ``smoke`` profile, a real MLflow store and
Optuna journal in a temporary folder): a SIGTERM or SIGINT to the parent's PID, or a
terminal's Ctrl-C to its whole process group, stops every worker after its current batch;
the parent ends with one line on what was saved and no traceback, no process it started
survives, and a restart says what it continues."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time

import psutil
import pytest

from tests.cli_helpers import MODULE, run_somlab, somlab_env


def _wait_for(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.5)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("signum", "to_group"),
    [(signal.SIGTERM, False), (signal.SIGINT, False), (signal.SIGINT, True)],
    ids=["SIGTERM-to-pid", "SIGINT-to-pid", "ctrl-c-to-group"],
)
def test_a_signal_to_the_parent_stops_every_worker_and_leaves_no_process(
    tmp_path, signum, to_group
):
    parent = subprocess.Popen(
        [*MODULE, "reproduce", "--profile", "smoke", "--workers", "2"],
        cwd=tmp_path,
        env=somlab_env(tmp_path),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own group: the Ctrl-C case signals only it
    )
    try:
        journal = tmp_path / "optuna.journal"
        # signalled once a job has finished: the workers are in the queue's work
        _wait_for(
            lambda: journal.exists() and '"run_id"' in journal.read_text(),
            300,
            "the first finished job",
        )
        children = psutil.Process(parent.pid).children(recursive=True)
        assert len(children) >= 2, children  # the two workers (and multiprocessing's tracker)
        if to_group:
            os.killpg(parent.pid, signum)
        else:
            os.kill(parent.pid, signum)
        out, err = parent.communicate(timeout=300)
    finally:
        if parent.poll() is None:
            os.killpg(parent.pid, signal.SIGKILL)
            parent.wait()

    assert parent.returncode == 130, err[-3000:]
    # a child may still be exiting as the parent returns (multiprocessing's resource
    # tracker ends once the last pipe to it closes): a few seconds to be gone, not minutes
    _, survivors = psutil.wait_procs(children, timeout=10)
    assert survivors == [], f"left behind: {[(c.pid, c.status()) for c in survivors]}"
    assert "Traceback" not in err, err[-3000:]
    assert "failed with" not in err and "SpawnProcess" not in err, err[-3000:]
    lines = [line for line in err.replace("\r", "\n").splitlines() if line.strip()]
    stopped = [line for line in lines if line.startswith("somlab: stopped:")]
    assert stopped == [lines[-1]], lines[-5:]  # one line, the last, says what was saved
    finished = int(re.search(r"; (\d+) of \d+ runs finished", stopped[0]).group(1))
    assert finished >= 1

    again = run_somlab(tmp_path, "reproduce", "--profile", "smoke", "--dry-run", timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    line = re.search(
        r"^(\d+) finished, (\d+) resumed from their checkpoints, (\d+) to go$",
        again.stdout,
        re.MULTILINE,
    )
    assert line, again.stdout
    done, resumed, fresh = map(int, line.groups())
    assert done == finished
    checkpointed = stopped[0].count(" episodes")  # "KEY at N of M episodes" per saved run
    assert resumed == checkpointed
    assert done + resumed + fresh == int(re.search(r"smoke: (\d+) runs", again.stdout).group(1))
