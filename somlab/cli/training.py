"""``somlab train``: a run's config from the options, a fresh run, or a run continued.

``--game``/``--model`` or a study trial's config (``--from-trial``), then ``--set`` and
``--device``; ``--resume RUN_ID`` continues a killed run, or extends a finished one to a
larger ``--episodes``, in the same MLflow run. Everything that can be refused is refused
before the store is opened or a run is made.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from somlab.cli.common import Progress, check_storage, fail, set_option, verb
from somlab.config import ConfigError, RunConfig, apply_overrides
from somlab.outbox import ServerAway
from somlab.stop import Stopped

DEFAULT_EPISODES = 100_000
RESUME_CONFLICTS = ("game", "model", "opponent", "device", "set", "from_trial", "storage")
"""``train`` options that make no sense with ``--resume`` (the run keeps its config)."""


def build_config(args: argparse.Namespace) -> RunConfig:
    """The run's config from ``train``'s options: ``--game``/``--model`` or a study trial's
    config (``--from-trial``, where ``--seed`` and ``--episodes`` override the trial's),
    then ``--set`` and ``--device`` overrides."""
    overrides = list(args.set or [])
    try:
        if args.from_trial:
            if args.game or args.model or args.opponent:
                fail(
                    "--from-trial takes the trial's game and models; drop --game/--model/"
                    "--opponent (change fields with --set)"
                )
            config = _trial_config(args.from_trial, args.storage)
            top = {"seed": args.seed, "episodes": args.episodes}
            overrides[:0] = [f"{k}={v}" for k, v in top.items() if v is not None]
        else:
            if args.storage is not None:
                fail("--storage is only used with --from-trial")
            if not args.game or not args.model:
                fail("--game and --model are required (or --from-trial STUDY:N)")
            config = RunConfig(
                game=args.game,
                model=args.model,
                opponent=args.opponent or "",
                seed=0 if args.seed is None else args.seed,
                episodes=DEFAULT_EPISODES if args.episodes is None else args.episodes,
            )
        if args.device:
            overrides.append(f"train.device={args.device}")
        config = apply_overrides(config, overrides)
    except ConfigError as err:
        fail(str(err))
    if config.train.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            fail("--device cuda was given but torch sees no CUDA device; use --device cpu")
    from somlab.memory import check_fits

    try:
        check_fits(config)  # before the store is opened: nothing is written
    except ConfigError as err:
        fail(str(err))
    return config


def _trial_config(spec: str, storage: str | None) -> RunConfig:
    """The config trial ``STUDY:N`` ran with (one-line errors for a bad spec or storage)."""
    from somlab.study import config_from_trial

    check_storage(storage)
    try:
        return config_from_trial(spec, storage)
    except ValueError as err:  # includes ConfigError: a trial config this version refuses
        fail(str(err))
    except Exception as err:  # a storage Optuna cannot read (locked, not a journal, down)
        from somlab.queue import default_storage
        from somlab.tracking import first_line

        where = storage or default_storage()
        fail(f"cannot read the Optuna storage {where!r}: {first_line(err)}")


def cmd_train(args: argparse.Namespace) -> int:
    """Train SOM, TOG, NOM, IPP or SPP on Coin, Recipe or Door (or play a scripted reference
    player), logging the run to MLflow. Prints the run id at the end."""
    from somlab import tracking
    from somlab.runs import train_run

    resume = None
    if args.resume:
        config, resume = _resumable(args)
    else:
        config = build_config(args)
        try:
            tracking.setup()
        except tracking.StoreError as err:
            fail(str(err))
    print(config.to_json())
    started: list[str] = []
    try:
        with Progress(config.run_name) as bar:
            run_id, metrics = train_run(
                config, progress=bar, resume=resume, on_start=started.append, stop=args.stop
            )
    except ConfigError as err:  # found before the run was created or resumed
        fail(str(err))
    except Stopped:
        raise
    except KeyboardInterrupt:  # train_run has checkpointed and ended the run it made
        raise Stopped(_train_stopped(config, started[0] if started else None, resume)) from None
    except FloatingPointError as err:
        print(
            f"somlab: run {started[0]} failed: {err}; its last good checkpoint is kept "
            f"(somlab train --resume {started[0]})",
            file=sys.stderr,
        )
        return 1
    except ServerAway as err:
        print(f"somlab: {err}", file=sys.stderr)
        return 1
    except tracking.DiskFull as err:
        print(f"somlab: run {started[0]} failed: {err}", file=sys.stderr)
        return 1
    summary = ", ".join(f"{k}={v:.3f}" for k, v in metrics.items() if not k.startswith("perf"))
    print(f"final: {summary}")
    print(f"run id: {run_id}")
    return 0


def _train_stopped(config: RunConfig, run_id: str | None, resume: tuple[str, Any] | None) -> str:
    """The line a stopped ``train`` ends with: what it saved and how to go on."""
    if run_id is None and resume is not None:
        return (
            f"stopped before run {resume[0]} was continued; it is as it was "
            f"(somlab train --resume {resume[0]})"
        )
    if run_id is None:
        return "stopped before the run was made: nothing was trained or checkpointed"
    if config.is_scripted:
        return f"stopped: run {run_id} (a scripted player, no checkpoint) was marked KILLED"
    return (
        f"stopped: run {run_id} was checkpointed and marked KILLED "
        f"(somlab train --resume {run_id} continues it)"
    )


def _resumable(args: argparse.Namespace) -> tuple[RunConfig, tuple[str, dict[str, Any]]]:
    """The config and checkpoint of ``--resume RUN_ID``, if that run may be continued: not
    still running in a live process (two writers would corrupt it), and either unfinished
    or finished and extended (``--episodes N`` above its budget: the same run trains on
    from its last checkpoint to N, as if it had been given N from the start)."""
    import dataclasses

    from somlab import tracking

    given = [f"--{k.replace('_', '-')}" for k in RESUME_CONFLICTS if getattr(args, k)]
    given += ["--seed"] if args.seed is not None else []
    if given:
        fail(f"--resume continues a run with its own config; drop {' '.join(given)}")
    run_id = args.resume
    try:
        config, state = tracking.load_checkpoint(run_id)
        run = tracking.get_run(run_id)
    except (tracking.RunNotFound, tracking.StoreError) as err:
        fail(str(err))
    budget = tracking.run_budget(run)
    liveness = tracking.run_liveness(run)
    if liveness == "alive":
        fail(
            f"run {run_id} is still running ({tracking.owner_description(run)}); stop that "
            "process first (SIGTERM checkpoints it), then resume (a run on another host "
            f"counts as stale {tracking.STALE_AFTER_S / 60:.0f} min after its last heartbeat)"
        )
    if args.episodes is not None:
        if args.episodes < budget:
            fail(
                f"--episodes {args.episodes:,} is below run {run_id}'s budget of {budget:,}; "
                "a run can be extended, not cut"
            )
        try:  # the new config validates itself (RunConfig.__post_init__)
            config = dataclasses.replace(config, episodes=args.episodes)
        except ConfigError as err:
            fail(str(err))
    if liveness == "finished" and config.episodes <= budget:
        fail(
            f"run {run_id} has already finished its {budget:,} episodes; nothing to resume "
            f"(--episodes N above that extends it)"
        )
    return config, (run_id, state)


def add_parser(sub: Any) -> None:
    """The ``train`` verb."""
    t = verb(sub, cmd_train, "train a model (or play a scripted player) on a game")
    t.add_argument(
        "--game", default="", help="coin, recipe or door (required unless --resume or --from-trial)"
    )
    t.add_argument(
        "--model",
        default="",
        help="som, tog, nom, ipp, spp, or a scripted player: random, greedy-own, "
        "greedy-both (coin, door), greedy-all (coin)",
    )
    t.add_argument(
        "--opponent",
        default="",
        help="Recipe only: the model in the other slot (default: the same model)",
    )
    t.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    t.add_argument(
        "--episodes",
        type=int,
        default=None,
        help=f"training episodes (Recipe: after pre-training; default {DEFAULT_EPISODES})",
    )
    t.add_argument("--device", default="", help="cpu (default) or cuda")
    set_option(t, "override a config field, e.g. --set train.lr=3e-4 --set inference.num_steps=5")
    t.add_argument(
        "--from-trial",
        default="",
        metavar="STUDY:N",
        help="re-run the config of trial N of an Optuna study (see somlab study)",
    )
    t.add_argument(
        "--storage",
        default=None,
        help="Optuna storage for --from-trial (default $SOMLAB_HOME/optuna.journal)",
    )
    t.add_argument(
        "--resume",
        default="",
        metavar="RUN_ID",
        help="continue an unfinished (killed or crashed) run from its checkpoint, in the same "
        "MLflow run; with --episodes N above its budget, extend a finished or unfinished run "
        "to N (the same numbers as a run trained to N from the start)",
    )
