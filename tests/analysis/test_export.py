"""The run export (``somlab export``) and drawing from it (``somlab figures --runs``), on a real
MLflow store of synthetic runs logged as training and evaluation log them (the helpers of
test_figures.py): the export answers every question the analysis asks exactly as the store
does, and the figures and the report drawn from it equal those drawn from the store."""

from __future__ import annotations

import gzip
import json
import re
import shutil
import struct
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from analysis import FIGURES, Missing, draw_all
from analysis.__main__ import main as analysis_main
from analysis.claims import ABLATION
from analysis.claims.verdicts import verdict
from analysis.export import _public_uri
from analysis.export_format import (
    DATA_FILES,
    EXPORT_FILES,
    MANIFEST_FILE,
    METRICS_FILE,
    RUNS_FILE,
)
from analysis.runs import eval_traces, train_runs
from analysis.source import ExportSource, MlflowSource, use_source
from somlab import tracking
from somlab.cli import main as somlab_main
from somlab.config import RunConfig
from tests.analysis import test_figures
from tests.analysis.test_figures import (
    STEP,
    Logged,
    _fresh_store,
    _point_at,
    _release_mlflow,
    log_eval,
    log_everything,
    log_run,
)

template_db = test_figures.template_db  # the fixtures of test_figures, shared
store = test_figures.store

GAMES = ("coin", "recipe", "door")
TRICKY = [0.1 + 0.2, 1e-300, 5e-324, 2.0**53 + 2, float(np.float32(0.7)), 1.7976931348623157e308]
"""Values whose decimal text must be exact to read back bit for bit (SQLite keeps them all,
though not the sign of -0.0)."""
DATE = re.compile(r"\d{4}-\d{2}-\d{2}")


def bits(values) -> list[bytes]:
    return [struct.pack("<d", float(v)) for v in values]


def strings(values: pd.Series) -> pd.Series:
    """Params or tags with empty and absent values both as None."""
    return pd.Series([None if pd.isna(v) or v == "" else v for v in values], index=values.index)


def log_extras(logged: Logged) -> dict[str, str]:
    """Runs the export must leave out (an Optuna trial, a KILLED run), the ablation's runs
    that the report measures, and a run whose floats are hard to write as text and which
    logs one step twice (under an ablation tag nothing reads)."""
    for model, reward in (("som", 11.0), ("nom", 9.0)):
        curves = {"train/reward": [reward * k / 3 for k in (1, 2, 3)]}
        tags = {"somlab.ablation": ABLATION}
        log_run(logged, f"ablation/{model}", "coin", model, 0, curves, tags=tags)
    trial = log_run(
        logged, "trial", "coin", "spp", 3, {"train/reward": [30.0] * 3}, tags={"somlab.study": "s"}
    )
    killed = tracking.TrainingRun(RunConfig(game="coin", model="tog", seed=4))
    killed.log_metrics({"train/reward": 1.0}, STEP)
    killed.end(status="KILLED")
    tricky = tracking.TrainingRun(
        RunConfig(game="coin", model="som", seed=7), extra_tags={"somlab.ablation": "export-floats"}
    )
    now = int(time.time() * 1000)
    points = [Metric("train/reward", v, now + k, (k + 1) * STEP) for k, v in enumerate(TRICKY)]
    points += [Metric("train/reward", 42.0, now + len(TRICKY), STEP)]  # step 1000 again, later
    MlflowClient(tracking.setup()).log_batch(tricky.run_id, metrics=points)
    tricky.end()
    return {"trial": trial, "killed": killed.run.info.run_id, "tricky": tricky.run_id}


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory, template_db: Path):
    """The full store of test_figures plus :func:`log_extras`, its export (``somlab
    export``), the figures drawn from the store, and those drawn from the export (``somlab
    figures --runs``) in a folder that has no store."""
    bare = tmp_path_factory.mktemp("bare")
    logged = Logged(batched=True)
    with _fresh_store(tmp_path_factory, "export", template_db) as (home, mp):
        log_everything(logged)
        extras = log_extras(logged)
        assert somlab_main(["export", "--out", str(home / "export"), "--keep-personal"]) == 0
        from_store = draw_all(home / "from_store", log_to_mlflow=False)
        _point_at(mp, bare)  # no mlflow.db here, and none may appear
        argv = ["figures", "--runs", str(home / "export"), "--out", str(bare / "figures")]
        assert somlab_main(argv) == 0
        yield {"home": home, "bare": bare, "logged": logged, "from_store": from_store, **extras}


@pytest.fixture
def at_home(stores, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Points somlab at the module's store for one test."""
    _point_at(monkeypatch, stores["home"])
    yield stores["home"]
    _release_mlflow()


def one_line_error(capsys, call) -> str:
    with pytest.raises(SystemExit) as exit_info:
        call()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err and "\n" not in err and "Traceback" not in err
    return err


# --------------------------------------------------------------------------- the export


def test_export_holds_the_finished_train_and_eval_runs_but_no_trials(at_home, stores):
    export = at_home / "export"
    assert sorted(p.name for p in export.iterdir()) == sorted(EXPORT_FILES)
    manifest = json.loads((export / MANIFEST_FILE).read_text())
    runs = pd.read_csv(export / RUNS_FILE, dtype=str)
    ids = set(runs["run_id"])
    assert stores["tricky"] in ids
    assert stores["trial"] not in ids and stores["killed"] not in ids
    expected = set()
    for game in GAMES:
        for run_type in ("train", "eval"):
            frame = tracking.runs_frame(game, run_type=run_type, status="FINISHED")
            frame = frame[frame["run_id"] != stores["trial"]]
            expected |= set(frame["run_id"])
            assert manifest["counts"]["runs"][game][run_type] == len(frame)
    logged = stores["logged"]  # its runs hold the trial; the tricky run is not among them
    assert ids == expected and len(ids) == len(logged.runs) - 1 + len(logged.traces) + 1
    assert manifest["counts"]["eval_traces"] == 3
    assert manifest["counts"]["eval_trace_rows"] == sum(map(len, stores["logged"].traces.values()))
    assert manifest["format"] == "somlab-runs" and manifest["version"] == 2
    assert manifest["tracking_uri"] == tracking.tracking_uri()
    assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?|unknown", manifest["git_commit"])
    for name, entry in manifest["files"].items():
        assert (export / name).stat().st_size == entry["bytes"]
        assert gzip.open(export / name).read(1)  # a gzip file
        assert (export / name).read_bytes()[4:8] == b"\0\0\0\0"  # no date in the header
    assert sum(e["bytes"] for e in manifest["files"].values()) < 100_000


def test_the_export_answers_every_read_exactly_as_the_store(at_home, stores):
    export = ExportSource(at_home / "export")
    mlflow_store = MlflowSource()
    for game in GAMES:
        for run_type in ("train", "eval"):
            want = mlflow_store.finished_runs(game, run_type)
            want = want[want["run_id"] != stores["trial"]].sort_values("run_id")
            got = export.finished_runs(game, run_type).sort_values("run_id")
            assert list(got["run_id"]) == list(want["run_id"])
            kinds = ("params.", "tags.", "metrics.")
            # a value that is empty or absent reads back as absent, and a column with no
            # value in the answer is left out, as MLflow leaves out one no run has
            for frame in (want, got):
                for column in [c for c in frame if c.startswith(("params.", "tags."))]:
                    frame[column] = strings(frame[column])
            columns = [c for c in want if c.startswith(kinds) and want[c].notna().any()]
            assert sorted(c for c in got if c.startswith(kinds)) == sorted(columns)
            for column in [*columns, "status", "start_time", "run_name"]:
                if column.startswith("metrics."):
                    assert bits(got[column]) == bits(want[column]), column
                else:
                    assert list(got[column]) == list(want[column]), column
            for run_id in want["run_id"]:
                keys = [c.removeprefix("metrics.") for c in want if c.startswith("metrics.")]
                a = mlflow_store.metric_history([run_id], keys)
                b = export.metric_history([run_id], keys)
                assert list(b["key"]) == list(a["key"]) and list(b["step"]) == list(a["step"])
                assert bits(b["value"]) == bits(a["value"])
                if run_type == "eval":
                    assert_same_table(export.eval_trace(run_id), mlflow_store.eval_trace(run_id))
    tricky = export.metric_history([stores["tricky"]], ["train/reward"])
    assert bits(tricky["value"]) == bits([*TRICKY, 42.0])
    assert list(tricky["step"])[-1] == STEP  # the step logged twice keeps its order
    with use_source(export):
        from_export = {g: (train_runs(g), eval_traces(g)) for g in GAMES}
    for game, (runs, (traces, missing)) in from_export.items():
        pd.testing.assert_frame_equal(runs, train_runs(game))
        want_traces, want_missing = eval_traces(game)
        pd.testing.assert_frame_equal(traces, want_traces)
        assert missing == want_missing == []


def assert_same_table(got: pd.DataFrame | None, want: pd.DataFrame | None) -> None:
    if want is None:
        assert got is None
        return
    assert list(got.columns) == list(want.columns)
    assert len(got) == len(want)
    assert got.dtypes.map(str).to_dict() == want.dtypes.map(str).to_dict()
    for column in want:
        for a, b in zip(got[column], want[column], strict=True):
            missing = not isinstance(b, list) and pd.isna(b)
            assert (not isinstance(a, list) and pd.isna(a)) if missing else a == b, column


def test_figures_and_report_from_the_export_equal_those_from_the_store(stores):
    bare, from_store = stores["bare"], stores["from_store"]
    assert not (bare / "mlflow.db").exists() and not (bare / "mlartifacts").exists()
    assert sorted(p.name for p in bare.iterdir()) == ["figures"]
    store_out, export_out = stores["home"] / "from_store", bare / "figures"
    assert all(not isinstance(r, Missing) for r in from_store["figures"].values())
    names = {f"{n}.{ext}" for n in FIGURES for ext in ("png", "pdf")}
    assert names <= {p.name for p in export_out.iterdir()}
    assert {p.name for p in export_out.iterdir()} == {p.name for p in store_out.iterdir()}

    def undated(path: Path) -> list[str]:
        return [line for line in path.read_text().splitlines() if not DATE.search(line)]

    for png in store_out.glob("*.png"):  # Agg writes no date: the same data, the same bytes
        assert (export_out / png.name).read_bytes() == png.read_bytes(), png.name
    assert undated(export_out / "REPORT.md") == undated(store_out / "REPORT.md")
    report = json.loads((export_out / "report.json").read_text())
    assert report == json.loads((store_out / "report.json").read_text())
    # every check passes on the data (the verdicts of these short runs are 'not reached')
    assert {verdict(c["checks"], c["missing"]) for c in report["claims"]} == {"holds"}
    assert any("ablation" in c for c in report["claims"])  # the ablation's runs were read


# --------------------------------------------------------------------------- bad input


def test_the_manifest_names_a_tracking_server_without_its_credentials():
    assert (
        _public_uri("https://ann:secret@mlflow.example:5000/x") == "https://mlflow.example:5000/x"
    )
    assert (
        _public_uri("sqlite:////data/mlflow.db?timeout=60")
        == "sqlite:////data/mlflow.db?timeout=60"
    )


def test_export_refuses_a_folder_it_cannot_write_or_must_not_replace(at_home, capsys):
    (at_home / "notes").mkdir()
    (at_home / "notes" / "keep.txt").write_text("mine")
    (at_home / "a_file").write_text("x")
    bad = {
        at_home / "missing" / "export": "is not an existing folder",
        at_home / "a_file" / "export": "is not an existing folder",
        at_home / "a_file": "is a file",
        at_home / "notes": "not a somlab export",
    }
    if Path("/proc/self").is_dir():  # a folder that refuses new entries, even to root
        bad[Path("/proc/somlab-export")] = "cannot write the export in /proc"
    before = sorted(p.name for p in at_home.iterdir())
    for out, message in bad.items():
        err = one_line_error(capsys, lambda o=out: somlab_main(["export", "--out", str(o)]))
        assert message in err, err
    assert sorted(p.name for p in at_home.iterdir()) == before  # no temporary folder left
    assert (at_home / "notes" / "keep.txt").read_text() == "mine"


def test_export_of_a_missing_or_empty_store_fails_and_writes_nothing(
    tmp_path,
    monkeypatch,
    template_db,
    capsys,
):
    _point_at(monkeypatch, tmp_path)
    err = one_line_error(capsys, lambda: somlab_main(["export", "--out", str(tmp_path / "x")]))
    assert "no MLflow store at" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no store created either
    shutil.copy(template_db, tmp_path / "mlflow.db")
    err = one_line_error(capsys, lambda: somlab_main(["export", "--out", str(tmp_path / "x")]))
    assert "nothing to export" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mlflow.db", "mlflow.db.lock"]
    _release_mlflow()


def test_a_new_export_replaces_an_earlier_one_with_the_same_data(store, capsys):
    logged = Logged()
    source = log_run(logged, "som", "coin", "som", 0, {"train/reward": [1.0, 2.0, 3.0]})
    log_eval(logged, "eval", source, "coin", [1, 2, -1])
    out = store / "runs"
    assert somlab_main(["export", "--out", str(out)]) == 0
    assert "exported 2 runs (3 metric points, 1 eval traces)" in capsys.readouterr().out
    first = {name: (out / name).read_bytes() for name in DATA_FILES}
    assert somlab_main(["export", "--out", str(out)]) == 0
    assert {name: (out / name).read_bytes() for name in DATA_FILES} == first
    assert sorted(p.name for p in store.iterdir() if p.name.startswith(".")) == []
    evals = ExportSource(out).finished_runs("coin", "eval")
    assert list(evals["tags.somlab.source_run"]) == [source]
    trace = ExportSource(out).eval_trace(evals["run_id"][0])
    assert list(trace["t_inf"].dropna()) == [1, 2, -1] and len(trace) == 3  # Coin: SOM rows

    # drawn from the export with logging asked for: still no report run in the store
    assert analysis_main(["--runs", str(out), "--out", str(store / "figures")]) == 0
    assert "MLflow run" not in capsys.readouterr().out
    assert (store / "figures" / "REPORT.md").is_file()
    assert MlflowClient(tracking.setup()).get_experiment_by_name("report") is None


def test_figures_refuse_a_folder_that_is_not_an_export(stores, tmp_path, monkeypatch, capsys):
    _point_at(monkeypatch, tmp_path)
    export = stores["home"] / "export"
    broken = tmp_path / "broken"
    shutil.copytree(export, broken)
    data = bytearray((broken / METRICS_FILE).read_bytes())
    data[-9] ^= 1  # one bit of the data
    (broken / METRICS_FILE).write_bytes(bytes(data))
    old = tmp_path / "old"
    shutil.copytree(export, old)
    manifest = json.loads((old / MANIFEST_FILE).read_text())
    (old / MANIFEST_FILE).write_text(json.dumps({**manifest, "version": 99}))
    (tmp_path / "empty").mkdir()
    bad = {
        tmp_path / "nowhere": "no such folder",
        tmp_path / "empty": "not a somlab export",
        broken: "differs from the file its manifest describes",
        old: "of version 99",
    }
    for runs, message in bad.items():
        out = tmp_path / "out"
        argv = ["figures", "--runs", str(runs), "--out", str(out)]
        assert message in one_line_error(capsys, lambda a=argv: somlab_main(a))
        assert analysis_main(["--runs", str(runs), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err
        assert not out.exists() and not (tmp_path / "mlflow.db").exists()
    _release_mlflow()
