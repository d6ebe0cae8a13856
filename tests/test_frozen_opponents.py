"""Recipe against an opponent that does not learn (issue #29, not the paper's): a scripted
player in slot 1 (``--opponent greedy-own``, ``doubled-first``) or the opponent's network
frozen from the end of pre-training on (``train.opponent_learns = false``).

Both backends play a scripted slot with its script and infer its goal, take no update for
a frozen agent, and agree with each other; the default (both learn) is untouched
(tests/test_backends.py pins its digests); bad combinations are refused in one line.
"""

from __future__ import annotations

import copy

import pytest
import torch
from mlflow.tracking import MlflowClient

from somlab import tracking
from somlab.backend.records import InferenceSettings
from somlab.config import ConfigError, RunConfig, apply_overrides
from somlab.evaluate import evaluate
from somlab.factories import SCRIPTED_ID, draw_agent_ids, learner_kinds, scripted_opponent
from somlab.games import make
from somlab.games.scripted import scripted_action
from somlab.learner import PooledBackend
from somlab.metrics import batch_metrics
from somlab.reference import ReferenceBackend
from somlab.replay.record import record_episodes
from somlab.rollout import play_batch
from somlab.train import Trainer
from tests.cli_helpers import assert_one_line_error, main_exit, set_options, somlab_home_at
from tests.models import single_thread  # noqa: F401 (autouse fixture)
from tests.models.test_exact_inference import assert_same_points
from tests.models.test_pool import close, game_dims, make_agents
from tests.test_backends import short_run, train


def recipe(model: str = "som", opponent: str = "greedy-own", **over) -> RunConfig:
    """A tiny Recipe run: 32 episodes of pre-training, then 32 adversarial."""
    base = {
        "opponent": opponent,
        "episodes": 32,
        "train.batch_size": 16,
        "train.log_every": 16,
        "train.ppo_minibatches": 2,
        "train.recipe_pretrain_episodes": 32,
        "net.hidden_size": 16,
        "inference.num_steps": 3,
    }
    base.update(over)
    return apply_overrides(RunConfig(game="recipe", model=model), base)


def params_of(agent) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in agent.state_dict().items()}


def same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def changed(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    """Some parameter both hold, of one shape (a SOM started from a NOM has the NOM's
    names; its goal input is wider), differs."""
    return any(k in b and a[k].shape == b[k].shape and not torch.equal(a[k], b[k]) for k in a)


# --------------------------------------------------------------------------- the config


def test_a_learned_model_may_face_a_scripted_opponent():
    config = recipe()
    assert learner_kinds(config) == ["som"]  # the script is no agent
    assert scripted_opponent(config) is not None
    ids = draw_agent_ids(config, 4, torch.Generator(), torch.device("cpu"))
    assert ids.tolist() == [[0, SCRIPTED_ID]] * 4
    assert scripted_opponent(recipe(opponent="nom")) is None  # a learned opponent: no script


@pytest.mark.parametrize(
    "model,opponent,learns,name",
    [
        ("som", "doubled-first", True, "som-vs-doubled-first-s0"),
        ("nom", "greedy-own", True, "nom-vs-greedy-own-s0"),
        ("nom", "nom", False, "nom-vs-nom-frozenopp-s0"),
        ("som", "nom", False, "som-vs-nom-frozenopp-s0"),
        ("tog", "nom", False, "tog-vs-nom-frozenopp-s0"),
        ("som", "nom", True, "som-vs-nom-s0"),  # the paper's: as before
        ("nom", "nom", True, "nom-s0"),
    ],
)
def test_the_run_name_tells_the_opponent_apart(model, opponent, learns, name):
    config = RunConfig(
        game="recipe", model=model, opponent=opponent, episodes=16
    )  # inference steps at the game's default: no ninf part
    config = apply_overrides(config, {"train.opponent_learns": learns})
    assert config.run_name == name
    assert config.flat()["train.opponent_learns"] is learns
    assert config.flat()["opponent"] == opponent


def test_the_default_has_both_learn():
    assert RunConfig().train.opponent_learns is True


BAD = [
    pytest.param(
        {"game": "coin", "model": "som"}, ["train.opponent_learns=false"], "for Recipe", id="coin"
    ),
    pytest.param(
        {"game": "door", "model": "nom"}, ["train.opponent_learns=false"], "for Recipe", id="door"
    ),
    pytest.param(
        {"game": "recipe", "model": "som", "opponent": "greedy-own"},
        ["train.opponent_learns=false"],
        "never learns",
        id="scripted-frozen",
    ),
    pytest.param(
        {"game": "recipe", "model": "greedy-own", "opponent": "nom"},
        [],
        "cannot be paired with a learned opponent",
        id="scripted-vs-learned",
    ),
]


@pytest.mark.parametrize("fields,sets,needle", BAD)
def test_bad_combinations_are_refused_in_one_line(fields, sets, needle):
    with pytest.raises(ConfigError, match=needle) as err:
        apply_overrides(RunConfig(**fields), sets) if sets else RunConfig(**fields)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("fields,sets,needle", BAD)
def test_the_cli_refuses_them_with_exit_2(fields, sets, needle, somlab_home, capsys):
    argv = ["train", "--game", fields["game"], "--model", fields["model"], "--episodes", "8"]
    if "opponent" in fields:
        argv += ["--opponent", fields["opponent"]]
    for item in sets:
        argv += ["--set", item]
    code = main_exit(argv)
    assert_one_line_error(code, capsys.readouterr().err, needle)
    assert not (somlab_home / "mlflow.db").exists()  # nothing written


# --------------------------------------------------------------------------- playing


def always(action: int):
    """A scripted player that plays ``action`` in every episode."""

    def player(game, generator):
        return torch.full((game.batch_size,), action, dtype=torch.long)

    return player


def recording(name: str, calls: list):
    """The scripted player ``name``, which keeps each call's acting slots and actions."""

    def player(game, generator):
        actions = scripted_action(name, game, generator)
        calls.append((game.acting_agent().clone(), actions.clone()))
        return actions

    return player


PLAYS = [
    pytest.param(play_batch, id="pooled"),
    pytest.param(
        __import__("somlab.reference", fromlist=["play_batch"]).play_batch, id="reference"
    ),
]


@pytest.mark.parametrize("play", PLAYS)
@pytest.mark.parametrize("kind", ["som", "nom", "tog"])
def test_a_scripted_opponent_plays_its_script(play, kind):
    """Hand-made: a player that always picks (action 5) moves slot 1 on every one of its
    turns; the agent moves slot 0 and, as SOM, infers slot 1's goal after each of its
    moves, and only then."""
    game = make("recipe", batch_size=8, seed=3)
    pick = game.action_names.index("pick")
    agents = make_agents([kind], game_dims("recipe"), seed=5)
    ids = torch.tensor([[0, SCRIPTED_ID]] * 8)
    settings = InferenceSettings.of(num_steps=2, lr=0.5)
    ro = play(game, agents, ids, torch.Generator().manual_seed(1), settings, scripted=always(pick))
    scripted_turn = (ro.acting == 1) & ro.step_valid
    assert bool(scripted_turn.any()) and bool(((ro.acting == 0) & ro.step_valid).any())
    assert bool((ro.actions[scripted_turn] == pick).all())
    assert bool((ro.logp[scripted_turn] == 0).all()) and bool((ro.values[scripted_turn] == 0).all())
    assert bool((ro.logp[(ro.acting == 0) & ro.step_valid] < 0).all())  # the agent's draws
    if kind == "som":
        assert bool((ro.estimate[scripted_turn] >= 0).all())  # inferred after its moves
        assert bool((ro.estimate[ro.acting == 0] == -1).all())  # nobody infers the agent
        metrics = batch_metrics("recipe", ro, [kind])
        assert 0 <= metrics["som/inference_acc"] <= 1
    else:
        assert ro.estimate is None
    assert set(ro.z_other_in) == ({0} if kind in ("som", "tog") else set())


@pytest.mark.parametrize("play", PLAYS)
def test_doubled_first_plays_as_in_play_scripted(play):
    """The real script: every move slot 1 makes is the one ``doubled-first`` chose for the
    state it saw."""
    calls: list = []
    game = make("recipe", batch_size=16, seed=4)
    agents = make_agents(["som"], game_dims("recipe"), seed=6)
    ids = torch.tensor([[0, SCRIPTED_ID]] * 16)
    ro = play(
        game,
        agents,
        ids,
        torch.Generator().manual_seed(2),
        InferenceSettings.of(num_steps=2, lr=0.5),
        scripted=recording("doubled-first", calls),
    )
    assert len(calls) == game.max_steps
    for t, (acting, actions) in enumerate(calls):
        mine = (acting == 1) & ro.step_valid[t]
        assert torch.equal(ro.actions[t, mine], actions[mine]), t
    assert (
        float(ro.stats["crafted"][:, 1].mean()) > 0.5
    )  # the script crafts; the agent is untrained


def test_a_scripted_slot_without_a_player_is_refused():
    game = make("recipe", batch_size=4, seed=0)
    agents = make_agents(["nom"], game_dims("recipe"), seed=0)
    ids = torch.tensor([[0, SCRIPTED_ID]] * 4)
    with pytest.raises(ValueError, match="no scripted player"):
        play_batch(game, agents, ids, torch.Generator(), InferenceSettings.of())


@pytest.mark.parametrize("kind", ["som", "tog"])
def test_both_backends_play_a_scripted_opponent_alike(kind):
    """The same seed: the same actions, estimates and recurrent inputs on either backend."""
    config = recipe(kind, "greedy-own")
    agents = make_agents([kind], game_dims("recipe"), seed=8)
    rollouts = []
    for backend in (PooledBackend, ReferenceBackend):
        b = backend([copy.deepcopy(a) for a in agents], config)
        game = make("recipe", batch_size=16, seed=9)
        ids = draw_agent_ids(config, 16, torch.Generator(), torch.device("cpu"))
        settings = InferenceSettings.of(num_steps=3, lr=0.5)
        rollouts.append(b.play(game, ids, torch.Generator().manual_seed(4), settings))
    pooled, reference = rollouts
    assert torch.equal(pooled.actions, reference.actions)
    assert torch.equal(pooled.rewards, reference.rewards)
    close(pooled.logp, reference.logp, atol=1e-5, rtol=0, msg="logp")
    if kind == "som":
        assert torch.equal(pooled.estimate, reference.estimate)
    assert torch.equal(pooled.z_other_in[0], reference.z_other_in[0])


# --------------------------------------------------------------------------- training


def snapshot_at_end_of_pretraining(config: RunConfig, backend: str):
    """A Trainer of ``config`` on ``backend`` run to the end, with each agent's parameters
    at its start, at the end of pre-training (the last ``pretrain/`` point) and at the end."""
    config = apply_overrides(config, {"train.backend": backend})
    snaps: dict[str, list] = {}
    holder: list[Trainer] = []

    def log(metrics, step):
        if any(k.startswith("pretrain/") for k in metrics):
            snaps["pretrained"] = [params_of(a) for a in holder[0].agents]

    trainer = Trainer(config, log=log)
    holder.append(trainer)
    snaps["start"] = [params_of(a) for a in trainer.agents]
    trainer.run()
    snaps["end"] = [params_of(a) for a in trainer.agents]
    return trainer, snaps


@pytest.mark.parametrize("backend", ["pooled", "reference"])
@pytest.mark.parametrize("model", ["nom", "som", "tog"])
def test_a_frozen_opponent_learns_in_pretraining_only(backend, model):
    trainer, snaps = snapshot_at_end_of_pretraining(
        recipe(model, "nom", **{"train.opponent_learns": False}), backend
    )
    assert [a.kind for a in trainer.agents] == [model, "nom"]
    assert trainer.backend.frozen == {1}
    assert changed(snaps["start"][1], snaps["pretrained"][1])  # pre-training taught it
    assert same(snaps["pretrained"][1], snaps["end"][1])  # then it stayed as it was
    assert changed(snaps["pretrained"][0], snaps["end"][0])  # slot 0 kept learning
    # the frozen agent's Adam state is the one pre-training left: its step count too
    steps = {int(s["step"]) for s in trainer.optimizer_state_dicts()[1]["state"].values()}
    assert steps == {2 * 2 * trainer.config.train.ppo_epochs}  # 2 batches x 2 minibatches


@pytest.mark.parametrize("backend", ["pooled", "reference"])
def test_slot_0_learns_against_a_scripted_opponent(backend):
    trainer, snaps = snapshot_at_end_of_pretraining(recipe("som", "greedy-own"), backend)
    assert [a.kind for a in trainer.agents] == ["som"]
    assert changed(snaps["start"][0], snaps["pretrained"][0])  # it pre-trained (as NOM)
    assert changed(snaps["pretrained"][0], snaps["end"][0])  # and, as SOM, kept learning


@pytest.mark.parametrize(
    "model,opponent,over",
    [
        ("som", "greedy-own", {}),
        ("nom", "nom", {"train.opponent_learns": False}),
        ("som", "nom", {"train.opponent_learns": False}),
    ],
    ids=["som-vs-greedy-own", "nom-vs-frozen-nom", "som-vs-frozen-nom"],
)
def test_trainers_give_the_same_run_on_either_backend(model, opponent, over):
    """Pre-training and the adversarial game, float32: the same logged points and
    parameters (the twin test of tests/test_backends.py, on these opponents)."""
    over = {"opponent": opponent, "train.recipe_pretrain_episodes": 32, "episodes": 32, **over}
    pooled, h_pooled = train(short_run("recipe", model, "pooled", **over))
    reference, h_reference = train(short_run("recipe", model, "reference", **over))
    assert_same_points(h_pooled, h_reference)
    for mine, ref in zip(pooled.agents, reference.agents, strict=True):
        for (n, p), (_, q) in zip(mine.named_parameters(), ref.named_parameters(), strict=True):
            close(p, q, atol=5e-3, rtol=0, msg=n)


@pytest.mark.parametrize(
    "opponent,over", [("nom", {"train.opponent_learns": False}), ("greedy-own", {})]
)
def test_a_resumed_run_continues_exactly(opponent, over):
    """A checkpoint inside the adversarial phase continues to the uninterrupted run's end."""
    config = recipe("som", opponent, **{"train.checkpoint_every": 16, "episodes": 48, **over})
    saved: list = []
    full = Trainer(config, checkpoint=lambda s: saved.append(copy.deepcopy(s)))
    full.run()
    middle = next(s for s in saved if s["episodes_done"].get("train") == 16)
    resumed = Trainer(config)
    resumed.load_state_dict(middle)
    resumed.run()
    assert resumed.backend.frozen == full.backend.frozen
    for mine, theirs in zip(resumed.agents, full.agents, strict=True):
        assert same(params_of(mine), params_of(theirs))


# --------------------------------------------------------------------------- end to end

TINY = [
    "train.recipe_pretrain_episodes=16",
    "train.batch_size=16",
    "train.log_every=16",
    "net.hidden_size=8",
    "train.threads=1",
]
E2E = {  # run name -> ``somlab train --game recipe`` options (and TINY)
    "som-vs-doubled-first-s0": ["--model", "som", "--opponent", "doubled-first"],
    "som-vs-nom-frozenopp-s0": ["--model", "som", "--opponent", "nom"]
    + ["--set", "train.opponent_learns=false"],
}


def train_in_store(argv: list[str]) -> str:
    """``somlab train --game recipe ARGV`` for 32 episodes, tiny (:data:`TINY`), in the
    current project folder; its MLflow run id."""
    argv = ["train", "--game", "recipe", *argv, "--episodes", "32", *set_options(*TINY)]
    assert main_exit(argv) == 0
    client = MlflowClient(tracking.setup())
    (run,) = client.search_runs(
        [client.get_experiment_by_name("recipe").experiment_id],
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )  # the run just trained
    return run.info.run_id


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> dict:
    """A project folder with the two tiny runs of :data:`E2E` (by run name), trained once
    through the command line."""
    home = tmp_path_factory.mktemp("opponents")
    with pytest.MonkeyPatch.context() as mp, somlab_home_at(home, mp):
        torch.manual_seed(0)
        return {"home": home} | {name: train_in_store(argv) for name, argv in E2E.items()}


@pytest.fixture
def project(store, monkeypatch) -> dict:
    """The module's store as SOMLAB_HOME and cwd."""
    with somlab_home_at(store["home"], monkeypatch):
        yield store


def finished_run(project: dict, name: str):
    """The store's run ``name`` (of :data:`E2E`), checked finished and named so."""
    run = MlflowClient(tracking.setup()).get_run(project[name])
    assert run.info.status == "FINISHED"
    assert run.info.run_name == name
    return run


def test_a_run_against_doubled_first_in_a_real_store(project):
    run = finished_run(project, "som-vs-doubled-first-s0")
    assert run.data.params["opponent"] == "doubled-first"
    assert run.data.tags["opponent"] == "doubled-first"
    assert {"recipe/win", "recipe/win_opponent", "som/inference_acc"} <= set(run.data.metrics)
    assert run.data.metrics["recipe/win_opponent"] > 0.5  # the script crafts


def test_a_frozen_opponent_run_in_a_real_store(project):
    run = finished_run(project, "som-vs-nom-frozenopp-s0")
    assert run.data.params["train.opponent_learns"] == "False"


OPPONENTS = [
    pytest.param("som-vs-doubled-first-s0", "doubled-first", SCRIPTED_ID, id="doubled-first"),
    pytest.param("som-vs-nom-frozenopp-s0", "nom", 1, id="frozen-nom"),
]


@pytest.mark.parametrize("name,opponent,opponent_id", OPPONENTS)
def test_eval_plays_against_the_opponent_it_trained_against(project, name, opponent, opponent_id):
    """``somlab eval RUN``: slot 1 is the opponent of training (the script, agent id −1, or
    the frozen network, agent 1), and SOM in slot 0 infers its goal."""
    run_id = project[name]
    assert main_exit(["eval", run_id, "--episodes", "20"]) == 0
    client = MlflowClient(tracking.setup())
    (evaluation,) = client.search_runs(
        [client.get_run(run_id).info.experiment_id], f"tags.`somlab.source_run` = '{run_id}'"
    )
    assert evaluation.info.status == "FINISHED"
    assert evaluation.info.run_name == f"{name}-eval"
    metrics = evaluation.data.metrics
    assert {"eval/recipe/win", "eval/recipe/win_opponent", "eval/som/inference_acc"} <= set(metrics)
    if opponent == "doubled-first":
        assert metrics["eval/recipe/win_opponent"] > 0.5  # the script crafts
    trace = tracking.load_table(evaluation.info.run_id)
    assert len(trace) == 40
    slot0, slot1 = trace[trace.slot == 0], trace[trace.slot == 1]
    assert set(slot0.model) == {"som"} and set(slot0.agent) == {0}
    assert set(slot1.model) == {opponent} and set(slot1.agent) == {opponent_id}
    assert all(len(e) > 0 for e in slot0.estimates)  # SOM inferred the opponent's goal
    assert slot1.estimates.isna().all()  # nobody infers the agent


@pytest.mark.parametrize("name,opponent,opponent_id", OPPONENTS)
def test_replay_draws_the_opponent_it_trained_against(project, name, opponent, opponent_id):
    """``somlab replay RUN``: the GIF and the page, with slot 1 named as its model (the
    script's name), no belief of its own where it keeps none, and SOM's belief about it;
    the first episode that ``somlab eval`` plays with that seed."""
    run_id = project[name]
    assert main_exit(["replay", run_id, "--episodes", "1", "--seed", "3"]) == 0
    folder = project["home"] / "replays" / run_id
    assert sorted(p.name for p in folder.iterdir()) == [
        "recipe-episode-000.gif",
        "recipe-episode-000.html",
    ]
    loaded = tracking.load_run(run_id)
    (episode,) = record_episodes(loaded.config, loaded.agents, 1, seed=3)
    assert episode.kinds == ("som", opponent)
    assert episode.agent_ids == (0, opponent_id)
    assert all(step.beliefs[1] is None for step in episode.steps)  # a script, or NOM
    assert all(step.beliefs[0].shape == (4,) for step in episode.steps)
    _, trace = evaluate(loaded.config, loaded.agents, 1, seed=3)
    row = next(r for r in trace if r["slot"] == 0)
    moves = [st for st in episode.steps if st.acting == 1]
    assert [int(st.beliefs[0].argmax()) for st in moves] == row["estimates"]
