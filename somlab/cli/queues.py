"""``somlab reproduce``, ``study`` and ``worker``: runs on the queue, and draining it.

``reproduce`` queues the paper's protocol and ``study`` an Optuna study's trials, each run
by ``--workers`` processes here (0: only queued); ``worker`` drains either queue, on this
machine or any other that reaches the storage and the tracking server.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from somlab.cli.common import (
    check_storage,
    fail,
    heartbeat_options,
    queue_options,
    set_option,
    verb,
)
from somlab.config import DEFAULT_THREADS, GAME_NAMES, ConfigError
from somlab.outbox import ServerAway


def cmd_reproduce(args: argparse.Namespace) -> int:
    """Run every run of the paper's protocol (all games, models, Recipe pairings, the Door pool,
    seeds, evaluations, the inference-steps sweep) from a queue held in Optuna's storage, then
    draw the figures and write REPORT.md. Prints the plan and an ETA first; re-running skips
    finished runs."""
    from somlab import reproduce

    if args.profile not in reproduce.PROFILES:
        fail(f"unknown profile {args.profile!r}; choose one of {', '.join(reproduce.PROFILES)}")
    if args.workers < 0:
        fail(f"--workers must be >= 0, got {args.workers}")
    if args.probe_budget is not None and args.probe_budget < 0:
        fail(f"--probe-budget must be >= 0 seconds, got {args.probe_budget}")
    games = tuple(g for g in args.games.split(",") if g)
    unknown = [g for g in games if g not in GAME_NAMES]
    if unknown:
        fail(f"unknown game {unknown[0]!r} in --games; choose from {', '.join(GAME_NAMES)}")
    check_storage(args.storage)
    out = reproduce.reproduce(
        args.profile,
        args.storage,
        args.workers,
        args.dry_run,
        args.figures_dir,
        args.stop,
        games,
        args.probe_budget,
    )
    if not args.dry_run and not out.get("queued"):
        import analysis

        reproduction = analysis.Reproduction(args.profile, out["plan"], list(out["runs"].values()))
        analysis.draw_all(out["figures_dir"], reproduction=reproduction)
        print(f"{len(out['runs'])} runs finished; figures and REPORT.md in {out['figures_dir']}/")
    return 0


def cmd_study(args: argparse.Namespace) -> int:
    """Run (or continue) an Optuna study from studies/: inference (SOM inference lr, steps,
    temperature), ninf (grid over 1, 5, 10, 20 inference steps), a2c (lr, batch size, entropy).
    Each trial is an MLflow run nested under the study's parent run."""
    from studies import NAMES

    if args.name not in NAMES:
        fail(f"unknown study {args.name!r}; choose one of {', '.join(NAMES)}")
    if args.trials < 1 or args.workers < 0:
        fail("--trials must be >= 1 and --workers >= 0")
    if args.episodes is not None and args.episodes < 1:
        fail(f"--episodes must be >= 1, got {args.episodes}")
    if args.heartbeat < 1 or args.grace <= args.heartbeat:
        fail(f"need 1 <= --heartbeat < --grace, got {args.heartbeat} and {args.grace}")
    check_storage(args.storage)
    from somlab.study import run_study

    try:
        study = run_study(
            args.name,
            args.trials,
            args.workers,
            args.storage,
            args.study_name,
            args.game or None,
            args.model or None,
            args.episodes,
            overrides=args.set,
            heartbeat_interval=args.heartbeat,
            grace_period=args.grace,
            stop=args.stop,
        )
    except ConfigError as err:
        fail(str(err))
    finished = [t for t in study.get_trials(deepcopy=False) if t.value is not None]
    print(f"study {study.study_name}: {len(study.trials)} trials, {len(finished)} with a value")
    if finished:
        best = study.best_trial
        print(f"best trial {best.number}: {best.value:.4f} with {best.params}")
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    """Take queued runs from a study (somlab study NAME --workers 0) or a reproduce profile
    (somlab reproduce --workers 0) and run them until the queue is empty; exits 0. Run any
    number of workers, on any machines that reach the storage and the MLflow tracking server
    (MLFLOW_TRACKING_URI=http://HOST:PORT); a run whose worker died is retried by another from
    its last checkpoint."""
    if (args.study is None) == (args.profile is None):
        fail("give one queue to work on: --study NAME or --profile NAME")
    if args.heartbeat < 1 or args.grace <= args.heartbeat:
        fail(f"need 1 <= --heartbeat < --grace, got {args.heartbeat} and {args.grace}")
    if args.threads is not None and args.threads < 0:
        fail(f"--threads must be >= 0, got {args.threads}")
    from somlab import reproduce

    if args.profile is not None and args.profile not in reproduce.PROFILES:
        fail(f"unknown profile {args.profile!r}; choose one of {', '.join(reproduce.PROFILES)}")
    check_storage(args.storage)
    from somlab.queue import default_storage

    storage = args.storage or default_storage()
    if "://" not in storage and not os.path.exists(storage):
        fail(f"no queue at {storage}: queue runs first (somlab study/reproduce --workers 0)")
    beat = {"heartbeat_interval": args.heartbeat, "grace_period": args.grace, "stop": args.stop}
    try:
        return _work(args, storage, beat)
    except ServerAway as err:  # its ticket is queued again, for this worker or another
        print(f"somlab: {err}", file=sys.stderr)
        return 1


def _work(args: argparse.Namespace, storage: str, beat: dict[str, Any]) -> int:
    from somlab import reproduce

    if args.profile is not None:
        ran = reproduce.work(args.profile, storage, args.threads, **beat)
        print(f"worker: {ran} jobs of profile {args.profile} run; its queue is empty")
        return 0
    import optuna

    from somlab.queue import open_storage
    from somlab.study import work

    try:
        optuna.load_study(study_name=args.study, storage=open_storage(storage))
    except KeyError:
        fail(f"no study named {args.study!r} in {storage} (queue it with somlab study)")
    ran = work(args.study, storage, args.threads, **beat)
    print(f"worker: {ran} trials of study {args.study} run; its queue is empty")
    return 0


def add_parsers(sub: Any) -> None:
    """The ``reproduce``, ``study`` and ``worker`` verbs."""
    r = verb(sub, cmd_reproduce, "run the paper's whole protocol, then figures+report")
    r.add_argument(
        "--profile",
        default="overnight",
        help="overnight (default: 12-14 h on 2 cores with --workers 2), paper (the paper's "
        "scale: 5 seeds, cluster-sized), quick (~1 h) or smoke (minutes, for tests)",
    )
    queue_options(r, "jobs")
    r.add_argument("--dry-run", action="store_true", help="print the plan and ETA, run nothing")
    r.add_argument(
        "--games",
        default="",
        metavar="G,G",
        help="only these games' runs (comma-separated, e.g. recipe,door): a part of the "
        "protocol, whose figures and report say what they miss (default: all three)",
    )
    r.add_argument(
        "--out",
        "--figures-dir",
        dest="figures_dir",
        default=None,
        help="where figures and REPORT.md go (default $SOMLAB_HOME/figures/<profile>)",
    )
    r.add_argument(
        "--probe-budget",
        type=float,
        default=None,
        metavar="S",
        help="seconds the throughput probe may take in all (default 60); models it has no "
        "time for take the overnight run's rates, and the ETA says so",
    )

    st = verb(sub, cmd_study, "run an Optuna study of studies/ (each trial a run)")
    st.add_argument("name", help="inference, ninf or a2c")
    st.add_argument("--trials", type=int, default=8, help="trials to add (default 8)")
    queue_options(st, "trials")
    st.add_argument("--study-name", default=None, help="default: the study module's name")
    st.add_argument("--game", default="", help="override the study's game")
    st.add_argument("--model", default="", help="override the study's model")
    st.add_argument("--episodes", type=int, default=None, help="episodes per trial")
    set_option(st, "override a config field of every trial")
    heartbeat_options(st)

    w = verb(sub, cmd_worker, "drain a queue (a study or a reproduce profile), then exit")
    queue_of = w.add_mutually_exclusive_group()
    queue_of.add_argument("--study", default=None, metavar="NAME", help="a study's name")
    queue_of.add_argument("--profile", default=None, metavar="NAME", help="a reproduce profile")
    queue_options(w, "")
    w.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads of every run it trains (default: each run's train.threads, "
        f"{DEFAULT_THREADS} unless set, what holds up beside other work, docs/PERFORMANCE.md; "
        "0: torch's own choice, every core)",
    )
    heartbeat_options(w)
