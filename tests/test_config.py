"""RunConfig: the paper's defaults, validation messages, overrides and (de)serialisation."""

from __future__ import annotations

import dataclasses
import json

import pytest

from somlab.backend.records import InferenceSettings
from somlab.config import (
    GAME_NAMES,
    LEARNED_MODELS,
    SCRIPTED_MODELS,
    ConfigError,
    RunConfig,
    apply_overrides,
)

SECTIONS = ("game_options", "net", "inference", "train")


# --------------------------------------------------------------------------- defaults
def test_defaults_are_the_papers():
    c = RunConfig()
    # SOM inference (paper §4 "Training Details"): 10 SGD steps on z_other, lr 0.1
    assert c.inference.num_steps == 0 and c.num_inference_steps == 10
    assert c.inference.lr == 0.1
    # loss coefficients and discount
    assert c.train.entropy_coef == 0.01
    assert c.train.value_coef == 0.5
    assert c.train.gamma == 0.99
    # Adam(0.9, 0.999, eps 1e-8, no weight decay)
    assert c.train.adam_beta1 == 0.9
    assert c.train.adam_beta2 == 0.999
    assert c.train.adam_eps == 1e-8
    assert c.train.weight_decay == 0.0
    # the network width follows the game unless set
    assert c.net.hidden_size == 0
    assert c.train.device == "cpu"


@pytest.mark.parametrize(("game", "hidden"), [("coin", 64), ("recipe", 64), ("door", 128)])
def test_hidden_size_per_game(game, hidden):
    assert RunConfig(game=game).hidden_size == hidden
    assert apply_overrides(RunConfig(game=game), {"net.hidden_size": 32}).hidden_size == 32


@pytest.mark.parametrize(("game", "batch"), [("coin", 1024), ("recipe", 512), ("door", 1024)])
def test_batch_size_per_game(game, batch):
    assert RunConfig(game=game).train.batch_size == 0
    assert RunConfig(game=game).batch_size == batch
    assert apply_overrides(RunConfig(game=game), {"train.batch_size": 64}).batch_size == 64
    # the game's default follows the game, also when the game is changed by an override
    assert apply_overrides(RunConfig(game="door"), ["game=" + game]).batch_size == batch


@pytest.mark.parametrize(("game", "steps"), [("coin", 10), ("recipe", 5), ("door", 10)])
def test_inference_steps_per_game(game, steps):
    # the paper: 10 updates of z_other, 5 in its Recipe figure
    config = RunConfig(game=game)
    assert config.num_inference_steps == steps
    assert config.effective()["effective.num_steps"] == steps
    assert InferenceSettings.from_config(config).num_steps == steps
    assert apply_overrides(config, {"inference.num_steps": 3}).num_inference_steps == 3
    assert apply_overrides(RunConfig(game="coin"), ["game=" + game]).num_inference_steps == steps


def test_compile_auto_compiles_runs_of_at_least_fifty_batches():
    coin = RunConfig(game="coin")  # 100,000 episodes of 1024
    assert coin.compiles() and coin.effective()["effective.compile"] == 1
    short = apply_overrides(coin, {"episodes": 50 * 1024 - 1})
    assert not short.compiles() and short.effective()["effective.compile"] == 0
    assert apply_overrides(coin, {"episodes": 50 * 1024}).compiles()
    assert not coin.compiles(episodes=2048)  # a short evaluation of a long run
    # Recipe counts its pre-training: 100k + 1k episodes of 512
    assert apply_overrides(RunConfig(game="recipe"), {"episodes": 1000}).compiles()
    assert apply_overrides(short, {"train.compile": "on"}).compiles()
    assert not apply_overrides(coin, {"train.compile": "off"}).compiles()
    with pytest.raises(ConfigError, match="train.compile must be 'auto', 'on' or 'off'"):
        apply_overrides(coin, {"train.compile": "yes"})


def test_minibatches_are_checked_against_the_games_default_batch():
    apply_overrides(RunConfig(game="coin"), {"train.ppo_minibatches": 1024})
    with pytest.raises(ConfigError, match="ppo_minibatches"):
        apply_overrides(RunConfig(game="recipe"), {"train.ppo_minibatches": 1024})


def test_every_game_accepts_every_learned_model_and_its_scripted_players():
    for game in GAME_NAMES:
        for model in LEARNED_MODELS + SCRIPTED_MODELS[game]:
            c = RunConfig(game=game, model=model)
            assert c.is_scripted == (model not in LEARNED_MODELS)
            assert c.run_name == f"{model}-s0"


def test_run_names():
    assert RunConfig(game="coin", model="som", seed=3).run_name == "som-s3"
    assert RunConfig(game="recipe", model="som", opponent="nom").run_name == "som-vs-nom-s0"
    assert RunConfig(game="recipe", model="som", opponent="som").run_name == "som-s0"
    assert RunConfig(game="recipe", model="random", opponent="greedy-own").opponent_model == (
        "greedy-own"
    )
    assert RunConfig(game="door", model="nom").opponent_model == "nom"


# --------------------------------------------------------------------------- validation
def _make(spec):
    """``spec`` is constructor kwargs (dict) or ``--set`` strings (list) on the defaults."""
    if isinstance(spec, dict):
        return RunConfig(**spec)
    return apply_overrides(RunConfig(), spec)


# (input, substrings the message must contain: the field's --set name and what is allowed)
INVALID = [
    pytest.param(["train.batch_size=-4"], ["train.batch_size", ">= 1", "-4"], id="batch-neg"),
    pytest.param(["train.lr=0"], ["train.lr", "> 0"], id="lr-zero"),
    pytest.param(["train.lr=-1e-3"], ["train.lr", "> 0"], id="lr-neg"),
    pytest.param(["train.lr=nan"], ["train.lr", "> 0"], id="lr-nan"),
    pytest.param(["train.algorithm=sgd"], ["train.algorithm", "ppo", "a2c", "sgd"], id="algo"),
    pytest.param(["train.gamma=1.5"], ["train.gamma", "[0, 1]"], id="gamma"),
    pytest.param(["train.gae_lambda=-0.1"], ["train.gae_lambda", "[0, 1]"], id="lambda"),
    pytest.param(["train.ppo_epochs=0"], ["train.ppo_epochs", ">= 1"], id="ppo-epochs"),
    pytest.param(
        ["train.batch_size=2", "train.ppo_minibatches=4"],
        ["train.ppo_minibatches", "train.batch_size"],
        id="minibatches>batch",
    ),
    pytest.param(["train.device=tpu"], ["train.device", "cpu", "cuda"], id="device"),
    pytest.param(["train.log_every=0"], ["train.log_every", ">= 1"], id="log-every"),
    pytest.param(["train.checkpoint_every=0"], ["train.checkpoint_every"], id="ckpt-every"),
    pytest.param(["train.threads=-1"], ["train.threads", ">= 0"], id="threads"),
    pytest.param(["train.entropy_coef=-0.1"], ["train.entropy_coef", ">= 0"], id="entropy"),
    pytest.param(["train.max_grad_norm=-1"], ["train.max_grad_norm", ">= 0"], id="grad-norm"),
    pytest.param(
        ["train.recipe_pretrain_episodes=-1"], ["train.recipe_pretrain_episodes"], id="pretrain"
    ),
    pytest.param(["inference.num_steps=-1"], ["inference.num_steps", "[0, 1000]"], id="steps"),
    pytest.param(["inference.num_steps=5000"], ["inference.num_steps", "[0, 1000]"], id="steps+"),
    pytest.param(["inference.lr=0"], ["inference.lr", "> 0"], id="inf-lr"),
    pytest.param(["inference.temperature=0"], ["inference.temperature", "> 0"], id="temp"),
    pytest.param(
        ["game_options.frame=polar"], ["game_options.frame", "absolute", "egocentric"], id="frame"
    ),
    pytest.param(
        ["game_options.door_pool_size=1"],
        ["game_options.door_pool_size", ">= 2"],
        id="pool",
    ),
    pytest.param(
        ["net.hidden_size=-1"],
        ["net.hidden_size", ">= 0"],
        id="hidden",
    ),
    pytest.param(
        ["net.action_pred_coef=-1"],
        ["net.action_pred_coef", ">= 0"],
        id="pred-coef",
    ),
    pytest.param(
        ["train.lr=inf"],
        ["train.lr"],
        id="lr-inf",
    ),
    pytest.param(["seed=-1"], ["seed", "[0, 2**63)"], id="seed"),
    pytest.param(["episodes=0"], ["episodes", ">= 1"], id="episodes"),
    # choices
    pytest.param({"game": "chess"}, ["'chess'", "coin, recipe, door"], id="game"),
    pytest.param({"model": "bogus"}, ["'bogus'", "som", "greedy-own"], id="model"),
    pytest.param(
        {"game": "door", "model": "greedy-all"},
        ["'greedy-all'", "door", "greedy-both"],
        id="m-door",
    ),
    pytest.param(
        {"game": "recipe", "opponent": "bogus"}, ["opponent", "'bogus'", "nom"], id="opponent"
    ),
    pytest.param({"game": "coin", "opponent": "nom"}, ["--opponent", "Recipe"], id="opp-coin"),
    pytest.param({"game": "door", "opponent": "nom"}, ["--opponent", "Recipe"], id="opp-door"),
    pytest.param(  # a learned model may face a scripted opponent (tests/test_frozen_opponents.py)
        {"game": "recipe", "model": "random", "opponent": "nom"},
        ["learned", "scripted"],
        id="scripted-vs-learned",
    ),
    # --set syntax and unknown names
    pytest.param(["train.nope=1"], ["'train.nope'", "batch_size", "lr"], id="unknown-field"),
    pytest.param(["trian.lr=1"], ["'trian'", "train", "inference"], id="unknown-section"),
    pytest.param(["bogus=1"], ["'bogus'", "section.field"], id="unknown-top"),
    pytest.param(["game_options=1"], ["'game_options'", "section.field"], id="section-as-field"),
    pytest.param(["train.lr"], ["field=value", "'train.lr'"], id="no-equals"),
    # types
    pytest.param(["train.batch_size=abc"], ["train.batch_size", "int", "'abc'"], id="int-abc"),
    pytest.param(["train.batch_size=1.5"], ["train.batch_size", "int", "'1.5'"], id="int-frac"),
    pytest.param(["seed=x"], ["seed", "int", "'x'"], id="seed-type"),
    pytest.param(["train.lr=fast"], ["train.lr", "float", "'fast'"], id="float-type"),
    pytest.param(
        ["train.normalize_advantages=maybe"],
        ["train.normalize_advantages", "true or false", "'maybe'"],
        id="bool-type",
    ),
]


@pytest.mark.parametrize(("spec", "needles"), INVALID)
def test_invalid_values_raise_actionable_config_error(spec, needles):
    with pytest.raises(ConfigError) as info:
        _make(spec)
    message = str(info.value)
    assert "\n" not in message
    for needle in needles:
        assert needle in message, f"{needle!r} not in {message!r}"


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


def test_dict_override_with_wrong_type_is_a_config_error():
    with pytest.raises(ConfigError):
        apply_overrides(RunConfig(), {"train.batch_size": "abc"})


def test_from_dict_with_wrong_type_is_a_config_error():
    with pytest.raises(ConfigError):
        RunConfig.from_dict({"train": {"batch_size": "abc"}})


# --------------------------------------------------------------------------- parsing
@pytest.mark.parametrize("text", ["true", "True", "TRUE", "1", "yes", "on", " true "])
def test_bool_true(text):
    c = apply_overrides(RunConfig(), [f"train.normalize_advantages={text}"])
    assert c.train.normalize_advantages is True
    c = apply_overrides(RunConfig(), [f"game_options.recipe_allow_same_recipe={text}"])
    assert c.game_options.recipe_allow_same_recipe is True


@pytest.mark.parametrize("text", ["false", "False", "0", "no", "off", "OFF"])
def test_bool_false(text):
    c = apply_overrides(RunConfig(), [f"train.normalize_advantages={text}"])
    assert c.train.normalize_advantages is False


@pytest.mark.parametrize(
    ("item", "section", "name", "value"),
    [
        ("train.batch_size=32", "train", "batch_size", 32),
        ("train.batch_size=1e3", "train", "batch_size", 1000),
        ("train.lr=3e-4", "train", "lr", 3e-4),
        ("train.lr=1", "train", "lr", 1.0),
        ("inference.num_steps=0", "inference", "num_steps", 0),
        ("train.algorithm=a2c", "train", "algorithm", "a2c"),
        ("game_options.frame=egocentric", "game_options", "frame", "egocentric"),
        ("net.hidden_size=16", "net", "hidden_size", 16),
    ],
)
def test_string_overrides_are_typed(item, section, name, value):
    c = apply_overrides(RunConfig(), [item])
    got = getattr(getattr(c, section), name)
    assert got == value
    assert type(got) is type(value)


def test_string_overrides_top_level_and_value_with_equals():
    c = apply_overrides(RunConfig(), ["seed=7", "episodes=1e4", "model=nom", "game=door"])
    assert (c.seed, c.episodes, c.model, c.game) == (7, 10_000, "nom", "door")
    assert isinstance(c.episodes, int)


def test_dict_overrides_are_used_as_typed():
    base = RunConfig()
    c = apply_overrides(
        base,
        {
            "train.lr": 3e-4,
            "train.batch_size": 16,
            "inference.num_steps": 2,
            "seed": 5,
            "train.normalize_advantages": False,
        },
    )
    assert c.train.lr == 3e-4
    assert c.train.batch_size == 16
    assert c.inference.num_steps == 2
    assert c.seed == 5
    assert c.train.normalize_advantages is False
    # a new config; the original is untouched
    assert base == RunConfig()
    assert c != base


def test_overrides_apply_in_order_and_validate_the_result():
    c = apply_overrides(RunConfig(), ["train.lr=0.5", "train.lr=0.25"])
    assert c.train.lr == 0.25
    # individually valid, jointly invalid: minibatches > batch size
    with pytest.raises(ConfigError):
        apply_overrides(RunConfig(), ["train.batch_size=2", "train.ppo_minibatches=3"])
    assert apply_overrides(RunConfig(), []) == RunConfig()
    assert apply_overrides(RunConfig(), {}) == RunConfig()


# --------------------------------------------------------------------------- (de)serialisation
def _expected_flat_keys() -> set[str]:
    keys = set()
    for f in dataclasses.fields(RunConfig):
        if f.name in SECTIONS:
            section_cls = type(getattr(RunConfig(), f.name))
            keys |= {f"{f.name}.{g.name}" for g in dataclasses.fields(section_cls)}
        else:
            keys.add(f.name)
    return keys


def test_flat_has_every_field_with_its_value():
    c = apply_overrides(
        RunConfig(game="recipe", model="som", opponent="nom", seed=2, episodes=50),
        ["train.lr=0.002", "inference.num_steps=3", "game_options.frame=egocentric"],
    )
    flat = c.flat()
    assert set(flat) == _expected_flat_keys()
    assert len(flat) == len(_expected_flat_keys())
    for key, value in flat.items():
        assert not isinstance(value, dict | list)
        if "." in key:
            section, name = key.split(".")
            assert getattr(getattr(c, section), name) == value
        else:
            assert getattr(c, key) == value
    assert flat["train.lr"] == 0.002
    assert flat["inference.num_steps"] == 3
    assert flat["opponent"] == "nom"


def test_flat_keys_are_valid_overrides():
    """Every MLflow param name can be fed back as ``--set``."""
    c = RunConfig(game="door", model="nom")
    again = apply_overrides(RunConfig(), {k: v for k, v in c.flat().items()})
    assert again == c
    texts = [f"{k}={v}" for k, v in c.flat().items()]
    assert apply_overrides(RunConfig(), texts) == c


ROUND_TRIP = [
    RunConfig(),
    RunConfig(game="door", model="spp", seed=9, episodes=123),
    apply_overrides(
        RunConfig(game="recipe", model="som", opponent="nom"),
        [
            "train.algorithm=a2c",
            "train.recipe_pretrain_episodes=0",
            "inference.lr=0.05",
            "net.hidden_size=32",
            "game_options.recipe_allow_same_recipe=true",
            "net.spp_detach_opponent=false",
        ],
    ),
    RunConfig(game="coin", model="greedy-all"),
]


@pytest.mark.parametrize("config", ROUND_TRIP, ids=lambda c: c.run_name)
def test_to_dict_from_dict_round_trip(config):
    data = config.to_dict()
    assert set(data) == {f.name for f in dataclasses.fields(RunConfig)}
    assert RunConfig.from_dict(data) == config
    again = RunConfig.from_dict(json.loads(config.to_json()))
    assert again == config
    assert again.to_json() == config.to_json()
    assert again.flat() == config.flat()


def test_from_dict_fills_defaults_and_rejects_unknown_fields():
    assert RunConfig.from_dict({}) == RunConfig()
    assert RunConfig.from_dict({"train": {"lr": 0.5}}).train == dataclasses.replace(
        RunConfig().train, lr=0.5
    )
    with pytest.raises(ConfigError, match="bogus"):
        RunConfig.from_dict({"bogus": 1})
    with pytest.raises(ConfigError, match="train.nope"):
        RunConfig.from_dict({"train": {"nope": 1}})
    with pytest.raises(ConfigError, match="chess"):
        RunConfig.from_dict({"game": "chess"})


@pytest.mark.parametrize(
    ("text", "value"),
    [("9007199254740993", 9007199254740993), ("0", 0), ("1_000", 1000), ("1e6", 10**6)],
)
def test_integers_parse_exactly_with_no_float_in_between(text, value):
    config = apply_overrides(RunConfig(game="coin", model="nom"), [f"seed={text}"])
    assert config.seed == value and type(config.seed) is int  # 2**53 + 1 is not rounded


@pytest.mark.parametrize("text", ["1.5", "nan", "inf", "1e1000", "0x10", ""])
def test_a_non_integer_or_absurd_integer_is_refused(text):
    with pytest.raises(ConfigError, match="seed expects a value of type int"):
        apply_overrides(RunConfig(game="coin", model="nom"), [f"seed={text}"])
