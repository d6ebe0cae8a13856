"""Default paths live under ``$SOMLAB_HOME`` and the help says so; messages name the store
or storage they looked in, without the query string somlab opens it with."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from somlab import tracking
from tests.cli_helpers import assert_one_line_error, main_exit

REPO = Path(__file__).resolve().parents[1]


def _helps(parser: argparse.ArgumentParser) -> list[str]:
    texts = [parser.format_help()]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                texts += _helps(sub)
    return texts


def test_the_help_texts_name_somlab_home_for_every_default_path():
    from somlab.cli import parser

    text = "\n".join(_helps(parser()))
    assert "./mlflow.db" not in text and "./optuna.journal" not in text
    assert "default figures/" not in text
    assert "$SOMLAB_HOME/optuna.journal" in text and "$SOMLAB_HOME/mlflow.db" in text
    assert "$SOMLAB_HOME/figures/" in text


def test_figures_without_a_store_is_one_line_and_creates_none(somlab_home, capsys):
    code = main_exit(["figures"])
    assert_one_line_error(code, capsys.readouterr().err, str(somlab_home / "mlflow.db"))
    assert sorted(somlab_home.iterdir()) == []  # no store, no figures folder


def test_figures_on_an_empty_store_is_one_line_and_logs_no_report(somlab_home, capsys):
    tracking.setup()  # a store with no run
    code = main_exit(["figures"])
    err = capsys.readouterr().err
    assert_one_line_error(code, err, "holds no finished training run")
    assert "?timeout" not in err
    assert tracking.runs_frame("report", run_type=None, status=None).empty
    assert not (somlab_home / "figures").exists()


@pytest.mark.slow
def test_figures_go_under_somlab_home_not_the_current_folder(
    somlab_home, tmp_path_factory, monkeypatch, capsys
):
    elsewhere = tmp_path_factory.mktemp("cwd")
    monkeypatch.chdir(elsewhere)
    export = REPO / "docs" / "results" / "quick" / "export"
    assert main_exit(["figures", "--runs", str(export), "--no-mlflow"]) == 0
    assert f"report: {somlab_home / 'figures' / 'REPORT.md'}" in capsys.readouterr().out
    assert (somlab_home / "figures" / "coin_reward.png").exists()
    assert list(elsewhere.iterdir()) == []


def test_a_missing_run_names_the_store_without_its_query_string(somlab_home):
    tracking.setup()
    with pytest.raises(tracking.RunNotFound) as err:
        tracking.get_run("0" * 32)
    assert f"in sqlite:///{somlab_home / 'mlflow.db'}" in str(err.value)
    assert "?" not in str(err.value)


def test_a_missing_study_names_the_storage_it_looked_in(somlab_home):
    import optuna

    from somlab.queue import open_storage
    from somlab.study import config_from_trial

    journal = somlab_home / "optuna.journal"
    optuna.create_study(study_name="other", storage=open_storage(str(journal)))
    with pytest.raises(ValueError, match=f"no study named 'inference' in {journal}$"):
        config_from_trial("inference:3")
