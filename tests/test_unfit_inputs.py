"""Inputs that are readable but do not fit, and what killed commands leave behind: a
checkpoint that loads but does not fit its run (``eval`` and ``replay``), a hand-edited
export manifest with wrong types (``figures --runs``), the leftovers of a killed ``export``
and a killed ``eval``. Each is one line and exit status 2, or cleaned by the next run."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from somlab import tracking
from tests.cli_helpers import assert_one_line_error, main_exit

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--game", "coin", "--model", "nom", "--episodes", "16", "--set", "train.batch_size=8",
        "--set", "net.hidden_size=8", "--set", "train.ppo_epochs=1"]  # fmt: skip


def trained(capsys) -> str:
    assert main_exit(["train", *TINY]) == 0
    return capsys.readouterr().out.strip().splitlines()[-1].split()[-1]


def checkpoint_path(home: Path, run_id: str) -> Path:
    return home / "mlartifacts" / "coin" / run_id / "artifacts" / "checkpoints" / "latest.pt"


def dead_pid() -> int:
    done = subprocess.Popen([sys.executable, "-c", "pass"])
    done.wait()
    return done.pid


UNFIT = {
    "no agents": lambda s: s.update(agents=[]),
    "agents a number": lambda s: s.update(agents=5),
    "a weight of the wrong shape": lambda s: s["agents"][0].update(
        {k: torch.zeros(3, 3) for k in list(s["agents"][0])[:1]}
    ),
    "sized for another game": lambda s: s.update(net_dims={**s["net_dims"], "obs_dim": 7}),
}


@pytest.mark.parametrize("change", list(UNFIT), ids=list(UNFIT))
def test_a_checkpoint_that_loads_but_does_not_fit_is_one_line_in_eval_and_replay(
    somlab_home, capsys, change
):
    run_id = trained(capsys)
    path = checkpoint_path(somlab_home, run_id)
    state = torch.load(path, weights_only=True)
    UNFIT[change](state)
    torch.save(state, path)
    for argv in (["eval", run_id, "--episodes", "4"], ["replay", run_id]):
        code = main_exit(argv)
        assert_one_line_error(code, capsys.readouterr().err, "does not fit the run's config")
    evals = tracking.runs_frame("coin", run_type="eval", status=None)
    assert evals.empty  # refused before the eval run was made
    assert not (somlab_home / "replays").exists()


@pytest.fixture
def export_copy(tmp_path):
    copy = tmp_path / "export"
    shutil.copytree(ROOT / "docs" / "results" / "quick" / "export", copy)
    return copy


BAD_MANIFESTS = {
    "files a list": lambda m: m.update(files=[]),
    "a file entry a number": lambda m: m["files"].update({"runs.csv.gz": 3}),
    "a digest a number": lambda m: m["files"]["runs.csv.gz"].update(sha256=3),
    "eval_traces a list": lambda m: m.update(eval_traces=[]),
    "trace columns a list": lambda m: m["eval_traces"].update(columns=[]),
    "a run's trace columns text": lambda m: m["eval_traces"].update(columns={"abc": "x"}),
    "counts text": lambda m: m.update(counts="many"),
}


@pytest.mark.parametrize("edit", list(BAD_MANIFESTS), ids=list(BAD_MANIFESTS))
def test_a_manifest_with_wrong_types_is_an_export_error(export_copy, tmp_path, capsys, edit):
    manifest = json.loads((export_copy / "manifest.json").read_text())
    BAD_MANIFESTS[edit](manifest)
    (export_copy / "manifest.json").write_text(json.dumps(manifest))
    code = main_exit(["figures", "--runs", str(export_copy), "--out", str(tmp_path / "f")])
    assert_one_line_error(code, capsys.readouterr().err, str(export_copy))
    assert not (tmp_path / "f").exists()


def test_a_killed_exports_leftovers_are_removed_by_the_next_export(somlab_home, capsys):
    trained(capsys)
    out = somlab_home / "export"
    killed = somlab_home / f".export.{dead_pid()}-0123abcd.tmp"  # SIGKILLed mid-write
    older = somlab_home / ".export.89abcdef.tmp"  # from before the pid was in the name
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        busy = somlab_home / f".export.{live.pid}-4567ef01.tmp"  # another export, writing
        for folder in (killed, older, busy):
            folder.mkdir()
            (folder / "runs.csv.gz").write_bytes(b"half")
        assert main_exit(["export", "--out", str(out)]) == 0
        left = sorted(p.name for p in somlab_home.iterdir() if p.name.startswith(".export"))
        assert left == [busy.name]
        assert (out / "manifest.json").is_file()
    finally:
        live.kill()
        live.wait()


def test_a_killed_evals_run_is_ended_by_the_next_eval_of_its_source(somlab_home, capsys):
    source = trained(capsys)
    tags = {
        "somlab.type": "eval",
        "somlab.source_run": source,
        "somlab.host": socket.gethostname(),
        "somlab.pid": str(dead_pid()),  # as a SIGKILLed eval leaves it: RUNNING, owner gone
    }
    left = tracking.create_run(tracking.experiment_id("coin"), "nom-s0-eval", tags)
    assert tracking.run_liveness(tracking.get_run(left.info.run_id)) == "stale"
    assert main_exit(["eval", source, "--episodes", "4"]) == 0
    ended = tracking.get_run(left.info.run_id)
    assert ended.info.status == "KILLED"
    assert "its process died" in ended.data.tags[tracking.FAILURE_TAG]
    statuses = tracking.runs_frame("coin", run_type="eval", status=None).status
    assert sorted(statuses) == ["FINISHED", "KILLED"]
    assert os.environ.get("SOMLAB_HOME") == str(somlab_home)


def test_an_export_leaves_out_personal_data_unless_asked(somlab_home, capsys, tmp_path):
    import pandas as pd

    from analysis.export import PERSONAL_COLUMNS, scrub_export

    trained(capsys)
    user = tracking.runs_frame("coin")["tags.mlflow.user"].iloc[0]
    scrubbed, kept = tmp_path / "scrubbed", tmp_path / "kept"
    assert main_exit(["export", "--out", str(scrubbed)]) == 0
    assert main_exit(["export", "--out", str(kept), "--keep-personal"]) == 0
    text = (scrubbed / "manifest.json").read_text()
    runs = pd.read_csv(scrubbed / "runs.csv.gz", dtype=str, keep_default_na=False)
    assert not set(PERSONAL_COLUMNS) & set(runs.columns)
    cells = runs.to_csv(index=False)
    for secret in (socket.gethostname(), str(somlab_home), str(ROOT)):
        assert secret not in cells and secret not in text
    assert f",{user}," not in cells
    full = pd.read_csv(kept / "runs.csv.gz", dtype=str, keep_default_na=False)
    logged = set(PERSONAL_COLUMNS) & set(tracking.runs_frame("coin").columns)
    assert {"tags.mlflow.user", "tags.somlab.host"} <= logged <= set(full.columns)
    assert str(somlab_home) in (kept / "manifest.json").read_text()

    scrub_export(kept)  # an existing export, in place: the same as leaving them out
    again = pd.read_csv(kept / "runs.csv.gz", dtype=str, keep_default_na=False)
    assert again.equals(runs)
    assert main_exit(["figures", "--runs", str(kept), "--out", str(tmp_path / "f")]) == 0
