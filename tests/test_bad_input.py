"""Bad input, generated: every config field with a wrong-type and an out-of-range value,
unknown names, malformed tracking URIs and Optuna storages, missing, corrupt and foreign
checkpoints, and run ids that cannot be resumed or evaluated. Each gives one line on
stderr, exit status 2, and writes nothing: no MLflow run, experiment, artifact or trial.

The cases run in-process through :func:`somlab.cli.main` against one store (built once per
module with real runs of each kind); one runs the real console script (tests/test_cli.py
runs more of them).
"""

from __future__ import annotations

import os
import shutil
import sqlite3
from contextlib import closing
from dataclasses import MISSING, fields, is_dataclass
from pathlib import Path

import mlflow
import pytest
import torch

from somlab import tracking
from somlab.config import RunConfig, apply_overrides
from tests.cli_helpers import assert_one_line_error, main_exit, run_somlab, somlab_home_at

SMALL = [
    "train.batch_size=4",
    "train.ppo_minibatches=1",
    "train.ppo_epochs=1",
    "train.log_every=4",
    "train.checkpoint_every=4",
    "inference.num_steps=1",
    "net.hidden_size=8",
    "train.threads=1",
]
"""Small enough that a case which wrongly starts training ends in a second."""
TRAIN = ["train", "--game", "coin", "--model", "nom", "--episodes", "8"]
TRAIN += [a for s in SMALL for a in ("--set", s)]
MISSING_ID = "0123456789abcdef0123456789abcdef"


# --------------------------------------------------------------------------- config fields
def config_fields() -> list[tuple[str, object]]:
    """``(--set name, default)`` of every field of RunConfig, walking its dataclasses."""
    out: list[tuple[str, object]] = []
    defaults = RunConfig()
    for f in fields(RunConfig):
        value = getattr(defaults, f.name)
        if is_dataclass(value):
            out += [(f"{f.name}.{g.name}", getattr(value, g.name)) for g in fields(value)]
        else:
            assert f.default is not MISSING, f.name
            out.append((f.name, value))
    return out


def wrong_type(default: object) -> list[str]:
    """Values of another type than ``default``'s (a str field's: a name it does not know)."""
    if isinstance(default, bool):
        return ["maybe"]
    if isinstance(default, int):
        return ["abc", "1.5"]
    if isinstance(default, float):
        return ["abc", ""]
    return ["no-such-choice"]


# Every numeric field must appear here (test_every_numeric_field_has_a_range_case): a new
# field makes its author decide what is out of range for it.
OUT_OF_RANGE: dict[str, list[str]] = {
    "seed": ["-1", str(2**64)],
    "episodes": ["0", "-5"],
    "game_options.door_pool_size": ["1"],
    "net.hidden_size": ["-1"],
    "net.action_pred_coef": ["-0.5", "nan"],
    "inference.num_steps": ["-1", "1001"],
    "inference.lr": ["0", "-0.1", "nan", "inf"],
    "inference.temperature": ["0", "-1", "nan"],
    "train.batch_size": ["-1", "-4"],
    "train.lr": ["0", "-1e-3", "nan", "inf"],
    "train.adam_beta1": ["-0.1", "1.5"],
    "train.adam_beta2": ["-0.1", "1.5"],
    "train.adam_eps": ["-1"],
    "train.weight_decay": ["-1"],
    "train.gamma": ["-0.1", "1.5", "nan"],
    "train.gae_lambda": ["-0.1", "1.5", "nan"],
    "train.entropy_coef": ["-1", "nan"],
    "train.value_coef": ["-1", "nan"],
    "train.reward_scale": ["-1", "nan"],
    "train.ppo_epochs": ["0"],
    "train.ppo_minibatches": ["0", "5"],  # more minibatches than the batch's 4 episodes
    "train.ppo_clip": ["-0.2", "nan"],
    "train.max_grad_norm": ["-1", "nan"],
    "train.threads": ["-1"],
    "train.time_limit_s": ["-1", "nan"],
    "train.log_every": ["0"],
    "train.checkpoint_every": ["0"],
    "train.recipe_pretrain_episodes": ["-1"],
    "train.recipe_frozen_episodes": ["-1"],
}


def field_cases() -> list:
    cases = []
    for name, default in config_fields():
        values = [("type", v) for v in wrong_type(default)]
        values += [("range", v) for v in OUT_OF_RANGE.get(name, [])]
        for kind, value in values:
            argv = [*TRAIN, "--set", f"{name}={value}"]
            case_id = f"{name}-{kind}-{value or 'empty'}"
            cases.append(pytest.param(argv, name, id=case_id))
    return cases


def test_every_numeric_field_has_a_range_case():
    numeric = {
        n for n, d in config_fields() if isinstance(d, int | float) and not isinstance(d, bool)
    }
    assert numeric == set(OUT_OF_RANGE), "add the new field's out-of-range values to OUT_OF_RANGE"


# --------------------------------------------------------------------------- the store
def small(model: str, game: str = "coin") -> RunConfig:
    return apply_overrides(RunConfig(game=game, model=model, episodes=8), SMALL)


def checkpoint_path(home: Path, run_id: str) -> Path:
    return home / "mlartifacts" / "coin" / run_id / "artifacts" / tracking.CHECKPOINT_PATH


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> dict:
    """A project folder with a finished run, killed runs whose checkpoint is missing,
    garbage, truncated or another run's, a scripted player's run, an eval run, a study
    parent run and an Optuna study whose trial 0 has no config and trial 1 an unknown field.
    """
    import optuna
    from mlflow.tracking import MlflowClient

    from somlab.runs import eval_run, train_run

    home = tmp_path_factory.mktemp("store")
    ids: dict = {"home": home}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", "")
        mp.setenv("SOMLAB_HOME", str(home))
        ids["done"], _ = train_run(small("nom"))
        for kind in ("missing", "garbage", "truncated", "foreign"):
            ids[kind], _ = train_run(small("nom"))
            MlflowClient(tracking.setup()).set_terminated(ids[kind], "KILLED")
        ids["scripted"], _ = train_run(small("greedy-own"))
        ids["eval"], _ = eval_run(ids["done"], 2)
        ids["study"] = (
            MlflowClient()
            .create_run(tracking.experiment_id("coin"), tags={"somlab.type": "study"})
            .info.run_id
        )
        mlflow.set_tracking_uri(None)
    checkpoint_path(home, ids["missing"]).unlink()
    checkpoint_path(home, ids["garbage"]).write_bytes(os.urandom(512))
    whole = checkpoint_path(home, ids["truncated"]).read_bytes()
    checkpoint_path(home, ids["truncated"]).write_bytes(whole[: len(whole) // 2])
    shutil.copy(checkpoint_path(home, ids["done"]), checkpoint_path(home, ids["foreign"]))

    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(
        study_name="s", storage=JournalStorage(JournalFileBackend(str(home / "optuna.journal")))
    )
    study.tell(study.ask(), 0.0)  # trial 0: no config
    future = {**small("nom").to_dict(), "new_field": 1}
    t = study.ask()
    t.set_user_attr("config", future)  # trial 1: a config of a later version
    study.tell(t, 0.0)
    return ids


@pytest.fixture
def project(store, monkeypatch) -> dict:
    """The module's store as SOMLAB_HOME and cwd, MLflow's own choice reset afterwards."""
    with somlab_home_at(store["home"], monkeypatch):
        yield store


def snapshot(home: Path) -> tuple:
    """Everything a command could write: rows of the MLflow tables, the Optuna journal,
    every file under the folder with its size."""
    with closing(sqlite3.connect(f"file:{home / 'mlflow.db'}?mode=ro", uri=True)) as con:
        rows = tuple(
            con.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
            for table in ("experiments", "runs", "metrics", "params", "tags")
        )
    files = sorted(
        (str(p.relative_to(home)), p.stat().st_size)
        for p in home.rglob("*")
        if p.is_file() and not p.name.startswith("mlflow.db")
    )
    return rows, tuple(files)


def assert_refused(project: dict, argv: list[str], capsys, needle: str = "") -> None:
    """``somlab argv`` exits 2 with one line on stderr and leaves the store as it was."""
    home = project["home"]
    before = snapshot(home)
    capsys.readouterr()
    code = main_exit(argv)
    assert_one_line_error(code, capsys.readouterr().err, needle)
    assert snapshot(home) == before, "the command wrote to the store"


# --------------------------------------------------------------------------- config cases
@pytest.mark.parametrize(("argv", "needle"), field_cases())
def test_bad_config_field(project, argv, needle, capsys):
    assert_refused(project, argv, capsys, needle)


NAMES = [
    pytest.param(["train", "--game", "chess", "--model", "som"], "chess", id="game"),
    pytest.param(["train", "--game", "coin", "--model", "bogus"], "bogus", id="model"),
    pytest.param(
        ["train", "--game", "recipe", "--model", "som", "--opponent", "bogus"],
        "bogus",
        id="opponent",
    ),
    pytest.param(["train", "--game", "door", "--model", "greedy-all"], "greedy-all", id="player"),
    pytest.param(
        # a learned model against a scripted opponent trains (issue #29); the reverse not
        ["train", "--game", "recipe", "--model", "random", "--opponent", "som"],
        "scripted",
        id="scripted-vs-learned",
    ),
    pytest.param([*TRAIN, "--set", "train.nope=1"], "train.nope", id="field"),
    pytest.param([*TRAIN, "--set", "nope.lr=1"], "nope", id="section"),
    pytest.param([*TRAIN, "--set", "nope=1"], "nope", id="top-field"),
    pytest.param([*TRAIN, "--set", "train.lr"], "field=value", id="set-without-value"),
    pytest.param([*TRAIN, "--device", "tpu"], "tpu", id="device"),
    pytest.param([*TRAIN, "--episodes", "abc"], "abc", id="argparse-type"),
    pytest.param([*TRAIN, "--bogus"], "--bogus", id="option"),
    pytest.param(["bogus"], "bogus", id="command"),
    pytest.param(["train", "--model", "som"], "--game", id="no-game"),
    pytest.param(["study", "nope"], "nope", id="study"),
    pytest.param(["study", "ninf", "--episodes", "0"], "--episodes", id="study-episodes"),
    pytest.param(["study", "ninf", "--game", "chess"], "chess", id="study-game"),
    pytest.param(["reproduce", "--profile", "nope"], "nope", id="profile"),
    pytest.param(["reproduce", "--workers", "-1"], "--workers", id="workers"),
    pytest.param(["reproduce", "--games", "coin,chess"], "chess", id="reproduce-games"),
    pytest.param(["study", "ninf", "--workers", "-1"], "--workers", id="study-workers"),
    pytest.param(["worker"], "--study", id="worker-no-queue"),
    pytest.param(["worker", "--profile", "nope"], "nope", id="worker-profile"),
    pytest.param(["worker", "--study", "ninf", "--heartbeat", "0"], "--heartbeat", id="beat"),
    pytest.param(["worker", "--study", "ninf"], "no study named", id="worker-no-study"),
]


@pytest.mark.parametrize(("argv", "needle"), NAMES)
def test_unknown_names_and_malformed_options(project, argv, needle, capsys):
    assert_refused(project, argv, capsys, needle)


# --------------------------------------------------------------------------- URIs, storages
BAD_URIS = ["bogus://x", "sqlite://relative.db", "http://:99999", "https://", "/a/plain/path"]


@pytest.mark.parametrize("uri", BAD_URIS)
@pytest.mark.parametrize("command", ["train", "eval", "resume"])
def test_bad_tracking_uri(project, monkeypatch, command, uri, capsys):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    argv = {
        "train": TRAIN,
        "eval": ["eval", project["done"], "--episodes", "2"],
        "resume": ["train", "--resume", project["missing"]],
    }[command]
    assert_refused(project, argv, capsys, uri)


def bad_storages(home: Path) -> list[str]:
    return [
        "bogus://x",
        "postgresql:/x",
        "postgresql+nodriver://h/db",
        str(home / "no" / "such" / "folder" / "optuna.journal"),
        str(home),  # a folder, not a journal file
    ]


@pytest.mark.parametrize("index", range(5), ids=["scheme", "url", "driver", "folder", "dir"])
@pytest.mark.parametrize("command", ["from-trial", "study", "reproduce"])
def test_bad_optuna_storage(project, command, index, capsys):
    url = bad_storages(project["home"])[index]
    argv = {
        "from-trial": ["train", "--from-trial", "s:1", "--storage", url],
        "study": ["study", "ninf", "--trials", "1", "--storage", url],
        "reproduce": ["reproduce", "--profile", "smoke", "--storage", url],
    }[command]
    assert_refused(project, argv, capsys, "--storage")


TRIALS = [
    pytest.param(["--from-trial", "nocolon"], "STUDY:N", id="no-colon"),
    pytest.param(["--from-trial", "s:x"], "'x'", id="not-a-number"),
    pytest.param(["--from-trial", "missing:0"], "missing", id="no-study"),
    pytest.param(["--from-trial", "s:99"], "99", id="no-trial"),
    pytest.param(["--from-trial", "s:0"], "config", id="trial-without-config"),
    pytest.param(["--from-trial", "s:1"], "new_field", id="config-of-a-later-version"),
    pytest.param(["--from-trial", "s:0", "--game", "coin"], "--game", id="with-game"),
    pytest.param(["--game", "coin", "--model", "nom", "--storage", "x"], "--storage", id="storage"),
]


@pytest.mark.parametrize(("args", "needle"), TRIALS)
def test_bad_from_trial(project, args, needle, capsys):
    assert_refused(project, ["train", *args], capsys, needle)


# --------------------------------------------------------------------------- runs, checkpoints
RUNS = [
    pytest.param(MISSING_ID, MISSING_ID, id="no-such-run"),
    pytest.param("not-a-run-id", "not-a-run-id", id="malformed-id"),
    pytest.param("missing", "checkpoint", id="missing-checkpoint"),
    pytest.param("garbage", "corrupt", id="garbage-checkpoint"),
    pytest.param("truncated", "corrupt", id="truncated-checkpoint"),
    pytest.param("foreign", "belongs to run", id="another-runs-checkpoint"),
    pytest.param("scripted", "scripted", id="scripted-players-run"),
    pytest.param("eval", "not a training run", id="eval-run"),
    pytest.param("study", "not a training run", id="study-parent-run"),
]


def run_id(project: dict, name: str) -> str:
    return project.get(name, name)


@pytest.mark.parametrize(("name", "needle"), RUNS)
def test_bad_resume(project, name, needle, capsys):
    assert_refused(project, ["train", "--resume", run_id(project, name)], capsys, needle)


@pytest.mark.parametrize(("name", "needle"), RUNS)
def test_bad_eval(project, name, needle, capsys):
    argv = ["eval", run_id(project, name), "--episodes", "2"]
    assert_refused(project, argv, capsys, needle)


RESUME_MISUSE = [
    pytest.param("done", [], "finished", id="finished-run"),
    pytest.param("garbage", ["--game", "coin"], "--game", id="with-game"),
    pytest.param("garbage", ["--seed", "0"], "--seed", id="with-seed"),
    pytest.param("garbage", ["--set", "train.lr=1"], "--set", id="with-set"),
]


@pytest.mark.parametrize(("name", "args", "needle"), RESUME_MISUSE)
def test_resume_misuse(project, name, args, needle, capsys):
    assert_refused(project, ["train", "--resume", project[name], *args], capsys, needle)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        pytest.param(["--episodes", "0"], "--episodes", id="episodes"),
        pytest.param(["--seed", "-1"], "seed", id="negative-seed"),
        pytest.param(["--seed", str(2**64)], "seed", id="huge-seed"),
    ],
)
def test_bad_eval_options(project, args, needle, capsys):
    assert_refused(project, ["eval", project["done"], *args], capsys, needle)


def test_checkpoints_of_the_store_are_what_the_cases_say(project):
    """The fixture's damaged checkpoints really are damaged, and the good one loads."""
    tracking.load_checkpoint(project["done"])
    assert not checkpoint_path(project["home"], project["missing"]).exists()
    for name in ("garbage", "truncated", "foreign"):
        with pytest.raises(tracking.RunNotFound):
            tracking.load_checkpoint(project[name])
    state = torch.load(checkpoint_path(project["home"], project["foreign"]), weights_only=True)
    assert state["run_id"] == project["done"]


# --------------------------------------------------------------------------- real processes
def test_console_prints_one_line_and_exits_2(project):
    """The real console script with a bogus MLFLOW_TRACKING_URI: nothing MLflow prints at
    import or when it refuses the URI reaches stderr besides somlab's one line."""
    home = project["home"]
    before = snapshot(home)
    proc = run_somlab(home, *TRAIN, timeout=120, MLFLOW_TRACKING_URI="bogus://x")
    assert_one_line_error(proc.returncode, proc.stderr, "bogus://x")
    assert snapshot(home) == before
