"""``somlab replay`` and ``somlab eval --replays``: on a real MLflow store in a temporary folder
with a tiny trained run per game (hidden size 8, 4 episodes), one episode each."""

from __future__ import annotations

import re
import sqlite3
from contextlib import closing
from pathlib import Path

import mlflow
import pytest
import torch
from mlflow.tracking import MlflowClient
from PIL import Image

from somlab import rollout, tracking
from somlab.backend.records import InferenceSettings
from somlab.config import RunConfig, apply_overrides
from somlab.evaluate import eval_config
from somlab.factories import build_game, draw_agent_ids, make_generator
from somlab.metrics import inference_outcome
from somlab.models import pool
from somlab.replay.files import write_episode
from somlab.replay.record import record_episodes
from tests.cli_helpers import assert_one_line_error, main_exit, somlab_home_at

TINY = [
    "train.batch_size=4",
    "train.ppo_minibatches=1",
    "train.ppo_epochs=1",
    "train.log_every=4",
    "net.hidden_size=8",
    "inference.num_steps=2",
]
RUNS = {
    "coin": ("som", []),
    "recipe": ("som", ["opponent=ipp", "train.recipe_pretrain_episodes=4"]),
    "door": ("spp", []),
}
SEED = 7


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> dict:
    """A project folder with a tiny trained run per game and a scripted player's run."""
    from somlab.runs import train_run

    home = tmp_path_factory.mktemp("replay")
    ids: dict = {"home": home}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", "")
        mp.setenv("SOMLAB_HOME", str(home))
        torch.manual_seed(0)
        for game, (model, extra) in RUNS.items():
            config = apply_overrides(RunConfig(game=game, model=model, episodes=4), TINY + extra)
            ids[game], _ = train_run(config)
        ids["scripted"], _ = train_run(RunConfig(game="coin", model="greedy-own", episodes=4))
        mlflow.set_tracking_uri(None)
    return ids


@pytest.fixture
def project(store, monkeypatch) -> dict:
    """The module's store as SOMLAB_HOME and cwd, MLflow's own choice reset afterwards."""
    with somlab_home_at(store["home"], monkeypatch):
        yield store


@pytest.fixture(scope="module")
def replayed(store) -> dict:
    """``somlab replay RUN --episodes 1 --seed 7`` of every game, once for the module."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", "")
        mp.setenv("SOMLAB_HOME", str(store["home"]))
        for game in RUNS:
            assert main_exit(["replay", store[game], "--episodes", "1", "--seed", str(SEED)]) == 0
        mlflow.set_tracking_uri(None)
    return {game: store["home"] / "replays" / store[game] for game in RUNS}


def direct_rollout(run_id: str, seed: int = SEED, width: int = 1):
    """The pooled rollout of the run's evaluation batch (what ``somlab eval`` plays)."""
    loaded = tracking.load_run(run_id)
    config = eval_config(loaded.config, seed)
    generator = make_generator(config)
    game = build_game(config, generator, overlap=True, batch_size=width)
    ids = draw_agent_ids(config, width, generator, game.device)
    settings = InferenceSettings.from_config(loaded.config, width)
    return loaded, rollout.play_batch(game, loaded.agents, ids, generator, settings)


def steps_played(run_id: str) -> int:
    _, ro = direct_rollout(run_id)
    return int(ro.step_valid[:, 0].sum())


# --------------------------------------------------------------------------- the files


@pytest.mark.parametrize("game", list(RUNS))
def test_gif_has_one_frame_per_step_played(project, replayed, game):
    played = steps_played(project[game])
    assert played == {"coin": 20, "recipe": 50}.get(game, played) and 1 <= played <= 50
    with Image.open(replayed[game] / f"{game}-episode-000.gif") as gif:
        assert gif.n_frames == played
        assert gif.size[0] > 400 and gif.size[1] > 200


@pytest.mark.parametrize("game", list(RUNS))
def test_html_has_a_slider_over_every_frame_and_needs_no_network(project, replayed, game):
    played = steps_played(project[game])
    page = (replayed[game] / f"{game}-episode-000.html").read_text()
    assert re.search(rf'<input type="range" id="step" min="0" max="{played - 1}"', page)
    assert page.count('"data:image/png;base64,') == played
    assert "http://" not in page and "https://" not in page and "src=" not in page


@pytest.mark.parametrize("game", list(RUNS))
def test_replays_are_artifacts_of_the_run(project, replayed, game):
    client = MlflowClient(tracking.setup())
    listed = {a.path for a in client.list_artifacts(project[game], "replays")}
    assert listed == {f"replays/{game}-episode-000.gif", f"replays/{game}-episode-000.html"}
    assert client.get_run(project[game]).info.status == "FINISHED"


# --------------------------------------------------------------------------- the beliefs


def test_som_belief_is_the_softmax_of_the_rollouts_estimates(project, monkeypatch):
    """The replay's SOM bars are softmax(z̃_other) of the pooled rollout ``somlab eval``
    plays with the same seed, step by step (captured from its inference calls)."""
    estimates: list[torch.Tensor] = []
    infer = pool.infer_and_advance

    def capture(*args, **kwargs):
        z_new, advanced = infer(*args, **kwargs)
        estimates.append(z_new.clone())
        return z_new, advanced

    monkeypatch.setattr(pool, "infer_and_advance", capture)
    loaded, ro = direct_rollout(project["coin"])
    monkeypatch.undo()
    (episode,) = record_episodes(loaded.config, loaded.agents, 1, SEED)
    assert len(estimates) == len(episode.steps) == 20  # Coin: one observer per step
    moved = False
    for step, z in zip(episode.steps, estimates, strict=True):
        observer = 1 - step.acting
        belief = torch.from_numpy(step.beliefs[observer])
        torch.testing.assert_close(belief, torch.softmax(z[0], -1), rtol=0, atol=1e-5)
        assert int(belief.argmax()) == int(ro.estimate[step.t, 0])
        moved |= float(belief.max() - belief.min()) > 1e-4
    assert moved  # the estimate left the uniform 1/K
    for s in (0, 1):
        assert episode.t_inf[s] == int(inference_outcome(ro, s)[2][0])


def test_recipe_panels_follow_each_slots_model(project):
    """Recipe SOM against IPP: SOM's bars over the 4 recipes, IPP's over the 6 actions,
    each IPP prediction marked with the move it was about."""
    loaded, ro = direct_rollout(project["recipe"])
    (episode,) = record_episodes(loaded.config, loaded.agents, 1, SEED)
    assert episode.kinds == ("som", "ipp")
    checked = 0
    for step in episode.steps:
        assert step.beliefs[0].shape == (4,)
        if step.beliefs[1] is None:  # IPP has not moved yet
            continue
        assert step.beliefs[1].shape == (6,)
        assert abs(float(step.beliefs[1].sum()) - 1) < 1e-5
        if step.acting == 1 and step.t + 1 < 50:
            assert step.targets[1] == int(ro.actions[step.t + 1, 0])
            checked += 1
    assert checked >= 20


def test_door_replay_names_the_pool_pair(project):
    loaded, ro = direct_rollout(project["door"])
    (episode,) = record_episodes(loaded.config, loaded.agents, 1, SEED)
    assert episode.agent_ids == tuple(int(i) for i in ro.agent_ids[0])
    assert episode.agent_ids[0] != episode.agent_ids[1]
    for step in episode.steps:  # a door is open exactly while an agent stands on its switch
        pos = step.state["pos"]
        on = {int(r) for r, c in pos if c == 8}
        assert {k for k in range(5) if step.state["open"][k]} == on


@pytest.mark.parametrize("game", list(RUNS))
def test_each_step_keeps_the_outcome_so_far_and_the_last_the_final_one(project, game):
    """A step's outcome is the one after its move, from its own state: Coin's R of the coins
    collected so far (the final reward on the last step), Recipe's crafts, Door's goal."""
    loaded, ro = direct_rollout(project[game])
    (episode,) = record_episodes(loaded.config, loaded.agents, 1, SEED)
    first, last = episode.steps[0], episode.steps[-1]
    if game == "coin":
        assert first.outcome in {f"reward so far {r}" for r in (-1, 0, 1)}  # a coin at most
        assert last.outcome == "reward so far " + episode.outcome.removeprefix("reward ")
        rewards = [float(st.outcome.split()[-1]) for st in episode.steps]
        collected = [int(st.state["collected"].sum()) for st in episode.steps]
        changed = [a != b for a, b in zip(rewards, rewards[1:], strict=False)]
        grew = [a != b for a, b in zip(collected, collected[1:], strict=False)]
        assert all(g for c, g in zip(changed, grew, strict=True) if c)  # moves only on a coin
    elif game == "recipe":
        crafted = ["crafted" if ro.stats["crafted"][0, s] else "not crafted yet" for s in (0, 1)]
        assert last.outcome == f"so far agent 0 {crafted[0]}, agent 1 {crafted[1]}"
    else:
        reached = bool(ro.stats["success"][0])
        assert last.outcome == ("goal reached" if reached else "no goal reached yet")
        assert all(st.outcome == "no goal reached yet" for st in episode.steps[:-1])


def test_episodes_beyond_one_batch_are_evaluations_episodes_in_order(project):
    """5 episodes with batch_size 4: two batches, as ``somlab eval --episodes 5`` plays."""
    loaded, ro = direct_rollout(project["coin"], width=4)
    episodes = record_episodes(loaded.config, loaded.agents, 5, SEED)
    assert [e.index for e in episodes] == [0, 1, 2, 3, 4]
    for b, episode in enumerate(episodes[:4]):
        assert episode.goals == tuple(int(g) for g in ro.goals[b])
        assert [st.action for st in episode.steps] == ro.actions[:, b].tolist()


@pytest.mark.parametrize("formats", [("gif",), ("html",)])
def test_tog_and_nom_panels_and_one_format(project, tmp_path, formats):
    """TOG's panel (the given goal) and NOM's (none) draw, and one format writes one file."""
    loaded = tracking.load_run(project["coin"])
    (episode,) = record_episodes(loaded.config, loaded.agents, 1, SEED)
    episode.kinds = ("tog", "nom")
    episode.steps = episode.steps[:3]
    for step in episode.steps:
        step.beliefs = [torch.eye(3)[episode.goals[1]].numpy(), None]
    written = write_episode(episode, tmp_path, formats)
    assert [p.name for p in written] == [f"coin-episode-000.{formats[0]}"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [p.name for p in written]
    if formats == ("gif",):
        with Image.open(written[0]) as gif:
            assert gif.n_frames == 3
    else:
        assert written[0].read_text().count('"data:image/png;base64,') == 3


# --------------------------------------------------------------------------- eval --replays


def test_eval_logs_replays_of_its_own_first_episodes(project):
    assert main_exit(["eval", project["coin"], "--episodes", "3", "--replays", "1"]) == 0
    client = MlflowClient(tracking.setup())
    (run,) = client.search_runs(
        [client.get_run(project["coin"]).info.experiment_id],
        f"tags.`somlab.source_run` = '{project['coin']}'",
    )
    listed = {a.path for a in client.list_artifacts(run.info.run_id, "replays")}
    assert listed == {"replays/coin-episode-000.gif", "replays/coin-episode-000.html"}
    loaded = tracking.load_run(project["coin"])
    trace = tracking.load_table(run.info.run_id)
    (episode,) = record_episodes(
        loaded.config, loaded.agents, 1, loaded.config.seed + 10_000, batch_width=3
    )
    for s in (0, 1):
        row = trace[(trace.episode == 0) & (trace.slot == s)].iloc[0]
        mine = [st for st in episode.steps if st.acting != s]
        assert [int(st.beliefs[s].argmax()) for st in mine] == list(row.estimates)


# --------------------------------------------------------------------------- bad input


def snapshot(home: Path) -> tuple:
    with closing(sqlite3.connect(f"file:{home / 'mlflow.db'}?mode=ro", uri=True)) as con:
        rows = tuple(
            con.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
            for table in ("runs", "metrics", "params", "tags")
        )
    files = sorted(
        (str(p.relative_to(home)), p.stat().st_size)
        for p in home.rglob("*")
        if p.is_file() and not p.name.startswith("mlflow.db")
    )
    return rows, files


BAD = [
    pytest.param(["replay", "0123456789abcdef0123456789abcdef"], "0123456789abcdef", id="no-run"),
    pytest.param(["replay", "scripted"], "scripted", id="scripted-run"),
    pytest.param(["replay", "coin", "--episodes", "0"], "--episodes", id="episodes"),
    pytest.param(["replay", "coin", "--format", "mp4"], "--format", id="format"),
    pytest.param(["replay", "coin", "--seed", "-1"], "seed", id="seed"),
    pytest.param(["replay", "coin", "--out", "mlflow.db"], "--out", id="out-is-a-file"),
    pytest.param(["eval", "coin", "--episodes", "2", "--replays", "3"], "--replays", id="eval"),
]


@pytest.mark.parametrize(("argv", "needle"), BAD)
def test_bad_input_is_one_line_and_writes_nothing(project, capsys, argv, needle):
    argv = [project.get(a, a) for a in argv]
    before = snapshot(project["home"])
    capsys.readouterr()
    assert_one_line_error(main_exit(argv), capsys.readouterr().err, needle)
    assert snapshot(project["home"]) == before
