"""The profiles and the plan: what the protocol runs, as jobs.

:class:`Profile` holds one profile's seeds and budgets, :data:`PROFILES` the four of them
(``paper``, ``overnight``, ``quick``, ``smoke``; docs/DECISIONS.md gives the budgets and the
curves behind them), :class:`Job` one unit of the protocol, :func:`plan` every job of a
profile in the queue's order and :func:`job_episodes` the episodes a job plays.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from somlab.config import (
    BOUND_PAIRS,
    LEARNED_MODELS,
    NINF_STEPS,
    NUM_STEPS_DEFAULT,
    RECIPE_PAIRS,
    SCRIPTED_MODELS,
    RunConfig,
    apply_overrides,
)

MODELS = LEARNED_MODELS
YARDSTICKS = SCRIPTED_MODELS  # every scripted player of a game is run as a yardstick
BOUNDS = BOUND_PAIRS  # and every pair of the bounds (issue #29; not the paper's), tagged apart
ABLATIONS = {
    # SOM and NOM on Coin under the paper's frame and reward timing, beside the defaults
    "paper-frame-timing": (
        ("game_options.coin_reward_timing", "end"),
        ("game_options.frame", "absolute"),
    ),
}


@dataclass(frozen=True)
class Profile:
    seeds: int | dict[str, int]  # one count for every game, or one per game
    episodes: dict[str, int]  # per game (Recipe: adversarial training episodes)
    eval_episodes: int
    overrides: dict[str, Any] = field(default_factory=dict)  # applied to every job
    game_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    yardstick_episodes: int = 10_000
    # seeds of the inference-steps sweep: 0 = the game's seeds; or one count per game
    ninf_seeds: int | dict[str, int] = 0
    ablation_seeds: int = 0  # seeds of SOM and NOM on Coin per entry of ABLATIONS (0 = none)
    exact_seeds: int = 0  # seeds of SOM-exact on Coin (inference.method = "exact"; 0 = none)
    # {game: {model: n}}: a model's main-run seeds or episodes where they differ from the
    # game's (Coin's TOG levels off long before the others; IPP and SPP get fewer seeds)
    model_seeds: dict[str, dict[str, int]] = field(default_factory=dict)
    model_episodes: dict[str, dict[str, int]] = field(default_factory=dict)
    ninf_episodes: dict[str, int] = field(default_factory=dict)  # the sweep's; absent: the game's
    ablation_episodes: int = 0  # the ablation's Coin runs (0 = Coin's budget)

    def seeds_of(self, game: str, model: str = "") -> int:
        n = self.model_seeds.get(game, {}).get(model, 0)
        return n or (self.seeds[game] if isinstance(self.seeds, dict) else self.seeds)

    def episodes_of(self, game: str, model: str = "") -> int:
        """A main run's budget: the model's own where the profile gives one, else the game's."""
        return self.model_episodes.get(game, {}).get(model) or self.episodes[game]

    def ninf_seeds_of(self, game: str) -> int:
        n = self.ninf_seeds.get(game, 0) if isinstance(self.ninf_seeds, dict) else self.ninf_seeds
        return n or self.seeds_of(game)


PROFILES: dict[str, Profile] = {
    # Budgets from the paper's hints (SPEC §5): Coin ~3M, Recipe 100k frozen then training,
    # Door up to ~10-20M. docs/DECISIONS.md explains the choice.
    "paper": Profile(
        seeds=5,
        episodes={"coin": 3_000_000, "recipe": 1_000_000, "door": 10_000_000},
        eval_episodes=1000,
        game_overrides={
            "recipe": {
                "train.recipe_pretrain_episodes": 500_000,
                "train.recipe_frozen_episodes": 100_000,
            }
        },
        overrides={"train.log_every": 20_000, "train.checkpoint_every": 200_000},
    ),
    # One night on a 2-core machine with --workers 2 (its dry-run ETA), sized from the
    # learning curves of docs/DECISIONS.md ("Budgets of the overnight profile").
    "overnight": Profile(
        seeds={"coin": 3, "recipe": 2, "door": 2},
        episodes={"coin": 3_000_000, "recipe": 50_000, "door": 400_000},
        eval_episodes=1000,
        game_overrides={"recipe": {"train.recipe_pretrain_episodes": 120_000}},
        model_seeds={"coin": {"ipp": 2, "spp": 2}},
        model_episodes={"coin": {"tog": 1_000_000}},
        ninf_seeds={"coin": 1, "recipe": 1, "door": 1},
        # Coin's sweep where SOM's accuracy has levelled: by 1.03M ± 0.11M at 3M (90%
        # interval up to 1.30M; docs/DECISIONS.md, "The Coin sweep's budget")
        ninf_episodes={"coin": 1_300_000, "door": 250_000},
        ablation_seeds=2,  # issue #16: SOM and NOM, 2 seeds, the paper's frame and timing
        ablation_episodes=700_000,
        exact_seeds=2,
        overrides={"train.log_every": 10_240, "train.checkpoint_every": 51_200},
    ),
    # About an hour with --workers 2: Coin's TOG passes half of greedy-both at ~170k episodes
    # (docs/DECISIONS.md); Recipe and Door only start to learn at these budgets.
    "quick": Profile(
        seeds=1,
        episodes={"coin": 250_000, "recipe": 10_240, "door": 20_480},
        eval_episodes=1000,
        yardstick_episodes=4000,
        game_overrides={"recipe": {"train.recipe_pretrain_episodes": 20_480}},
        overrides={"train.log_every": 5_120, "train.checkpoint_every": 51_200},
    ),
    "smoke": Profile(
        seeds=1,
        episodes={"coin": 32, "recipe": 16, "door": 16},
        eval_episodes=16,
        yardstick_episodes=32,
        game_overrides={
            "recipe": {"train.recipe_pretrain_episodes": 16, "train.recipe_frozen_episodes": 8}
        },
        overrides={
            "train.batch_size": 8,
            "train.log_every": 8,
            "train.ppo_epochs": 1,
            "train.ppo_minibatches": 1,
            "net.hidden_size": 8,
            "train.checkpoint_every": 10**6,
        },
        exact_seeds=1,
    ),
}


@dataclass(frozen=True)
class Job:
    """One unit of the protocol; ``key`` identifies it across re-runs and workers."""

    key: str
    kind: str  # "train" | "eval"
    game: str
    model: str
    opponent: str = ""
    seed: int = 0
    episodes: int = 0
    overrides: tuple[tuple[str, Any], ...] = ()
    tags: tuple[tuple[str, str], ...] = ()
    source: str = ""  # eval: key of the train job it evaluates

    def config(self) -> RunConfig:
        base = RunConfig(
            game=self.game,
            model=self.model,
            opponent=self.opponent,
            seed=self.seed,
            episodes=self.episodes,
        )
        return apply_overrides(base, dict(self.overrides))


def plan(profile_name: str, games: tuple[str, ...] = ()) -> list[Job]:
    """Every job of a profile, training before the evaluations that depend on it; with
    ``games``, only those games' jobs (a part of the protocol: its figures and claims then
    say what they miss)."""
    if profile_name not in PROFILES:
        raise ValueError(f"unknown profile {profile_name!r}; choose one of {', '.join(PROFILES)}")
    prof = PROFILES[profile_name]
    jobs: list[Job] = []

    def add_train(game, model, opponent, seed, extra=(), tags=(), learned=True, episodes=0):
        over = dict(prof.overrides)
        if learned:
            over.update(prof.game_overrides.get(game, {}))
        over.update(dict(extra))
        if not learned:  # a scripted yardstick: nothing to learn, so no Recipe pre-training
            over = {
                k: v
                for k, v in over.items()
                if k.startswith("train.log") or k == "train.batch_size"
            }
            if game == "recipe":
                over.update(
                    {"train.recipe_pretrain_episodes": 0, "train.recipe_frozen_episodes": 0}
                )
        name = f"{model}-vs-{opponent}" if opponent else model
        suffix = "".join(f"-{k.split('.')[-1]}{v}" for k, v in extra)
        key = f"{game}/{name}{suffix}/s{seed}"
        if not learned:
            episodes = prof.yardstick_episodes
        jobs.append(
            Job(
                key,
                "train",
                game,
                model,
                opponent if opponent != model else "",
                seed,
                episodes or prof.episodes_of(game, model),
                tuple(sorted(over.items())),
                tuple(tags),
            )
        )
        return key

    for game in ("coin", "recipe", "door"):
        for name in YARDSTICKS[game]:
            add_train(game, name, "", 0, learned=False, tags=(("somlab.protocol", "yardstick"),))
        for model, opponent in BOUNDS.get(game, ()):
            opponent = "" if opponent == model else opponent
            add_train(game, model, opponent, 0, learned=False, tags=(("somlab.protocol", "bound"),))
    ninf_tag = (("somlab.sweep", "ninf"),)
    # The queue's order: the longest runs first, so that the night does not end on one long
    # run with a worker idle: Coin's main runs (SOM and NOM seed by seed, so that each seed's
    # pair trains side by side and the paired comparison grows with every finished seed;
    # then SOM-exact, SPP, IPP, TOG), then Door's and Recipe's, the seeds of one model next
    # to each other; then the sweep and the ablation.
    coin_order = ["som", "nom"]
    coin_order += [m for m in MODELS if m not in coin_order]
    for seed in range(max(prof.seeds_of("coin", m) for m in coin_order[:2])):
        for model in coin_order[:2]:
            if seed < prof.seeds_of("coin", model):
                add_train("coin", model, "", seed, tags=ninf_tag if model == "som" else ())
    for seed in range(prof.exact_seeds):  # the best inference SOM's network allows
        add_train("coin", "som", "", seed, (("inference.method", "exact"),))
    for model in ("spp", "ipp", "tog"):
        for seed in range(prof.seeds_of("coin", model)):
            add_train("coin", model, "", seed)
    for game in ("door", "recipe"):
        if game == "recipe":
            pairs = [*RECIPE_PAIRS, *((m, m) for m in MODELS)]
        else:
            pairs = [(m, "") for m in MODELS]
        for model, opponent in pairs:
            swept = model == "som" and opponent in ("", "nom")
            for seed in range(prof.seeds_of(game, model)):
                add_train(game, model, opponent, seed, tags=ninf_tag if swept else ())
    for game, opponent in (("coin", ""), ("door", ""), ("recipe", "nom")):
        for steps in NINF_STEPS:
            if steps == NUM_STEPS_DEFAULT[game]:
                continue  # the main SOM runs are the points at the game's default
            for seed in range(prof.ninf_seeds_of(game)):
                extra = (("inference.num_steps", steps),)
                add_train(
                    game,
                    "som",
                    opponent,
                    seed,
                    extra,
                    ninf_tag,
                    episodes=prof.ninf_episodes.get(game, 0),
                )
    for name, extra in ABLATIONS.items():
        for model in ("som", "nom"):
            for seed in range(prof.ablation_seeds):
                add_train(
                    "coin",
                    model,
                    "",
                    seed,
                    extra,
                    (("somlab.ablation", name),),
                    episodes=prof.ablation_episodes,
                )
    for job in list(jobs):
        ablation = dict(job.tags).get("somlab.ablation")
        if job.model == "som" and "num_steps" not in job.key and not ablation:
            # the main runs and SOM-exact's; not a sweep-only point nor an ablation
            jobs.append(
                Job(
                    f"eval/{job.key}",
                    "eval",
                    job.game,
                    job.model,
                    job.opponent,
                    job.seed,
                    prof.eval_episodes,
                    source=job.key,
                )
            )
    return [j for j in jobs if j.game in games] if games else jobs


def job_episodes(job: Job) -> int:
    """The episodes ``job`` plays: all phases of a Recipe run, the pre-training of the
    config's defaults included (:attr:`RunConfig.played_episodes`)."""
    return job.config().played_episodes if job.kind == "train" else job.episodes
