"""The MLflow store location and checkpoints read back with ``weights_only=True`` (the scan
of the sources for unsafe ``torch.load`` calls is in tests/test_security.py)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
import torch

from somlab import tracking
from somlab.config import RunConfig, apply_overrides
from somlab.factories import load_agents
from somlab.train import Trainer


# --------------------------------------------------------------------------- store location
def _sqlite_file(uri: str) -> Path:
    """The database file of a ``sqlite:///`` URI (query options such as a timeout allowed)."""
    assert uri.startswith("sqlite:///"), uri
    return Path(uri.removeprefix("sqlite:///").split("?", 1)[0])


def test_tracking_uri_defaults_to_sqlite_in_somlab_home(somlab_home):
    assert tracking.project_root() == somlab_home.resolve()
    assert _sqlite_file(tracking.tracking_uri()) == somlab_home.resolve() / "mlflow.db"


def test_tracking_uri_honours_mlflow_tracking_uri(somlab_home, monkeypatch):
    other = f"sqlite:///{somlab_home / 'elsewhere' / 'store.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", other)
    assert tracking.tracking_uri() == other
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert tracking.tracking_uri() == "http://127.0.0.1:5000"
    # an empty variable counts as unset
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "")
    assert _sqlite_file(tracking.tracking_uri()) == somlab_home.resolve() / "mlflow.db"


def test_tracking_uri_follows_somlab_home_not_cwd(somlab_home, monkeypatch, tmp_path_factory):
    home = tmp_path_factory.mktemp("home")
    monkeypatch.setenv("SOMLAB_HOME", str(home))
    assert _sqlite_file(tracking.tracking_uri()) == home.resolve() / "mlflow.db"
    # relative SOMLAB_HOME: resolved against the current directory
    monkeypatch.setenv("SOMLAB_HOME", "proj")
    assert tracking.project_root() == (somlab_home / "proj").resolve()
    assert _sqlite_file(tracking.tracking_uri()) == (somlab_home / "proj").resolve() / "mlflow.db"


def test_tracking_uri_without_somlab_home_is_the_cwd(somlab_home, monkeypatch):
    monkeypatch.delenv("SOMLAB_HOME")
    assert _sqlite_file(tracking.tracking_uri()) == somlab_home.resolve() / "mlflow.db"


def test_setup_points_mlflow_at_the_configured_store(somlab_home, monkeypatch):
    import mlflow

    server = "http://127.0.0.1:9"  # never contacted: setup() only points MLflow at it
    monkeypatch.setenv("MLFLOW_TRACKING_URI", server)
    uri = tracking.setup()
    assert uri == tracking.tracking_uri() == server
    assert mlflow.get_tracking_uri() == uri
    assert not (somlab_home / "mlflow.db").exists()  # the default store is left alone


def test_tracking_uri_still_follows_somlab_home_after_setup(
    somlab_home, monkeypatch, tmp_path_factory
):
    tracking.setup()
    home = tmp_path_factory.mktemp("next")
    monkeypatch.setenv("SOMLAB_HOME", str(home))
    assert _sqlite_file(tracking.tracking_uri()) == home.resolve() / "mlflow.db"


# --------------------------------------------------------------------------- checkpoints
def _tiny(model: str) -> RunConfig:
    return apply_overrides(
        RunConfig(game="coin", model=model, episodes=4),
        [
            "train.batch_size=4",
            "train.ppo_minibatches=1",
            "train.ppo_epochs=1",
            "train.log_every=4",
            "inference.num_steps=1",
            "net.hidden_size=8",
        ],
    )


def _assert_same(a, b, where="state"):
    """Deep equality of nested dicts/lists/tensors."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor), where
        assert a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, list | tuple):
        assert isinstance(b, list | tuple) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


@pytest.mark.parametrize("model", ["som", "spp"])
def test_checkpoint_round_trip_with_weights_only(model):
    config = _tiny(model)
    trainer = Trainer(config)
    trainer.run()
    state = dict(trainer.state_dict(), run_id="0" * 32)  # as TrainingRun.log_checkpoint adds
    buffer = io.BytesIO()
    torch.save(state, buffer)
    loaded = torch.load(io.BytesIO(buffer.getvalue()), map_location="cpu", weights_only=True)

    _assert_same(state, loaded)
    assert loaded["agent_kinds"] == [model, model]
    assert loaded["episodes_done"] == {"train": 4}
    assert RunConfig.from_dict(json.loads(loaded["config"])) == config

    agents = load_agents(loaded, config)
    assert [a.kind for a in agents] == [model, model]
    for rebuilt, trained in zip(agents, trainer.agents, strict=True):
        _assert_same(trained.state_dict(), rebuilt.state_dict(), "agent")
    # the optimiser state survives too (Adam moments after one update)
    assert loaded["optimizers"][0]["state"], "optimizer state is empty after training"


def test_runs_and_experiments_say_what_they_are_in_the_mlflow_ui(somlab_home):
    from mlflow.tracking import MlflowClient

    from somlab.runs import eval_run, train_run

    config = apply_overrides(
        RunConfig(game="recipe", model="som", opponent="nom", seed=3, episodes=8),
        {
            "train.batch_size": 8,
            "train.log_every": 8,
            "train.recipe_pretrain_episodes": 8,
            "net.hidden_size": 8,
        },
    )
    tags = {"somlab.profile": "smoke", "somlab.job": "recipe/som-vs-nom/s3"}
    run_id, _ = train_run(config, extra_tags=tags)
    eval_id, _ = eval_run(run_id, 4)
    client = MlflowClient()
    note = client.get_run(run_id).data.tags[tracking.NOTE_TAG]
    assert note == (
        "Recipe: som against nom, seed 3, training; 8 episodes; after 8 of pre-training on "
        "the no-overlap variant; profile smoke; job recipe/som-vs-nom/s3."
    )
    eval_note = client.get_run(eval_id).data.tags[tracking.NOTE_TAG]
    assert eval_note.startswith("Recipe: som against nom, seed 3, evaluation")
    assert f"of run {run_id}" in eval_note
    exp = client.get_experiment_by_name("recipe")
    assert exp.tags[tracking.NOTE_TAG] == tracking.EXPERIMENT_NOTES["recipe"]
    # an experiment made before descriptions existed gets one the next time it is used
    old = client.create_experiment("door")
    assert tracking.NOTE_TAG not in client.get_experiment(old).tags
    tracking.experiment_id("door")
    assert client.get_experiment(old).tags[tracking.NOTE_TAG] == tracking.EXPERIMENT_NOTES["door"]


def test_a_runs_rate_is_read_from_its_intervals_not_from_its_sittings_mean():
    """perf/wall_s counts from the phase's start in each process. A continuation from a
    checkpoint starts it again (that interval is left out); a pause stays inside one
    interval, which the median outvotes. A run that logged its intervals' own rates is
    read from them."""
    import pandas as pd

    from somlab.tracking import (
        INTERVAL_RATE_KEY,
        WALL_KEY,
        interval_rate_curve,
        interval_rates,
        training_rate,
    )

    steps = [100, 200, 300, 400, 500, 600]
    wall = [1.0, 2.0, 3.0, 503.0, 1.0, 2.0]  # 100 eps/s; a 499 s pause; resumed at 400
    assert interval_rates(steps, wall) == [
        (100, 100.0),
        (200, 100.0),
        (300, 100.0),
        (400, 0.2),
        (600, 100.0),
    ]
    assert interval_rates([100], [0.0]) == []

    def history(key, values, at=steps):
        return pd.DataFrame({"key": key, "step": at, "value": values})

    assert training_rate(history(WALL_KEY, wall)) == 100.0
    # a step logged twice (re-logged after a continuation): the later point counts
    again = history(WALL_KEY, [1.0, 2.0, 3.0, 1.0, 2.0], at=[100, 200, 300, 200, 300])
    assert training_rate(again) == 100.0
    logged = pd.concat([history(WALL_KEY, wall), history(INTERVAL_RATE_KEY, [90.0] * 6)])
    assert training_rate(logged) == 90.0
    assert training_rate(history(WALL_KEY, [], at=[])) is None
    # the logged rates, one per step too: a re-logged step's later value replaces the earlier
    relogged = history(INTERVAL_RATE_KEY, [90.0, 90.0, 10.0, 80.0], at=[100, 200, 300, 300])
    assert interval_rate_curve(relogged) == [(100.0, 90.0), (200.0, 90.0), (300.0, 80.0)]
    assert training_rate(relogged) == 90.0
    assert interval_rate_curve(history(WALL_KEY, wall)) == interval_rates(steps, wall)
