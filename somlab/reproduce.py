"""The paper's whole protocol as a queue of runs held by Optuna's storage (SPEC §5, §7).

Each job — one training run, one scripted yardstick, or one 1000-episode evaluation of a
trained SOM run — is an *enqueued trial* of the study ``reproduce-<profile>``: the storage is
the queue, so ``--workers N`` on one machine (journal file) or workers on several machines
(one PostgreSQL storage, one MLflow tracking server) drain it together. A job whose trial is
COMPLETE is never run again; a FAILED job, or one left RUNNING by a dead process on this
host, is enqueued again when the command is re-run. The figures and the report follow.

Profiles: ``overnight`` (the default: every figure and claim, Coin to the paper's 3M; 11 h
on 2 idle cores by its dry run, over sittings), ``paper`` (the paper's protocol and
budgets), ``quick`` (about an hour; Coin learns) and ``smoke`` (minutes; used by a test).
docs/DECISIONS.md gives the budgets and the curves behind them.
"""

from __future__ import annotations

import itertools
import os
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from somlab import queue
from somlab.config import (
    BOUND_PAIRS,
    DEFAULT_THREADS,
    LEARNED_MODELS,
    NINF_STEPS,
    NUM_STEPS_DEFAULT,
    RECIPE_PAIRS,
    SCRIPTED_MODELS,
    RunConfig,
    apply_overrides,
    on_threads,
)
from somlab.outbox import ServerAway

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
RUN_OVERHEAD_S = 3.0  # MLflow run creation, artifacts, process start (measured: 2-4 s)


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
        ninf_episodes={"coin": 1_000_000, "door": 250_000},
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


# ----------------------------------------------------------------------------- the queue

JOB = "job"
"""User attribute of every queued trial of the protocol: the key of its job."""


class HandBack(Exception):
    """An evaluation whose training run is still queued: its ticket goes back to the end of
    the queue and the worker takes the next one."""


def _job_study(storage, profile: str):
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(
        study_name=f"reproduce-{profile}",
        storage=storage,
        load_if_exists=True,
        direction="minimize",
    )
    if "note" not in study.user_attrs:  # what optuna-dashboard shows beside the studies
        study.set_user_attr(
            "note", f"the job queue of somlab reproduce --profile {profile}, not an optimisation"
        )
    return study


def sync_queue(study, jobs: list[Job]) -> dict[str, str]:
    """Enqueues every job that is neither complete, waiting nor running, and marks trials of
    dead local workers FAILED. Returns ``{job key: state}`` after syncing.

    A job whose trial completed at a smaller budget than the plan's (the profile's budget
    rose since; :func:`_short`) is to be extended, its run continued from its last
    checkpoint to the new budget; its evaluation is then made again. Jobs that were started
    and did not finish (a FAILED or dead trial: killed, crashed, or stopped with the
    sitting), and jobs to extend, go to the front of the queue, so that the runs with a
    checkpoint continue before new ones start. Optuna hands out waiting trials oldest first,
    so the waiting tickets behind them are failed and enqueued again in the plan's order.
    Run it before this command's workers start; workers elsewhere may take a ticket meanwhile
    (it then runs once, from its own ticket)."""
    from optuna.trial import TrialState

    state: dict[str, str] = {}
    started: set[str] = set()
    waiting = []
    planned = {j.key: j for j in jobs}
    for t in study.get_trials(deepcopy=False):
        key = t.user_attrs.get(JOB)
        if key is None:
            continue
        if t.state == TrialState.COMPLETE and key in planned and _short(t, planned):
            started.add(key)  # finished at a smaller budget: its run trains on from there
            continue
        if t.state == TrialState.RUNNING and not queue.worker_alive(t):
            queue.set_state(study, t, TrialState.FAIL)
            started.add(key)
            continue
        if t.state == TrialState.FAIL:
            started.add(key)
        if t.state == TrialState.WAITING:
            waiting.append(t)
        if t.state in (TrialState.COMPLETE, TrialState.RUNNING, TrialState.WAITING):
            if state.get(key) != "COMPLETE":
                state[key] = t.state.name
    resumed = [j for j in jobs if j.key in started and j.key not in state]
    if resumed and waiting:
        for t in waiting:
            queue.set_state(study, t, TrialState.FAIL)
            del state[t.user_attrs[JOB]]
    order = resumed + [j for j in jobs if j not in resumed]
    for job in order:
        if job.key not in state:
            study.enqueue_trial({JOB: job.key}, user_attrs={JOB: job.key})
            state[job.key] = "WAITING"
    return state


def sync_for_worker(study, jobs: list[Job], storage_url: str) -> int:
    """:func:`sync_queue` as a worker starts, so that a bare ``somlab worker`` continues
    the jobs stopped with the last sitting (their tickets FAIL) as ``reproduce`` does.
    Returns how many stopped or dead jobs were queued again.

    On a journal file the sync holds a lock beside it: workers started together queue a
    stopped job once. On a database shared by machines no lock covers every worker, so
    a worker leaves the queue as it is (``somlab reproduce --workers 0`` syncs it)."""
    from optuna.trial import TrialState

    if "://" in storage_url:
        return 0
    import fcntl

    with open(f"{storage_url}.sync.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            before = {
                t.user_attrs[JOB]
                for t in study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
                if JOB in t.user_attrs
            }
            state = sync_queue(study, jobs)
            first = [j.key for j in jobs if state.get(j.key) == "WAITING"]
            return sum(1 for key in first if key not in before and _was_started(study, key))
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _was_started(study, key: str) -> bool:
    from optuna.trial import TrialState

    return any(
        t.user_attrs.get(JOB) == key and t.state in (TrialState.FAIL, TrialState.COMPLETE)
        for t in study.get_trials(deepcopy=False)
    )


def run_job(
    job: Job,
    run_ids: dict[str, str],
    progress: Any = None,
    profile: str = "",
    stop: Any = None,
    threads: int | None = None,
) -> str:
    """Runs ``job`` (a training run continued from its checkpoint if it has one, or an
    evaluation of its finished source) and returns its run id; ``threads`` as
    :func:`~somlab.config.on_threads`."""
    from somlab.runs import eval_run, train_run

    tags = dict(job.tags, **{"somlab.job": job.key})
    if profile:
        tags["somlab.profile"] = profile
    if job.kind == "eval":
        source = run_ids.get(job.source)
        if source is None:
            raise RuntimeError(f"{job.key}: its training run {job.source} has no finished run")
        run_id, _ = eval_run(source, job.episodes, progress=progress, extra_tags=tags)
    else:
        runs = _job_runs(job)
        run_id, _ = train_run(
            on_threads(job.config(), threads),
            progress=progress,
            extra_tags=tags,
            resume=_unfinished_run(job, runs) or _short_run(job, runs),
            stop=stop,
        )
    return run_id


def _job_runs(job: Job):
    """The training runs of ``job`` in the store, whatever their status, oldest first (one
    query for :func:`_unfinished_run` and :func:`_short_run`); None for a scripted job,
    which is never continued, or none in the store."""
    from somlab import tracking

    if job.model not in MODELS:
        return None
    frame = tracking.runs_frame(
        job.game, run_type="train", status=None, extra_filter=f"tags.`somlab.job` = '{job.key}'"
    )
    return frame.sort_values("start_time") if len(frame) else None


def _short_run(job: Job, runs) -> tuple[str, dict[str, Any]] | None:
    """The latest FINISHED run of ``job`` (``runs``: :func:`_job_runs`) when its budget is
    below the job's (the profile's budget rose): continued from its last checkpoint, it
    trains on to the new budget as if given it from the start (``somlab train --resume RUN
    --episodes N``)."""
    from somlab import tracking

    finished = None if runs is None else runs[runs.status == "FINISHED"]
    if finished is None or not len(finished):
        return None
    run_id = finished.run_id.iloc[-1]
    if tracking.run_budget(tracking.get_run(run_id)) >= job.episodes:
        return None
    return run_id, tracking.load_checkpoint(run_id)[1]


def _unfinished_run(job: Job, runs) -> tuple[str, dict[str, Any]] | None:
    """The latest run of ``job`` (``runs``: :func:`_job_runs`) left KILLED or stale RUNNING
    (its worker died) with a checkpoint, to continue rather than start again; runs still
    alive are left alone.
    A stale RUNNING run without a checkpoint (its worker died before the first) is marked
    KILLED, so that the job's new run is the only one shown as running."""
    from mlflow.tracking import MlflowClient

    from somlab import tracking

    if runs is None:
        return None
    frame = runs[runs.status.isin(["KILLED", "RUNNING"])]
    for run_id in reversed(list(frame.run_id)):
        if tracking.run_liveness(tracking.get_run(run_id)) == "alive":
            continue  # another worker is still training it
        try:
            return run_id, tracking.load_checkpoint(run_id)[1]
        except tracking.RunNotFound:
            if frame.status[frame.run_id == run_id].item() == "RUNNING":
                MlflowClient(tracking.setup()).set_terminated(run_id, "KILLED")
            continue
    return None


def _in_progress(study, key: str) -> bool:
    """Whether a live worker is running job ``key`` now."""
    from optuna.trial import TrialState

    return any(
        t.user_attrs.get(JOB) == key and queue.worker_alive(t)
        for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    )


def finished_run_ids(study, jobs: list[Job] | None = None) -> dict[str, str]:
    """``{job key: run id}`` of the complete trials; with ``jobs``, only of those complete
    at the budget the plan gives them now (not :func:`_short`)."""
    from optuna.trial import TrialState

    planned = {j.key: j for j in jobs or []}
    return {
        t.user_attrs[JOB]: t.user_attrs["run_id"]
        for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
        if "run_id" in t.user_attrs
        and JOB in t.user_attrs
        and not (jobs is not None and _short(t, planned))
    }


BUDGET_ATTR = "episodes"
"""User attribute of a complete training ticket: the budget its run was trained to."""
SOURCE_BUDGET_ATTR = "source_episodes"
"""User attribute of a complete evaluation ticket: the budget of the run it evaluated."""
_budgets: dict[tuple[str, str], int] = {}  # run id and attribute -> a budget read from MLflow


def _short(trial, planned: dict[str, Job]) -> bool:
    """Whether a complete ticket falls short of its job's budget in ``planned``: a training
    run trained to fewer episodes, or an evaluation of a run that has been trained on since.
    Tickets completed before the budgets were recorded on them read them from MLflow (the
    run's budget; an evaluation's source at the budget it was created with)."""
    job = planned.get(trial.user_attrs.get(JOB))
    if job is None or job.model not in MODELS:  # a scripted yardstick is never extended
        return False
    if job.kind == "train":
        return _ticket_budget(trial, BUDGET_ATTR) < job.episodes
    source = planned.get(job.source)
    return source is not None and _ticket_budget(trial, SOURCE_BUDGET_ATTR) < source.episodes


def _ticket_budget(trial, attr: str) -> int:
    if attr in trial.user_attrs:
        return int(trial.user_attrs[attr])
    from somlab import tracking

    run_id = trial.user_attrs.get("run_id", "")
    if (run_id, attr) not in _budgets:
        run = tracking.get_run(run_id)
        if attr == BUDGET_ATTR:
            _budgets[(run_id, attr)] = tracking.run_budget(run)
        else:  # made before runs could be extended: its source at its first budget
            source = tracking.get_run(run.data.params.get("eval.source_run", ""))
            _budgets[(run_id, attr)] = int(source.data.params.get("episodes", 0))
    return _budgets[(run_id, attr)]


def work(
    profile: str,
    storage_url: str,
    threads: int | None = None,
    show_progress: bool = True,
    heartbeat_interval: int = 60,
    grace_period: int = 180,
    stop: Any = None,
    on_job: Callable[[bool], None] | None = None,
) -> int:
    """One worker (:func:`somlab.queue.drain`): runs the profile's queued jobs until none is
    waiting or running; returns how many it ran. An evaluation whose training run another
    worker has waits for it; one whose training run is still queued goes back to the end of
    the queue. Any number of workers, on any machines sharing the storage, may run.

    ``stop`` (a :class:`~somlab.stop.StopRequest`) stops a training job after its current
    batch (checkpointed, KILLED, its ticket FAIL so that a restart continues it first); set
    between jobs, it stops before the next one. Either way :class:`~somlab.stop.Stopped`
    is raised, saying which job it stopped, and Optuna's per-trial failure warning (with
    the KeyboardInterrupt's traceback) is not printed. ``on_job(True)`` is called as a
    job starts and ``on_job(False)`` as it ends (a worker's signal handler reads it).
    ``threads`` is every run's torch threads (:func:`~somlab.config.on_threads`); None
    leaves each run its own ``train.threads``."""
    import optuna
    import torch

    from somlab.stop import Stopped, StopRequest

    if threads != 0:  # 0: torch's own choice; None: the runs' own (and one for the evals)
        torch.set_num_threads(threads or DEFAULT_THREADS)
    stop = stop if stop is not None else StopRequest()
    plan_jobs = plan(profile)
    jobs = {j.key: j for j in plan_jobs}
    storage = queue.open_storage(
        storage_url,
        heartbeat_interval,
        grace_period,
        on_stale=partial(queue.retry, ticket_attr=JOB),
        queue_only=True,
    )
    study = _job_study(storage, profile)
    requeued = sync_for_worker(study, plan_jobs, storage_url)
    if requeued and show_progress:
        print(f"worker: {requeued} stopped jobs queued again, first", file=sys.stderr)
    bar = None
    if show_progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=0, unit="ep", unit_scale=True, dynamic_ncols=True, leave=False)
    current: list[str] = []  # the job being run, for the stop's message

    def interrupted(raising: bool = True) -> None:
        # The trial ends FAIL (a restart puts it first); Optuna's warning of that would
        # print the interrupt's traceback.
        optuna.logging.set_verbosity(optuna.logging.ERROR)
        if raising:
            raise KeyboardInterrupt("stop requested")

    def objective(trial) -> float:
        key = trial.user_attrs[JOB]
        if key not in jobs:
            raise RuntimeError(f"queued job {key!r} is not in the {profile!r} profile's plan")
        # The key is the ticket's user attribute, not a param: a param's value space (every
        # key of the plan) could not change, and a later version's plan may add jobs.
        queue.mark_worker(trial)
        if stop.is_set():  # asked during the last job, which ran to its end: this ticket
            interrupted()  # goes to the restart (FAIL, first)
        job = jobs[key]
        done = finished_run_ids(study, plan_jobs).get(key)
        if done is not None:  # a second ticket of a finished job: nothing to run
            trial.set_user_attr("run_id", done)
            return 0.0
        if job.kind == "eval":  # wait for its training run if another worker has it
            while job.source not in finished_run_ids(study, plan_jobs) and _in_progress(
                study, job.source
            ):
                if stop.is_set():
                    interrupted()
                time.sleep(1)
            if job.source not in finished_run_ids(study, plan_jobs):
                # Its training run is still queued (e.g. re-queued after its worker died,
                # behind this eval): waiting here could deadlock every worker.
                study.enqueue_trial({JOB: key}, user_attrs={JOB: key})
                raise HandBack(key)
        if bar is not None:
            bar.set_description(job.key)
        current[:] = [key]
        if on_job is not None:
            on_job(True)
        try:
            run_id = run_job(job, finished_run_ids(study), bar, profile, stop, threads)
        except ServerAway:  # checkpointed: queued again, a retry continues the run
            queue.retry(study, queue.stored(study, trial), JOB)
            raise
        except KeyboardInterrupt:
            interrupted(raising=False)
            raise
        finally:
            if on_job is not None:
                on_job(False)
        trial.set_user_attr("run_id", run_id)
        if job.kind == "train":
            trial.set_user_attr(BUDGET_ATTR, job.episodes)
        elif job.source in jobs:
            trial.set_user_attr(SOURCE_BUDGET_ATTR, jobs[job.source].episodes)
        current.clear()
        return 0.0

    try:
        return queue.drain(study, objective, JOB, "://" in storage_url, catch=(HandBack,))
    except KeyboardInterrupt:
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        what = f"{current[0]} stopped (a restart continues it)" if current else "no job running"
        raise Stopped(f"worker stopped: {what}") from None
    finally:
        if bar is not None:
            bar.close()


STOPPED_EXIT = 130
"""The exit status of a worker process that a stop ended (128 + SIGINT, as a shell's)."""


def _worker_process(profile: str, storage_url: str, threads: int) -> None:
    """A worker process of ``reproduce --workers N``: :func:`work` with its own stop.

    It starts with SIGINT ignored (the parent ignores it while starting its workers), so a
    terminal's Ctrl-C, which reaches the whole process group, is the parent's to handle:
    the parent sends each worker one SIGTERM. The first SIGTERM stops a training job after
    its current batch (checkpointed), an evaluation or a yardstick after it ends (seconds),
    and a worker waiting for a ticket at once; a second stops at once. The worker gets
    SIGTERM too when its parent dies (Linux), so none outlives it. A stop prints nothing:
    the parent says what was saved."""
    import signal
    import sys

    from somlab.stop import StopRequest

    _die_with_parent()
    stop = StopRequest()
    state = {"signals": 0, "in_job": False}

    def on_term(signum: int, frame: Any) -> None:
        state["signals"] += 1
        if state["signals"] == 1 and stop.request():
            return  # a trainer stops after its current batch
        if state["signals"] == 1 and state["in_job"]:
            stop.set()  # the job ends (or its trainer's first batch does), then the worker
            return
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def progress(flag: bool) -> None:
        state["in_job"] = flag

    try:
        work(profile, storage_url, threads, False, stop=stop, on_job=progress)
    except KeyboardInterrupt:  # Stopped included: the parent reads what was saved
        sys.exit(STOPPED_EXIT)
    except Exception:
        # An interrupt inside a library's call (a storage or store request between two
        # jobs) can surface as that library's own error; once stopped, it is the stop's.
        if state["signals"]:
            sys.exit(STOPPED_EXIT)
        raise


def _die_with_parent() -> None:
    """Asks Linux to send this process SIGTERM when its parent dies (prctl
    PR_SET_PDEATHSIG); elsewhere nothing."""
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def job_episodes(job: Job) -> int:
    """The episodes ``job`` plays: all phases of a Recipe run, the pre-training of the
    config's defaults included (:attr:`RunConfig.played_episodes`)."""
    return job.config().played_episodes if job.kind == "train" else job.episodes


def job_seconds(job: Job, eps_per_s: dict[tuple[str, str], float]) -> float:
    """The seconds ``job`` takes at the measured rate (100 episodes/s where none is). A
    Recipe run's pre-training is costed at the rate of its adversarial phase, which the
    probe measures: a bound from above for SOM, which pre-trains as NOM."""
    rate = eps_per_s.get((job.game, job.model), 0.0) or 100.0
    return job_episodes(job) / rate + RUN_OVERHEAD_S


def makespan(seconds: list[float], workers: int) -> float:
    """The wall-clock of a queue drained in order by ``workers`` workers, each taking the next
    job as soon as it is free (evaluations wait for their training run; they are short)."""
    free = [0.0] * max(1, workers)
    for s in seconds:
        i = free.index(min(free))
        free[i] += s
    return max(free)


def workers_for(seconds: list[float], hours: float) -> int | None:
    """The fewest workers that drain the queue within ``hours``; None when its longest job
    alone takes longer (no number of workers splits one run)."""
    if max(seconds, default=0.0) > hours * 3600:
        return None
    n = 1
    while makespan(seconds, n) > hours * 3600:
        n += 1
    return n


def describe(
    jobs: list[Job], state: dict[str, str], eps_per_s: dict[tuple[str, str], float]
) -> tuple[str, list[float]]:
    """A plan table (per game and kind: runs, episodes, hours, left) and the seconds of each
    job not yet complete, in queue order."""
    rows: dict[tuple[str, str], list[float]] = {}
    left_s: list[float] = []
    for job in jobs:
        row = rows.setdefault((job.game, job.kind), [0, 0, 0.0, 0])
        seconds = job_seconds(job, eps_per_s)
        row[0] += 1
        row[1] += job_episodes(job)
        row[2] += seconds / 3600
        if state.get(job.key) != "COMPLETE":
            row[3] += 1
            left_s.append(seconds)
    lines = [f"{'game':<8}{'kind':<7}{'runs':>6}{'episodes':>14}{'1-worker h':>12}{'left':>6}"]
    for (game, kind), (n, eps, hours, left) in sorted(rows.items()):
        lines.append(f"{game:<8}{kind:<7}{n:>6}{eps:>14,}{hours:>12.1f}{left:>6}")
    return "\n".join(lines), left_s


@dataclass
class Throughput:
    """What the ETA stands on: episodes per second per (game, model) for one worker, the
    largest share of the CPUs other processes took while probing, the measured slowdown
    of a worker when ``workers`` of them run at once (1.0 = none or not measured), and
    where each rate came from: ``read`` (finished runs), ``probed``, ``short`` (probed with
    fewer batches than :data:`PROBE_BATCHES`, the budget spent) and ``assumed``
    (:data:`REFERENCE_RATES`, no time left to probe)."""

    rates: dict[tuple[str, str], float]
    busy: float = 0.0
    side_by_side: float = 1.0
    read: list[tuple[str, str]] = field(default_factory=list)
    probed: list[tuple[str, str]] = field(default_factory=list)
    short: list[tuple[str, str]] = field(default_factory=list)
    assumed: list[tuple[str, str]] = field(default_factory=list)
    side_by_side_measured: bool = False
    seconds: float = 0.0
    budget_s: float = 0.0

    def notes(self, workers: int) -> list[str]:
        """The lines under the ETA that say what it stands on."""
        from somlab.cpu import BUSY_LIMIT

        if not self.rates:
            return ["(no throughput measured: assuming 100 episodes/s)"]
        lines = [
            f"(rates: {len(self.read)} from finished runs, {len(self.probed)} probed in "
            f"{self.seconds:.0f} s, {len(self.assumed)} assumed)"
        ]
        if self.short:
            lines.append(
                f"the {self.budget_s:.0f} s probe budget left {len(self.short)} probe(s) with "
                f"fewer than {PROBE_BATCHES} timed batches"
            )
        if self.assumed:
            names = ", ".join(f"{g} {m}" for g, m in self.assumed)
            lines.append(
                f"over the {self.budget_s:.0f} s probe budget, not probed: {names}; these take "
                "the overnight run's rates on a 2-core machine (REFERENCE_RATES)"
            )
        if workers > 1 and self.probed:
            if self.side_by_side_measured:
                lines.append(
                    f"({workers} workers side by side measured at {self.side_by_side:.2f}x "
                    "the speed of one)"
                )
            else:
                lines.append(
                    f"({workers} workers side by side not measured (probe budget spent): "
                    "the probed rates are those of one worker alone, so the ETA is short)"
                )
        if self.probed and self.busy > BUSY_LIMIT:
            lines.append(
                f"warning: other processes took {100 * self.busy:.0f}% of the CPUs "
                "while the throughput was measured; the ETA is long by up to that share"
            )
        elif self.probed:
            lines.append(f"(measured with other processes at {100 * self.busy:.0f}% of the CPUs)")
        return lines


PROBE_BUDGET_S = 60.0
"""The throughput probe's time budget (``somlab reproduce --probe-budget``): past it, a
probe stops after its current timed batch, and runs not yet probed take
:data:`REFERENCE_RATES`."""

REFERENCE_RATES: dict[tuple[str, str], float] = {
    ("coin", "ipp"): 901,
    ("coin", "nom"): 923,
    ("coin", "som"): 596,
    ("coin", "spp"): 453,
    ("coin", "tog"): 951,
    ("recipe", "ipp"): 402,
    ("recipe", "nom"): 294,
    ("recipe", "som"): 314,
    ("recipe", "spp"): 198,
    ("recipe", "tog"): 199,
    ("door", "ipp"): 149,
    ("door", "nom"): 253,
    ("door", "som"): 93,
    ("door", "spp"): 117,
    ("door", "tog"): 210,
}
"""Episodes per second of the overnight reproduction's main runs (docs/results/overnight,
its export: each run's median interval rate, the median over a model's runs), two workers
of one thread on a 2-core machine: the rate of a (game, model) the probe had no time for."""


PROBE_BATCHES = 3
"""Timed batches per probed run, after one that warms up; the probe keeps their median, so
that one batch slowed by something else on the machine does not set the rate."""


def probe_config(job: Job) -> RunConfig:
    """``1 + PROBE_BATCHES`` batches of ``job``'s run (Recipe in its adversarial phase, the
    slower one), each logged, so that each batch's time can be read from the log calls."""
    config = job.config()
    batch = config.batch_size
    over = {
        "episodes": (1 + PROBE_BATCHES) * batch,
        "train.recipe_pretrain_episodes": 0,
        "train.recipe_frozen_episodes": 0,
        "train.log_every": batch,
        "train.threads": 0,
    }
    return apply_overrides(config, over)


def probe_rate(
    config: RunConfig, threads: int, retries: int = 1, deadline: float | None = None
) -> tuple[float, float, int]:
    """Episodes per second of ``config``'s batches after the first (which warms up): the
    median batch's, on ``threads`` torch threads; the CPU share other processes took
    meanwhile; and the number of timed batches. A probe during which that share exceeds
    :data:`~somlab.cpu.BUSY_LIMIT` is repeated up to ``retries`` times, keeping the
    fastest. Past ``deadline`` (``time.monotonic()``) a probe stops after its current batch
    once one batch is timed, and is not repeated; 0.0 when none was timed by then."""
    import torch

    from somlab.cpu import BUSY_LIMIT, CpuMonitor
    from somlab.train import Trainer

    threads_before = torch.get_num_threads()
    torch.set_num_threads(threads)
    best, share, timed = 0.0, 1.0, 0
    try:
        for _ in range(1 + retries):
            stamps: list[float] = []
            monitor = CpuMonitor()
            try:
                Trainer(config, log=partial(_stamp, stamps, deadline)).run()
            except _ProbeOver:
                pass
            share = monitor.other_share()
            if len(stamps) >= 2:
                seconds = statistics.median(b - a for a, b in itertools.pairwise(stamps))
                best = max(best, config.batch_size / max(seconds, 1e-9))
                timed = max(timed, len(stamps) - 1)
            over = deadline is not None and time.monotonic() >= deadline
            if share <= BUSY_LIMIT or over:
                break
    finally:
        torch.set_num_threads(threads_before)
    return best, share, timed


class _ProbeOver(Exception):
    """Raised from a probe's log call once its deadline has passed."""


def measure_throughput(
    jobs: list[Job],
    workers: int = 1,
    threads: int = 1,
    read_runs: bool = True,
    budget_s: float = PROBE_BUDGET_S,
) -> Throughput:
    """The rates of every (game, model) of ``jobs``: the median over finished runs of each
    run's rate (:func:`~somlab.tracking.training_rate`; runs at a main run's cost,
    :func:`_costs_as_main_run`) where MLflow has them
    (``read_runs``), else a probe (:func:`probe_rate`)
    on ``threads`` threads. With several workers, the heaviest probed run is also timed
    ``workers`` times at once in as many processes, and the probed rates are scaled by the
    slowdown this shows (workers share memory bandwidth and caches even with a core each).

    The probes share ``budget_s`` seconds: past it, a probe stops after its current batch,
    a (game, model) not probed yet takes :data:`REFERENCE_RATES`, and the side-by-side
    timing is left out; :meth:`Throughput.notes` says so."""
    from somlab import tracking

    begin = time.monotonic()
    deadline = begin + budget_s
    rates: dict[tuple[str, str], float] = {}
    for game in ("coin", "recipe", "door") if read_runs else ():
        frame = tracking.runs_frame(game)
        frame = frame[_costs_as_main_run(frame, game)]
        if not len(frame):
            continue
        keys = [tracking.INTERVAL_RATE_KEY, tracking.WALL_KEY]
        history = tracking.metric_history(list(frame.run_id), keys)
        per_run = {run_id: tracking.training_rate(h) for run_id, h in history.groupby("run_id")}
        frame = frame.assign(rate=frame.run_id.map(per_run)).dropna(subset=["rate"])
        for model, value in frame.groupby("params.model")["rate"]:
            rates[(game, model)] = float(value.median())
    out = Throughput(rates, read=list(rates), budget_s=budget_s)
    probed: dict[tuple[str, str], RunConfig] = {}
    for job in jobs:
        pair = (job.game, job.model)
        if pair in rates or job.kind != "train" or job.config().is_scripted:
            continue
        rate = 0.0
        if time.monotonic() < deadline:
            config = probe_config(job)
            rate, share, timed = probe_rate(config, threads, deadline=deadline)
            if rate > 0:
                probed[pair] = config
                out.probed.append(pair)
                out.busy = max(out.busy, share)
                if timed < PROBE_BATCHES:
                    out.short.append(pair)
        if rate <= 0:
            rate = REFERENCE_RATES.get(pair, 100.0)
            out.assumed.append(pair)
        rates[pair] = rate
    if workers > 1 and probed and deadline - time.monotonic() >= 10:
        import multiprocessing as mp

        heaviest = min(probed, key=lambda pair: rates[pair])
        left = deadline - time.monotonic()
        with mp.get_context("spawn").Pool(workers, initializer=_ignore_sigint) as pool:
            args = [(probed[heaviest], threads, 0, time.monotonic() + left)] * workers
            pending = pool.starmap_async(probe_rate, args)
            try:
                # the pool's processes start (imports) within the budget's slack
                together = pending.get(timeout=left + 30)
            except mp.TimeoutError:
                together = None
        if together and all(r > 0 for r, _, _ in together):
            out.side_by_side = min(1.0, sum(r for r, _, _ in together) / workers / rates[heaviest])
            out.side_by_side_measured = True
            for pair in probed:
                rates[pair] *= out.side_by_side
    out.seconds = time.monotonic() - begin
    return out


def _ignore_sigint() -> None:
    """A probe pool process leaves Ctrl-C to its parent (which ends the pool)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _costs_as_main_run(frame, game: str):
    """Which runs of ``frame`` (:func:`~somlab.tracking.runs_frame` of ``game``) train at a
    main run's cost, so that their rates stand for a (game, model): SGD inference at the
    game's default number of steps (a run without inference logs neither), no Optuna trial,
    no ablation. SOM's cost depends on its steps and method (overnight Coin runs, episodes
    per second: 727-874 at 1 step, 571-681 at 10, SOM-exact 775-794), so a (game, model)
    median over the sweep's and SOM-exact's runs would cost the main runs too low."""
    import pandas as pd

    def column(name: str):
        return frame[name] if name in frame else pd.Series(pd.NA, index=frame.index)

    method = column("params.inference.method").fillna("sgd")
    steps = pd.to_numeric(column("params.inference.num_steps"), errors="coerce").fillna(0)
    steps = steps.where(steps > 0, NUM_STEPS_DEFAULT[game])
    return (
        (method == "sgd")
        & (steps == NUM_STEPS_DEFAULT[game])
        & column("tags.somlab.study").isna()
        & column("tags.somlab.ablation").isna()
    )


def _stamp(
    stamps: list[float], deadline: float | None, metrics: dict[str, float], step: int
) -> None:
    stamps.append(time.perf_counter())
    if deadline is not None and len(stamps) >= 2 and time.monotonic() >= deadline:
        raise _ProbeOver


def figures_home(profile: str) -> str:
    """Where a profile's figures and report go by default: ``$SOMLAB_HOME/figures/<profile>``."""
    from somlab.tracking import project_root

    return str(project_root() / "figures" / profile)


def reproduce(
    profile: str,
    storage_url: str | None = None,
    workers: int = 1,
    dry_run: bool = False,
    figures_dir: str | None = None,
    stop: Any = None,
    games: tuple[str, ...] = (),
    probe_budget_s: float | None = None,
) -> dict[str, Any]:
    """Prints the plan (``games``: only those games' jobs) and ETA and drains the queue
    with ``workers`` processes (0: only queues the jobs, for ``somlab worker`` processes
    started elsewhere). Returns the
    finished runs (``{job key: run id}``), the plan's params and ``figures_dir`` (default
    :func:`figures_home`), from which the CLI draws the figures and the report. Re-running
    continues where it stopped.

    The first screen comes before anything slow: the plan, where the figures go and the
    MLflow UI's address, what a restart continues, then the throughput probe, bounded by
    ``probe_budget_s`` (default :data:`PROBE_BUDGET_S`), and the ETA. A signal (``stop``,
    set by the CLI's handler) stops every worker after its current batch and raises
    :class:`~somlab.stop.Stopped`, whose message says what was saved."""
    from somlab import tracking
    from somlab.stop import Stopped, StopRequest

    stop = stop if stop is not None else StopRequest()
    storage_url = storage_url or queue.default_storage()
    figures_dir = figures_dir or figures_home(profile)
    jobs = plan(profile, games)
    part = f" of {', '.join(games)}" if games else ""
    trains = sum(j.kind == "train" for j in jobs)
    say(
        f"profile {profile}: {len(jobs)} runs{part} ({trains} training, "
        f"{len(jobs) - trains} evaluations); queue {_shown(storage_url)}"
    )
    say(f"figures and REPORT.md: {figures_dir}")
    say(f"watch: MLflow UI at {ui_hint()}")
    try:
        if dry_run:  # reads the queue and the store where they exist; writes nothing
            study, state = None, _queue_state(storage_url, profile, jobs)
        else:
            study = _job_study(queue.open_storage(storage_url), profile)
            state = sync_queue(study, jobs)
        # a store that does not exist yet holds no run to continue: creating it (MLflow's
        # migrations, 10 s and more on a busy machine) waits until after the probe
        fractions: dict[str, float] = {}
        if _store_exists():
            tracking.setup()  # MLflow's searches read this store, whatever the cwd
            fractions = _resumed(profile, jobs, state)
        say(continues_line(jobs, state, fractions))
        threads = DEFAULT_THREADS  # what each worker process runs on, and the probe with it
        if profile == "smoke":
            measured = Throughput({})
        else:
            budget = PROBE_BUDGET_S if probe_budget_s is None else probe_budget_s
            say(f"measuring throughput (up to {budget:.0f} s)...")
            measured = measure_throughput(
                jobs, workers, threads, read_runs=_store_exists(), budget_s=budget
            )
    except KeyboardInterrupt:
        if dry_run:
            raise Stopped("stopped: a dry run writes nothing, and nothing was written") from None
        raise Stopped(
            "stopped before any run started; the queue is saved, the same command starts it"
        ) from None
    table, _ = describe(jobs, state, measured.rates)
    seconds = {j.key: job_seconds(j, measured.rates) for j in jobs}
    complete = {k for k, v in state.items() if v == "COMPLETE"}
    remaining = remaining_seconds([j.key for j in jobs], complete, fractions, seconds)
    say(table)
    eta = makespan(remaining, workers)
    say(
        f"ETA on this machine: {eta / 3600:.1f} h with {max(1, workers)} worker(s) of {threads} "
        f"thread(s) ({sum(remaining) / 3600:.1f} worker-hours left); the progress bar "
        "counts it down as runs finish and log their episodes"
    )
    needed = workers_for(remaining, 24)
    if needed is None:
        say(
            f"  to finish in 24 h: not with workers like these; its longest run alone takes "
            f"{max(remaining) / 3600:.1f} h (a faster worker, e.g. more threads or a GPU, is "
            "needed)"
        )
    else:
        say(f"  to finish in 24 h: {needed} such workers")
    for line in measured.notes(workers):
        say(f"  {line}")
    if dry_run:
        return {"jobs": len(jobs), "left": len(remaining), "eta_s": eta, "busy": measured.busy}
    try:
        tracking.setup()  # after the first screen: a new store's migrations take seconds
    except KeyboardInterrupt:
        raise Stopped(
            "stopped before any run started; the queue is saved, the same command starts it"
        ) from None
    if workers == 0:
        say(
            f"queued; start workers with: somlab worker --profile {profile} --storage "
            f"{storage_url} (then run this command again for the figures)"
        )
        return {"jobs": len(jobs), "left": len(remaining), "eta_s": eta, "queued": True}
    since_ms = int(time.time() * 1000)
    if workers == 1:
        try:
            work(profile, storage_url, stop=stop)
        except KeyboardInterrupt:
            raise Stopped(stopped_line(profile, jobs, study, since_ms)) from None
    else:
        procs: list = []  # a worker started before an interrupt here dies with this process
        try:
            with stop.watching():  # the CLI's handler asks (once) instead of interrupting
                procs = _start_workers(profile, storage_url, threads, workers)
                _watch(study, jobs, procs, seconds, profile, workers, stop)
        except KeyboardInterrupt:  # a second signal: the workers stop now
            _signal_workers(procs)
            for p in procs:
                p.join()
        if stop.is_set() or any(p.exitcode == STOPPED_EXIT for p in procs):
            raise Stopped(stopped_line(profile, jobs, study, since_ms))
        failed = [p.exitcode for p in procs if p.exitcode]
        if failed:
            raise RuntimeError(f"{len(failed)} worker(s) failed; re-run to retry their jobs")
    done = finished_run_ids(study, jobs)
    missing = [j.key for j in jobs if j.key not in done]
    if missing:
        raise RuntimeError(
            f"{len(missing)} jobs did not finish (first: {missing[0]}); "
            "re-run the same command to continue"
        )
    return {
        "jobs": len(jobs),
        "runs": done,
        "plan": plan_params(profile, jobs),
        "figures_dir": figures_dir,
    }


def say(line: str) -> None:
    """A line of the first screen, shown at once (stdout may be a pipe)."""
    print(line, flush=True)


def _shown(url: str) -> str:
    """A storage or store address as a message shows it: without its query string (a
    busy timeout, a password option), which is how somlab opens it, not where it is."""
    return url.split("?", 1)[0]


def ui_hint() -> str:
    """The MLflow UI's address for this project's runs, and the command that serves it.
    ``make ui`` reads the store from ``SOMLAB_HOME`` (or ``MLFLOW_TRACKING_URI``), so the
    command names this one."""
    from somlab import tracking

    view = "/#/experiments?workflowType=machine_learning"
    uri = tracking.tracking_uri()
    if uri.startswith(("http://", "https://")):
        return f"{uri.rstrip('/')}{view} (the tracking server's own UI)"
    default = f"sqlite:///{tracking.project_root() / 'mlflow.db'}"
    if _shown(uri) == default:
        command = f"SOMLAB_HOME={tracking.project_root()} make ui"
    else:
        command = f"MLFLOW_TRACKING_URI={_shown(uri)} make ui"
    return f"http://127.0.0.1:5000{view} once `{command}` runs (in somlab's folder)"


def _resumed(profile: str, jobs: list[Job], state: dict[str, str]) -> dict[str, float]:
    """The unfinished jobs of ``jobs`` that continue from a checkpoint (their latest run
    is KILLED, or RUNNING), with the share of their episodes played
    (:func:`running_fractions`)."""
    return {
        key: f
        for key, f in running_fractions(profile, jobs).items()
        if state.get(key) != "COMPLETE"
    }


def continues_line(jobs: list[Job], state: dict[str, str], resumed: dict[str, float]) -> str:
    """What this sitting continues: "9 finished, 2 resumed from their checkpoints, 78 to
    go" (a first sitting: "nothing run yet, 89 to go")."""
    finished = sum(state.get(j.key) == "COMPLETE" for j in jobs)
    fresh = len(jobs) - finished - len(resumed)
    if not finished and not resumed:
        return f"nothing run yet: {fresh} to go"
    return f"{finished} finished, {len(resumed)} resumed from their checkpoints, {fresh} to go"


def remaining_seconds(
    keys: list[str],
    finished: Any,
    fractions: dict[str, float],
    seconds: dict[str, float],
) -> list[float]:
    """The seconds each job of ``keys`` (in queue order) not in ``finished`` still takes:
    its ``seconds`` (:func:`job_seconds`), a resumed one only the share of its episodes it
    has left. The first screen's ETA and the progress bar's both come from here
    (:func:`makespan`), so they agree."""
    return [(1.0 - fractions.get(k, 0.0)) * seconds[k] for k in keys if k not in finished]


def _start_workers(profile: str, storage_url: str, threads: int, workers: int) -> list:
    """``workers`` processes of :func:`_worker_process`, started with SIGINT ignored (the
    ignored disposition survives the spawn) so that a terminal's Ctrl-C reaches only this
    process, which stops them (:func:`_signal_workers`)."""
    import multiprocessing as mp
    import signal

    ctx = mp.get_context("spawn")
    procs = [
        ctx.Process(target=_worker_process, args=(profile, storage_url, threads))
        for _ in range(workers)
    ]
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        for p in procs:
            p.start()
    finally:
        signal.signal(signal.SIGINT, previous)
    return procs


def _signal_workers(procs) -> None:
    """One SIGTERM to each live worker: the first stops it after its current batch, a
    second at once (:func:`_worker_process`)."""
    import signal

    for p in procs:
        if p.is_alive():
            try:
                os.kill(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass


def stopped_line(profile: str, jobs: list[Job], study: Any, since_ms: int) -> str:
    """The one line a stopped sitting ends with: the runs it checkpointed (KILLED since
    ``since_ms`` with the episodes of their checkpoint), how many are finished, how to
    continue."""
    import mlflow

    from somlab import tracking

    planned = {j.key: job_episodes(j) for j in jobs}
    saved = []
    try:
        runs = mlflow.search_runs(
            search_all_experiments=True,
            filter_string=(
                f"attributes.status = 'KILLED' and tags.`somlab.profile` = '{profile}' "
                f"and attributes.end_time >= {since_ms}"
            ),
            output_format="list",
        )
        for run in sorted(runs, key=lambda r: r.data.tags.get("somlab.job", "")):
            key = run.data.tags.get("somlab.job", run.info.run_id)
            try:
                state = tracking.load_checkpoint(run.info.run_id)[1]
            except tracking.RunNotFound:
                continue
            played = sum(state["episodes_done"].values())
            saved.append(f"{key} at {played:,} of {planned.get(key, 0):,} episodes")
    except Exception as err:  # the line is no reason for a traceback
        saved.append(f"(cannot read the runs: {tracking.first_line(err)})")
    finished = len([k for k in finished_run_ids(study, jobs) if k in planned]) if study else 0
    what = f"checkpointed {', '.join(saved)}" if saved else "no run was training"
    return f"stopped: {what}; {finished} of {len(jobs)} runs finished. The same command continues"


def _queue_state(storage_url: str, profile: str, jobs: list[Job] = ()) -> dict[str, str]:
    """``{job key: state}`` of an existing queue, without creating or changing one; a job
    of ``jobs`` complete at a smaller budget than its own (to be extended) is not COMPLETE."""
    import optuna
    from optuna.trial import TrialState

    if "://" not in storage_url and not os.path.exists(storage_url):
        return {}
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        study = optuna.load_study(
            study_name=f"reproduce-{profile}", storage=queue.open_storage(storage_url)
        )
    except KeyError:
        return {}
    planned = {j.key: j for j in jobs}
    state: dict[str, str] = {}
    for t in study.get_trials(deepcopy=False):
        key = t.user_attrs.get(JOB)
        if key is None or state.get(key) == "COMPLETE" or t.state == TrialState.FAIL:
            continue
        if t.state == TrialState.COMPLETE and _short(t, planned):
            continue
        state[key] = t.state.name
    return state


def _store_exists() -> bool:
    """Whether the MLflow store can be read without creating it (a local SQLite file that
    is not there yet holds no runs)."""
    from somlab import tracking

    uri = tracking.tracking_uri()
    if uri.startswith("sqlite:///"):
        return os.path.exists(uri.removeprefix("sqlite:///").split("?", 1)[0])
    return True


def plan_params(profile: str, jobs: list[Job]) -> dict[str, Any]:
    """The plan as the report run's params: the profile's seeds, budgets and run count."""
    prof = PROFILES[profile]
    return {
        "profile": profile,
        "runs": len(jobs),
        "episodes": sum(job_episodes(j) for j in jobs if j.kind == "train"),
        "eval_episodes": prof.eval_episodes,
        "yardstick_episodes": prof.yardstick_episodes,
        **{f"seeds.{g}": prof.seeds_of(g) for g in ("coin", "recipe", "door")},
        **{f"episodes.{g}": n for g, n in prof.episodes.items()},
        **{f"ninf_seeds.{g}": prof.ninf_seeds_of(g) for g in ("coin", "recipe", "door")},
        "ablation_seeds": prof.ablation_seeds,
    }


def played_episodes(run_id: str) -> int:
    """The episodes a training run has played, from its logged points: those of Recipe's
    pre-training (logged under ``pretrain/``) and those of the phases after it (whose steps
    go on from the frozen phase's)."""
    from mlflow.tracking import MlflowClient

    from somlab import tracking

    client = MlflowClient()
    return sum(
        max((m.step for m in client.get_metric_history(run_id, key)), default=0)
        for key in (f"pretrain/{tracking.WALL_KEY}", tracking.WALL_KEY)
    )


def running_fractions(profile: str, jobs: list[Job]) -> dict[str, float]:
    """For each training job of ``jobs`` whose latest run of ``profile`` is unfinished
    (RUNNING, or KILLED and to be continued) or finished short of the job's budget (to be
    extended), the fraction of its episodes played so far (at most 1). Only the latest run
    of a job counts: one started again from nothing leaves its earlier run behind, and the
    new one's episodes are what the job has."""
    import mlflow

    from somlab import tracking

    planned = {j.key: job_episodes(j) for j in jobs if j.kind == "train"}
    latest: dict[str, Any] = {}
    for status in ("RUNNING", "KILLED", "FINISHED"):  # MLflow's search: IN only for run_id
        runs = mlflow.search_runs(
            search_all_experiments=True,
            filter_string=f"attributes.status = '{status}' and tags.`somlab.profile` = '{profile}'",
            output_format="list",
        )
        for run in runs:
            key = run.data.tags.get("somlab.job")
            if key in planned and (
                key not in latest or run.info.start_time > latest[key].info.start_time
            ):
                latest[key] = run
    budgets = {j.key: j.episodes for j in jobs if j.kind == "train"}
    return {
        key: min(1.0, played_episodes(run.info.run_id) / max(1, planned[key]))
        for key, run in latest.items()
        # a finished run counts only when it is to be extended (trained to a smaller budget)
        if run.info.status != "FINISHED" or tracking.run_budget(run) < budgets[key]
    }


def _watch(
    study,
    jobs: list[Job],
    procs,
    seconds: dict[str, float],
    profile: str,
    workers: int = 1,
    stop: Any = None,
) -> None:
    """A progress bar in worker-hours of the ETA, the number of finished runs beside it,
    and the ETA left: :func:`makespan` of :func:`remaining_seconds` on ``workers``, the
    first screen's ETA counted down (a finished job leaves it, an unfinished one by the
    share of its episodes it has logged, read once a minute); so a sitting that continues
    checkpointed runs does not count, as done in it, the hours they had played before.
    Once ``stop`` is set (the CLI's handler) each worker gets one SIGTERM
    (:func:`_signal_workers`); the bar ends when every worker has exited."""
    from tqdm.auto import tqdm

    from somlab.tracking import first_line

    fractions: dict[str, float] = {}
    polled = 0.0
    warned = False
    forwarded = False
    order = [j.key for j in jobs]

    def done() -> tuple[float, int, float]:
        nonlocal fractions, polled, warned
        finished = finished_run_ids(study, jobs)
        if time.monotonic() - polled >= 60:
            polled = time.monotonic()
            try:
                fractions = running_fractions(profile, jobs)
            except Exception as err:  # the bar is no reason to stop the queue's workers
                if not warned:
                    tqdm.write(f"progress: cannot read the runs' episodes ({first_line(err)})")
                    warned = True
        hours = sum(seconds.get(k, 0.0) for k in finished) / 3600
        hours += (
            sum(f * seconds.get(k, 0.0) for k, f in fractions.items() if k not in finished) / 3600
        )
        left = remaining_seconds(order, finished, fractions, seconds)
        return hours, len(finished), makespan(left, workers)

    def show(bar) -> None:
        hours, runs, eta_s = done()
        bar.update(max(0.0, hours - bar.n))
        bar.set_postfix_str(f"{runs}/{len(jobs)} runs, ETA {eta_s / 3600:.1f} h")

    start, _, _ = done()
    total = sum(seconds.values()) / 3600
    # The time left is the plan's (the first screen's ETA, counted down), not tqdm's
    # extrapolation of the sitting's mean rate, which jumps with each finished job (hours at
    # once, after minutes of none) and disagreed with the first screen.
    fmt = "{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} worker-h [{elapsed}{postfix}]"
    with tqdm(
        total=total,
        initial=start,
        desc="protocol",
        bar_format=fmt,
        dynamic_ncols=True,
        smoothing=0,
    ) as bar:
        last = 0.0
        while any(p.is_alive() for p in procs):
            if stop is not None and stop.is_set() and not forwarded:
                forwarded = True
                _signal_workers(procs)
            if time.monotonic() - last >= 5:
                last = time.monotonic()
                show(bar)
            time.sleep(0.2)
        for p in procs:
            p.join()
        polled = 0.0
        show(bar)
