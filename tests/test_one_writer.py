"""One writer per run: a run is claimed (an MLflow param, which the store lets only one
process log with its value) before anything is trained into it, so two ``--resume`` of one
stale run started together give one writer, and the other is refused with one line. The
atomic save's sweep of leftover temporary files removes only those of dead processes."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from somlab import tracking
from tests.cli_helpers import assert_one_line_error
from tests.test_resume_kill import ARGS, history, somlab, store, wait_for_step


@pytest.mark.slow
def test_two_resumes_started_together_give_exactly_one_writer(tmp_path):
    home = tmp_path / "race"
    home.mkdir()
    store(home).search_experiments()
    proc = somlab(home, *ARGS, wait=False)
    client = store(home)
    run_id = wait_for_step(client)  # SIGKILL mid-run, after a checkpoint: a stale run
    assert run_id is not None and proc.poll() is None, "the run finished before it was killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert tracking.run_liveness(client.get_run(run_id)) == "stale"

    first = somlab(home, "train", "--resume", run_id, wait=False)
    second = somlab(home, "train", "--resume", run_id, wait=False)  # well within 1 s
    outcomes = [p.communicate(timeout=600) + (p.returncode,) for p in (first, second)]
    codes = sorted(code for _, _, code in outcomes)
    assert codes == [0, 2], [err[-2000:] for _, err, _ in outcomes]
    _, refused_err, _ = next(o for o in outcomes if o[2] == 2)
    assert_one_line_error(2, refused_err, run_id)

    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    claims = sorted(k for k in run.data.params if k.startswith(tracking.CLAIM_PREFIX))
    assert claims == ["somlab.resume.0"]  # one claim: the winner's
    winner = next(p for p, o in zip((first, second), outcomes, strict=True) if o[2] == 0)
    assert run.data.params["somlab.resume.0"].split()[1] == str(winner.pid)
    for key in ("train/reward", "coin/self"):
        steps = [s for s, _ in history(client, run_id, key)]
        assert steps == sorted(set(steps)), f"{key}: a step logged twice or out of order"
        assert steps[-1] == 480


def test_a_claimed_run_is_refused_while_its_claimant_lives(somlab_home):
    from somlab.config import RunConfig

    config = RunConfig(game="coin", model="nom", episodes=8)
    run = tracking.TrainingRun(config)
    run.end("KILLED")
    tracking.claim_run(run.run_id)  # this process: resume.0
    with pytest.raises(tracking.RunBusy, match=f"run {run.run_id} is being continued by pid"):
        tracking.claim_run(run.run_id)  # still alive: refused, nothing logged
    params = tracking.get_run(run.run_id).data.params
    assert [k for k in params if k.startswith(tracking.CLAIM_PREFIX)] == ["somlab.resume.0"]


def test_the_sweep_removes_only_the_temp_files_of_dead_processes(tmp_path):
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    try:
        folder = tmp_path / "checkpoints"
        folder.mkdir()
        writing = folder / f".latest.pt.{live.pid}-0123abcd.tmp"  # another writer, mid-write
        for name in (writing.name, f".latest.pt.{dead.pid}-4567ef01.tmp", ".latest.pt.89ab.tmp"):
            (folder / name).write_bytes(b"half a checkpoint")
        tracking.save_atomically({"x": 1}, folder / "latest.pt")
        assert sorted(p.name for p in folder.iterdir()) == sorted([writing.name, "latest.pt"])
    finally:
        live.kill()
        live.wait()
