"""The scripted bounds (issue #29 item 2; not the paper's) as scripted models of the config,
kept apart from the paper's yardsticks, and as yardstick jobs of the reproduction's plan
(tests/analysis/test_bounds_and_traces.py reads them back as the report does)."""

from __future__ import annotations

from somlab.config import BOUND_MODELS, BOUND_PAIRS, RunConfig


def test_the_config_accepts_the_bounds_apart_from_the_papers_yardsticks():
    from somlab.config import SCRIPTED_MODELS
    from somlab.games.scripted import BOUNDS

    assert {g: tuple(p) for g, p in BOUNDS.items()} == BOUND_MODELS
    for game, names in BOUND_MODELS.items():
        assert not set(names) & set(SCRIPTED_MODELS[game])
    for game, pairs in BOUND_PAIRS.items():
        for a, b in pairs:
            config = RunConfig(game=game, model=a, opponent="" if a == b else b)
            assert config.is_scripted and config.opponent_model == b


def test_the_reproduction_runs_every_bound_pair_as_a_tagged_yardstick_job():
    from somlab.reproduce import PROFILES, plan

    for profile in ("smoke", "quick", "overnight"):
        jobs = [j for j in plan(profile) if dict(j.tags).get("somlab.protocol") == "bound"]
        pairs = {(j.game, j.model, j.config().opponent_model) for j in jobs}
        assert pairs == {(g, a, b) for g, ps in BOUND_PAIRS.items() for a, b in ps}
        assert {j.episodes for j in jobs} == {PROFILES[profile].yardstick_episodes}
        assert all(j.kind == "train" and j.seed == 0 for j in jobs)
        assert all(
            j.config().train.recipe_pretrain_episodes == 0 for j in jobs if j.game == "recipe"
        )
