"""End to end: the ``somlab`` console script against a real MLflow store in a temporary folder.

Every command runs as a subprocess with ``SOMLAB_HOME`` = its folder (also the cwd) and no
``MLFLOW_TRACKING_URI``, so the store is ``<folder>/mlflow.db`` with artifacts under
``<folder>/mlartifacts``. The store is read back with :class:`mlflow.MlflowClient` (and, to
count runs without creating a store, with sqlite3 directly).
"""

from __future__ import annotations

import argparse
import json
import re
import sqlite3
import subprocess
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import mlflow
import pytest
import torch
from mlflow.entities import Run

from somlab.config import RunConfig, apply_overrides
from tests.cli_helpers import CONSOLE_SCRIPT, assert_one_line_error, run_somlab, somlab_env

REPO = Path(__file__).resolve().parents[1]
RUN_ID = re.compile(r"^run id: ([0-9a-f]{32})$", re.MULTILINE)

COIN_SETS = ["train.batch_size=32", "train.log_every=32", "inference.num_steps=2"]
COIN_ARGS = ["train", "--game", "coin", "--model", "som", "--episodes", "64"]
COIN_ARGS += [a for s in COIN_SETS for a in ("--set", s)]


# --------------------------------------------------------------------------- helpers
def somlab(home: Path, *args: str) -> subprocess.CompletedProcess:
    """The installed console script, not ``python -m``: its entry point is tested too."""
    return run_somlab(home, *args, program=CONSOLE_SCRIPT)


class Pending:
    """``somlab *args`` started now in its own folder; :meth:`result` waits for it."""

    def __init__(self, home: Path, args: list[str]) -> None:
        self.home = home
        self.popen = subprocess.Popen(
            [*CONSOLE_SCRIPT, *args],
            cwd=home,
            env=somlab_env(home),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self._result: subprocess.CompletedProcess | None = None

    def result(self, timeout: float = 600) -> subprocess.CompletedProcess:
        if self._result is None:
            out, err = self.popen.communicate(timeout=timeout)
            self._result = subprocess.CompletedProcess(
                self.popen.args, self.popen.returncode, out, err
            )
        return self._result

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.communicate()


def run_id_of(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr}"
    found = RUN_ID.findall(proc.stdout)
    assert len(found) == 1, proc.stdout[-2000:]
    return found[0]


def store_uri(home: Path) -> str:
    return f"sqlite:///{home.resolve() / 'mlflow.db'}"


def client(home: Path) -> mlflow.MlflowClient:
    return mlflow.MlflowClient(tracking_uri=store_uri(home))


def count(home: Path, table: str) -> int | None:
    """Rows of an MLflow table, read without MLflow; None when there is no store file."""
    db = home / "mlflow.db"
    if not db.exists():
        return None
    with closing(sqlite3.connect(db)) as con:
        try:
            return con.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
        except sqlite3.OperationalError:  # file without the MLflow schema
            return 0


def history(c: mlflow.MlflowClient, run_id: str, key: str) -> list[tuple[int, float]]:
    return sorted((m.step, m.value) for m in c.get_metric_history(run_id, key))


def artifact(home: Path, game: str, run_id: str, path: str) -> Path:
    """Where the default store keeps a run's artifact (``mlartifacts/<game>/<id>/artifacts``)."""
    return home / "mlartifacts" / game / run_id / "artifacts" / path


def checkpoint(home: Path, game: str, run_id: str) -> dict:
    path = artifact(home, game, run_id, "checkpoints/latest.pt")
    return torch.load(path, map_location="cpu", weights_only=True)


@dataclass
class Trained:
    home: Path
    proc: subprocess.CompletedProcess
    run_id: str


BAD_EVAL = ["eval", "0123456789abcdef0123456789abcdef", "--episodes", "2"]
# The slow commands are independent: they start together, each with its own store, the first
# time one of them is needed (the machine may be shared; running them side by side keeps the
# module well under a minute and a half).
JOBS = {
    "coin": COIN_ARGS,
    "greedy": "train --game coin --model greedy-own --episodes 64".split(),
    "recipe": (
        "train --game recipe --model som --opponent nom --episodes 32"
        " --set train.recipe_pretrain_episodes=32 --set train.batch_size=16"
        " --set train.log_every=16 --set inference.num_steps=1"
    ).split(),
    "door": "train --game door --model nom --episodes 32 --set train.batch_size=16".split(),
    "eval-missing-fresh": BAD_EVAL,
}


@pytest.fixture(scope="module")
def jobs(tmp_path_factory):
    started = {name: Pending(tmp_path_factory.mktemp(name), args) for name, args in JOBS.items()}
    yield started
    for job in started.values():
        job.stop()


def _trained(job: Pending) -> Trained:
    proc = job.result()
    return Trained(job.home, proc, run_id_of(proc))


@pytest.fixture(scope="module")
def coin_som(jobs) -> Trained:
    return _trained(jobs["coin"])


@pytest.fixture(scope="module")
def coin_eval(coin_som) -> Trained:
    proc = somlab(coin_som.home, "eval", coin_som.run_id, "--episodes", "20")
    return Trained(coin_som.home, proc, run_id_of(proc))


def finished_run(t: Trained, run_name: str, experiment: str) -> tuple[mlflow.MlflowClient, Run]:
    """The run ``t`` made, read back from its store, once it is seen to have FINISHED under
    ``run_name`` in ``experiment``; with the client that read it."""
    c = client(t.home)
    run = c.get_run(t.run_id)
    assert run.info.status == "FINISHED"
    assert run.info.run_name == run_name
    assert c.get_experiment(run.info.experiment_id).name == experiment
    return c, run


def coin_config() -> RunConfig:
    return apply_overrides(RunConfig(game="coin", model="som", seed=0, episodes=64), COIN_SETS)


# --------------------------------------------------------------------------- (a) train
@pytest.mark.slow
def test_train_run_is_finished_named_tagged(coin_som):
    _, run = finished_run(coin_som, "som-ninf2-s0", "coin")  # its 2 inference steps
    tags = run.data.tags
    assert tags["game"] == "coin"
    assert tags["model"] == "som"
    assert tags["seed"] == "0"
    assert tags["somlab.type"] == "train"
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True)
    if head.returncode == 0:
        assert re.fullmatch(rf"{head.stdout.strip()}(-dirty)?", tags["git_commit"])
    else:
        assert tags["git_commit"]
    # the printed config is the run's
    assert json.loads(coin_som.proc.stdout[: coin_som.proc.stdout.index("\n}") + 2]) == (
        coin_config().to_dict()
    )


@pytest.mark.slow
def test_train_logs_every_config_field_as_param(coin_som):
    params = client(coin_som.home).get_run(coin_som.run_id).data.params
    flat = coin_config().flat()
    effective = {
        "effective.batch_size",
        "effective.hidden_size",
        "effective.compile",
        "effective.num_steps",
    }
    assert set(params) == set(flat) | effective
    for key, value in flat.items():
        assert params[key] == str(value), key
    assert params["train.batch_size"] == "32"
    assert params["effective.batch_size"] == "32"
    assert params["effective.hidden_size"] == "64"
    assert params["effective.compile"] == "0"  # a short run stays eager (train.compile=auto)
    assert params["inference.num_steps"] == "2"
    assert params["effective.num_steps"] == "2"


@pytest.mark.slow
def test_train_logs_metrics_at_episode_steps(coin_som):
    c = client(coin_som.home)
    for key in ("train/reward", "coin/self", "coin/other", "coin/neither", "som/inference_acc"):
        points = history(c, coin_som.run_id, key)
        assert [step for step, _ in points] == [32, 64], key
        for _, value in points:
            assert value == value, key  # not NaN
    for _, acc in history(c, coin_som.run_id, "som/inference_acc"):
        assert 0.0 <= acc <= 1.0
    for _, coins in history(c, coin_som.run_id, "coin/self"):
        assert coins >= 0.0


@pytest.mark.slow
def test_train_logs_config_and_checkpoint_artifacts(coin_som):
    c = client(coin_som.home)
    top = {a.path for a in c.list_artifacts(coin_som.run_id)}
    assert {"config.json", "checkpoints"} <= top
    assert {a.path for a in c.list_artifacts(coin_som.run_id, "checkpoints")} == {
        "checkpoints/latest.pt"
    }
    # artifacts live under $SOMLAB_HOME/mlartifacts/<game>
    config_file = artifact(coin_som.home, "coin", coin_som.run_id, "config.json")
    assert RunConfig.from_dict(json.loads(config_file.read_text())) == coin_config()
    state = checkpoint(coin_som.home, "coin", coin_som.run_id)
    assert state["run_id"] == coin_som.run_id
    assert state["agent_kinds"] == ["som", "som"]
    assert state["episodes_done"] == {"train": 64}
    assert RunConfig.from_dict(json.loads(state["config"])) == coin_config()


# --------------------------------------------------------------------------- (b) eval
@pytest.mark.slow
def test_eval_creates_a_linked_run(coin_som, coin_eval):
    assert coin_eval.run_id != coin_som.run_id
    c, run = finished_run(coin_eval, "som-ninf2-s0-eval", "coin")
    assert run.data.tags["somlab.source_run"] == coin_som.run_id
    assert run.data.tags["somlab.type"] == "eval"
    assert run.data.params["eval.episodes"] == "20"
    assert run.data.params["eval.source_run"] == coin_som.run_id
    found = c.search_runs(
        [run.info.experiment_id], f"tags.`somlab.source_run` = '{coin_som.run_id}'"
    )
    assert [r.info.run_id for r in found] == [coin_eval.run_id]
    assert [s for s, _ in history(c, coin_eval.run_id, "eval/reward")] == [20]
    # the training run is left as it was
    assert c.get_run(coin_som.run_id).info.status == "FINISHED"


@pytest.mark.slow
def test_eval_trace_table(coin_som, coin_eval, tmp_path):
    c = client(coin_som.home)
    assert "eval_trace.json" in {a.path for a in c.list_artifacts(coin_eval.run_id)}
    local = c.download_artifacts(coin_eval.run_id, "eval_trace.json", str(tmp_path))
    table = json.loads(Path(local).read_text())  # mlflow.log_table: {"columns", "data"}
    rows = [dict(zip(table["columns"], values, strict=True)) for values in table["data"]]
    assert len(rows) == 40
    assert sorted((r["episode"], r["slot"]) for r in rows) == [
        (e, s) for e in range(20) for s in (0, 1)
    ]
    for r in rows:
        for key in (
            "goal",
            "other_goal",
            "estimates",
            "estimate_steps",
            "t_inf",
            "inferred",
            "coins_self",
            "coins_other",
            "coins_neither",
        ):
            assert key in r, key
        assert r["model"] == "som"
        assert len(r["estimates"]) == len(r["estimate_steps"]) > 0
        assert all(0 <= g < 3 for g in [r["goal"], r["other_goal"], *r["estimates"]])
        assert min(r["coins_self"], r["coins_other"], r["coins_neither"]) >= 0
        if r["inferred"]:
            # t_inf: the first step of the final stretch of correct estimates
            assert r["estimates"][-1] == r["other_goal"]
            i = r["estimate_steps"].index(r["t_inf"])
            assert all(e == r["other_goal"] for e in r["estimates"][i:])
            assert i == 0 or r["estimates"][i - 1] != r["other_goal"]
        else:
            assert r["t_inf"] == -1
    # one episode, two slots: each other's goals, one shared reward (n_g0² + n_g1² - n_n²)
    by = {(r["episode"], r["slot"]): r for r in rows}
    for e in range(20):
        a, b = by[e, 0], by[e, 1]
        assert a["goal"] == b["other_goal"] and b["goal"] == a["other_goal"]
        n_a = a["coins_self"] + b["coins_other"]
        n_b = b["coins_self"] + a["coins_other"]
        n_n = a["coins_neither"] + b["coins_neither"]
        assert a["outcome"] == b["outcome"] == n_a**2 + n_b**2 - n_n**2


@pytest.mark.slow
def test_eval_trace_estimates_are_not_degenerate(coin_som, coin_eval, tmp_path):
    """Regression: a NaN Gumbel sample made every estimate argmax(NaN) = 0."""
    c = client(coin_som.home)
    local = c.download_artifacts(coin_eval.run_id, "eval_trace.json", str(tmp_path))
    table = json.loads(Path(local).read_text())
    column = table["columns"].index("estimates")
    estimates = {e for values in table["data"] for e in values[column]}
    assert len(estimates) > 1, f"every estimate is one of {estimates}"


# --------------------------------------------------------------------------- (c) load_run
@pytest.mark.slow
def test_load_run_returns_trained_config_and_weights(coin_som, somlab_home, monkeypatch):
    import somlab

    monkeypatch.setenv("SOMLAB_HOME", str(coin_som.home))
    loaded = somlab.load_run(coin_som.run_id)
    assert loaded.run_id == coin_som.run_id
    assert loaded.config == coin_config()
    state = checkpoint(coin_som.home, "coin", coin_som.run_id)
    assert [a.kind for a in loaded.agents] == state["agent_kinds"] == ["som", "som"]
    for agent, saved in zip(loaded.agents, state["agents"], strict=True):
        current = agent.state_dict()
        assert set(current) == set(saved)
        for key, tensor in saved.items():
            assert torch.equal(current[key].cpu(), tensor), key


# --------------------------------------------------------------------------- (d) scripted
@pytest.fixture(scope="module")
def greedy(jobs) -> Trained:
    return _trained(jobs["greedy"])


@pytest.mark.slow
def test_scripted_player_logs_its_reward(greedy):
    c, run = finished_run(greedy, "greedy-own-s0", "coin")
    assert run.data.tags["model"] == "greedy-own"
    points = history(c, greedy.run_id, "train/reward")
    assert [s for s, _ in points] == [64]
    assert points[-1][1] > 5
    assert [s for s, _ in history(c, greedy.run_id, "coin/self")] == [64]
    assert "config.json" in {a.path for a in c.list_artifacts(greedy.run_id)}


@pytest.mark.slow
def test_eval_of_a_scripted_run_is_a_one_line_error(greedy):
    before = count(greedy.home, "runs")
    proc = somlab(greedy.home, "eval", greedy.run_id, "--episodes", "2")
    assert_one_line_error(proc.returncode, proc.stderr, "scripted")
    assert count(greedy.home, "runs") == before


# --------------------------------------------------------------------------- (e) recipe, door
@pytest.mark.slow
def test_recipe_pairing_pretrains_then_plays(jobs):
    t = _trained(jobs["recipe"])
    c, run = finished_run(t, "som-vs-nom-ninf1-s0", "recipe")  # its 1 inference step
    assert run.data.tags["opponent"] == "nom"
    assert run.data.params["opponent"] == "nom"
    metrics = set(run.data.metrics)
    assert {"pretrain/train/reward", "pretrain/recipe/win"} <= metrics
    assert {"train/reward", "recipe/win", "recipe/win_opponent", "som/inference_acc"} <= metrics
    assert not any(k.startswith("pretrain/som/") for k in metrics)  # SOM pre-trains as NOM
    assert [s for s, _ in history(c, t.run_id, "pretrain/recipe/win")] == [16, 32]
    assert [s for s, _ in history(c, t.run_id, "recipe/win")] == [16, 32]
    state = checkpoint(t.home, "recipe", t.run_id)
    assert state["agent_kinds"] == ["som", "nom"]
    assert state["episodes_done"] == {"pretrain": 32, "train": 32}


@pytest.mark.slow
def test_door_trains_a_pool_of_five(jobs):
    t = _trained(jobs["door"])
    c, run = finished_run(t, "nom-s0", "door")
    assert run.data.params["game_options.door_pool_size"] == "5"
    assert [s for s, _ in history(c, t.run_id, "door/success")] == [32]
    assert checkpoint(t.home, "door", t.run_id)["agent_kinds"] == ["nom"] * 5


# --------------------------------------------------------------------------- (f) bad input
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
SOM = ["train", "--game", "coin", "--model", "som"]
"""A valid start of a command line, to which each case adds its one bad option."""
BAD_TRAIN = [
    pytest.param(["train", "--game", "chess", "--model", "som"], "chess", id="unknown-game"),
    pytest.param(["train", "--game", "coin", "--model", "bogus"], "bogus", id="unknown-model"),
    pytest.param([*SOM, "--set", "train.nope=1"], "train.nope", id="unknown-field"),
    pytest.param([*SOM, "--set", "train.batch_size=-1"], "train.batch_size", id="out-of-range"),
    pytest.param([*SOM, "--set", "train.batch_size=abc"], "train.batch_size", id="bad-type"),
    pytest.param([*SOM, "--episodes", "0"], "episodes", id="episodes"),
    pytest.param([*SOM, "--opponent", "nom"], "--opponent", id="opponent-on-coin"),
    pytest.param([*SOM, "--device", "cuda"], "cuda", id="cuda-missing", marks=NO_CUDA),
]


def assert_refused(proc: subprocess.CompletedProcess, needle: str) -> None:
    """The one-line error naming ``needle``, and no run started (no run id printed)."""
    assert_one_line_error(proc.returncode, proc.stderr, needle)
    assert "run id:" not in proc.stdout


@pytest.mark.parametrize(("args", "needle"), BAD_TRAIN)
def test_bad_train_input_fresh_folder(tmp_path, args, needle):
    proc = somlab(tmp_path, *args)
    assert_refused(proc, needle)
    assert count(tmp_path, "runs") in (None, 0)
    assert not (tmp_path / "mlartifacts").exists()


@pytest.mark.slow
def test_bad_eval_run_id_fresh_folder(jobs):
    job = jobs["eval-missing-fresh"]
    proc = job.result()
    assert count(job.home, "runs") in (None, 0)
    assert not (job.home / "mlartifacts").exists()
    assert_refused(proc, "0123456789abcdef0123456789abcdef")


@pytest.mark.slow
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        *(p for p in BAD_TRAIN if p.id != "cuda-missing"),  # fails before MLflow is imported
        pytest.param(BAD_EVAL, "0123456789abcdef0123456789abcdef", id="eval-missing"),
    ],
)
def test_bad_input_leaves_an_existing_store_alone(coin_som, args, needle):
    home = coin_som.home
    before = (count(home, "runs"), count(home, "experiments"))
    assert before[0] >= 1
    proc = somlab(home, *args)
    assert_refused(proc, needle)
    assert (count(home, "runs"), count(home, "experiments")) == before


# --------------------------------------------------------------------------- (g) help
@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--help"], ["train", "eval", "MLflow"]),
        (
            ["train", "--help"],
            ["--game", "--model", "--opponent", "--seed", "--episodes", "--device", "--set"],
        ),
        (["eval", "--help"], ["run_id", "--episodes", "--seed"]),
    ],
    ids=["somlab", "train", "eval"],
)
def test_help(tmp_path, args, words):
    proc = somlab(tmp_path, *args)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: somlab")
    for word in words:
        assert word in proc.stdout, word
    assert not (tmp_path / "mlflow.db").exists()


def test_every_verb_is_described_by_its_function():
    """Each verb's --help description is its cmd_* function's docstring (somlab.cli.common.verb),
    so no verb goes without one and none is written twice."""
    import inspect

    from somlab.cli import parser

    sub = next(a for a in parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) >= {"train", "eval", "replay", "save-agents", "reproduce", "study"}
    for name, verb_parser in sub.choices.items():
        func = verb_parser.get_default("func")
        assert func.__name__ == "cmd_" + name.replace("-", "_")
        assert len(verb_parser.description) > 40, name
        assert verb_parser.description == inspect.cleandoc(func.__doc__)
