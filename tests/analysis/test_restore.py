"""``somlab import``: an export read back into a store, on real MLflow stores and a real Optuna
journal. The imported store exports again to the same data (every param, tag, metric point
and trace, the ids aside) and draws the same report; the protocol's jobs among the runs are
complete tickets of its queue, once; networks from an agents file play as the run's own and
refuse to train on."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd
from optuna.storages import JournalStorage
from optuna.storages.journal import JournalFileBackend
from optuna.trial import TrialState

from analysis import draw_all
from analysis.export_format import METRICS_FILE, RUNS_FILE, TRACES_FILE
from analysis.restore import IMPORTED_TAG
from somlab import reproduce, tracking
from somlab.cli import main as somlab_main
from somlab.runs import eval_run
from tests.analysis import test_export, test_figures
from tests.analysis.test_figures import STEP, Logged, _fresh_store, _point_at, log_eval, log_run
from tests.cli_helpers import main_exit, set_options

template_db = test_figures.template_db  # the fixtures of test_figures and test_export, shared
store = test_figures.store
stores = test_export.stores
DATE = re.compile(r"\d{4}-\d{2}-\d{2}")
ID_COLUMNS = ("run_id", "params.eval.source_run", "tags.somlab.source_run")


def read(folder: Path, name: str) -> pd.DataFrame:
    return pd.read_csv(folder / name, dtype=str, keep_default_na=False)


def test_an_imported_export_exports_again_to_the_same_data(
    stores, tmp_path_factory, template_db, capsys
):
    export = stores["home"] / "export"
    with _fresh_store(tmp_path_factory, "imported", template_db) as (home, _):
        assert somlab_main(["import", "--runs", str(export)]) == 0
        out = capsys.readouterr().out
        runs = read(export, RUNS_FILE)
        assert f"imported {len(runs)} runs" in out
        assert somlab_main(["export", "--out", str(home / "again"), "--keep-personal"]) == 0
        report = draw_all(home / "figures", log_to_mlflow=False)["report"]
        again = home / "again"
        new = read(again, RUNS_FILE)
        old_id = dict(zip(new["run_id"], new[f"tags.{IMPORTED_TAG}"], strict=True))
        assert sorted(old_id.values()) == sorted(runs["run_id"])  # each run once
        assert "tags.somlab.source_run" in new  # the evaluations name their sources
        for column in (c for c in ID_COLUMNS if c in new):
            new[column] = new[column].map(lambda v: old_id.get(v, v))
        new = new.drop(columns=f"tags.{IMPORTED_TAG}").set_index("run_id").loc[runs["run_id"]]
        old = runs.set_index("run_id")

        def held(frame: pd.DataFrame) -> pd.DataFrame:  # an empty cell reads as an absent one
            return frame[[c for c in frame if (frame[c] != "").any()]]

        new, old = held(new), held(old)
        assert list(new.columns) == list(old.columns)
        pd.testing.assert_frame_equal(new, old)  # params, tags, last metrics, start times
        for name in (METRICS_FILE, TRACES_FILE):
            got, want = read(again, name), read(export, name)
            got["run_id"] = got["run_id"].map(old_id)
            key = ["run_id"] if name == TRACES_FILE else ["run_id", "key"]
            got = got.sort_values(key, kind="stable").reset_index(drop=True)
            want = want.sort_values(key, kind="stable").reset_index(drop=True)
            pd.testing.assert_frame_equal(got, want)  # every point, in its order, bit for bit

        def undated(path: Path) -> list[str]:
            return [line for line in Path(path).read_text().splitlines() if not DATE.search(line)]

        assert undated(report) == undated(stores["from_store"]["report"])

        assert somlab_main(["import", "--runs", str(export)]) == 0  # a second time: nothing
        out = capsys.readouterr().out
        assert "imported 0 runs" in out and f"left out {len(runs)} runs imported before" in out


def journal(home: Path):
    return JournalStorage(JournalFileBackend(str(home / "optuna.journal")))


def test_the_protocols_runs_become_complete_tickets_of_its_queue_once(
    store, tmp_path_factory, template_db, capsys
):
    # smoke's Coin SOM and NOM runs (past its budget), as a worker tags them, an evaluation of
    # the SOM run, and a run outside the protocol
    jobs = {j.key: j for j in reproduce.plan("smoke")}
    logged = Logged()
    ids = {}
    for model in ("som", "nom"):
        key = f"coin/{model}/s0"
        assert key in jobs
        tags = {"somlab.job": key, "somlab.profile": "smoke"}
        ids[key] = log_run(logged, key, "coin", model, 0, {"train/reward": [1.0, 2.0]}, tags=tags)
    log_eval(logged, "eval", ids["coin/som/s0"], "coin", [1, 2, -1])
    log_run(logged, "own", "coin", "som", 7, {"train/reward": [3.0]})
    assert somlab_main(["export", "--out", str(store / "export")]) == 0
    capsys.readouterr()

    with _fresh_store(tmp_path_factory, "queue", template_db) as (home, _):
        study = reproduce.worker._job_study(journal(home), "smoke")
        study.enqueue_trial({"job": "coin/nom/s0"}, user_attrs={"job": "coin/nom/s0"})
        assert somlab_main(["import", "--runs", str(store / "export")]) == 0
        out = capsys.readouterr().out
        assert "imported 3 runs (2 training, 1 evaluations" in out
        assert "1 whose job the queue" in out  # coin/nom/s0 is queued here: its run stays out
        assert "queue reproduce-smoke" in out and ": 1 jobs marked finished" in out
        study = reproduce.worker._job_study(journal(home), "smoke")
        complete = study.get_trials(states=(TrialState.COMPLETE,))
        assert [t.user_attrs["job"] for t in complete] == ["coin/som/s0"]
        som = tracking.runs_frame("coin", extra_filter="tags.`somlab.job` = 'coin/som/s0'")
        assert complete[0].user_attrs["run_id"] == som["run_id"].item()
        assert complete[0].user_attrs["episodes"] == 2 * STEP  # its run's budget, above 32
        # the queue counts it finished at its budget: a worker would not train it again
        assert reproduce.finished_run_ids(study, reproduce.plan("smoke")) == {
            "coin/som/s0": som["run_id"].item()
        }
        assert somlab_main(["import", "--runs", str(store / "export")]) == 0
        assert len(reproduce.worker._job_study(journal(home), "smoke").trials) == 2


SMALL = set_options(
    "train.batch_size=8",
    "train.log_every=16",
    "net.hidden_size=8",
    "train.ppo_epochs=1",
    "train.threads=1",
    "train.compile=off",
)


def test_networks_from_an_agents_file_play_as_the_runs_own_and_do_not_train_on(
    somlab_home, tmp_path, capsys, monkeypatch
):
    assert main_exit(["train", "--game", "coin", "--model", "som", "--episodes", "32", *SMALL]) == 0
    source = capsys.readouterr().out.strip().splitlines()[-1].split()[-1]
    agents = tmp_path / "agents"
    path = agents / "coin-som-s0.pt"
    assert main_exit(["save-agents", source, "--out", str(path), "--dtype", "float32"]) == 0
    assert main_exit(["export", "--out", str(tmp_path / "export")]) == 0
    want = eval_run(source, 16, seed=5)[1]
    capsys.readouterr()

    other = tmp_path / "other"
    other.mkdir()
    _point_at(monkeypatch, other)
    args = ["import", "--runs", str(tmp_path / "export"), "--agents", str(agents)]
    assert main_exit(args) == 0
    assert "1 with networks from --agents" in capsys.readouterr().out
    run_id = tracking.runs_frame("coin")["run_id"].item()
    assert run_id != source
    assert eval_run(run_id, 16, seed=5)[1] == want  # float32 weights: the same play
    code = main_exit(["train", "--resume", run_id, "--episodes", "64"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "its networks came from the agents file coin-som-s0.pt" in err[0]


def test_an_export_or_agents_file_that_is_not_one_fails_in_one_line_writing_nothing(store, capsys):
    logged = Logged()
    log_run(logged, "som", "coin", "som", 0, {"train/reward": [1.0, 2.0]})
    assert somlab_main(["export", "--out", str(store / "export")]) == 0
    bad = store / "bad"
    bad.mkdir()
    (bad / "x.pt").write_bytes(b"not torch")
    cases = (
        (["--runs", str(bad)], "is not a somlab export"),
        (["--runs", str(store / "none")], "no such folder"),
        (["--runs", str(store / "export"), "--agents", str(bad)], "is not a somlab agents file"),
        (["--runs", str(store / "export"), "--agents", str(store / "no")], "no such folder"),
    )
    capsys.readouterr()
    for args, message in cases:
        assert main_exit(["import", *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert len(tracking.runs_frame("coin")) == 1  # nothing imported
    assert not (store / "optuna.journal").exists()
