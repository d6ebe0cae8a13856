"""Run names (:attr:`somlab.config.RunConfig.run_name`, the one rule): every run of the
protocol is told apart from its neighbours in its experiment by its name alone."""

from __future__ import annotations

from collections import Counter

import pytest

from somlab.config import RunConfig, apply_overrides
from somlab.reproduce import PROFILES, plan


@pytest.mark.parametrize(
    ("game", "model", "opponent", "overrides", "name"),
    [
        ("coin", "som", "", {}, "som-s0"),
        ("coin", "som", "", {"inference.num_steps": 5}, "som-ninf5-s0"),
        ("coin", "som", "", {"inference.num_steps": 10}, "som-s0"),  # Coin's default
        ("recipe", "som", "nom", {"inference.num_steps": 1}, "som-vs-nom-ninf1-s0"),
        ("coin", "som", "", {"inference.method": "exact"}, "som-exact-s0"),
        ("coin", "nom", "", {"inference.num_steps": 5}, "nom-s0"),  # no SOM, no inference
        (
            "coin",
            "som",
            "",
            {"game_options.frame": "absolute", "game_options.coin_reward_timing": "end"},
            "som-absframe-endreward-s0",
        ),
        ("recipe", "tog", "", {"game_options.recipe_reward_timing": "end"}, "tog-endreward-s0"),
        ("door", "greedy-own", "", {}, "greedy-own-s0"),
    ],
)
def test_a_run_name_says_what_sets_the_run_apart(game, model, opponent, overrides, name):
    config = RunConfig(game=game, model=model, opponent=opponent)
    assert apply_overrides(config, overrides).run_name == name


@pytest.mark.parametrize("profile", list(PROFILES))
def test_no_two_runs_of_a_profile_share_a_name_in_their_experiment(profile):
    jobs = plan(profile)
    by_key = {j.key: j for j in jobs}
    names = Counter()
    for job in jobs:
        if job.kind == "eval":  # somlab.runs.eval_run: its training run's name, "-eval"
            names[(job.game, f"{by_key[job.source].config().run_name}-eval")] += 1
        else:
            names[(job.game, job.config().run_name)] += 1
    assert [name for name, n in names.items() if n > 1] == []
    assert ("coin", "som-exact-s0-eval") in names or not PROFILES[profile].exact_seeds
