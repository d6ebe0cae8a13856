"""``somlab`` command line: train, eval (studies and figures build on these).

Bad input — an unknown game, model or field, a value out of range, a run id that does not
exist — prints one line and exits with status 2 before any MLflow run is created.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from somlab.config import ConfigError, RunConfig, apply_overrides

EXIT_USAGE = 2


def _fail(message: str) -> None:
    print(f"somlab: error: {message}", file=sys.stderr)
    raise SystemExit(EXIT_USAGE)


def build_config(args: argparse.Namespace) -> RunConfig:
    try:
        if getattr(args, "from_trial", None):
            from somlab.study import config_from_trial

            try:
                config = config_from_trial(args.from_trial, args.storage)
            except ValueError as err:
                _fail(str(err))
        else:
            if not args.game or not args.model:
                _fail("--game and --model are required (or --from-trial STUDY:N)")
            config = RunConfig(
                game=args.game,
                model=args.model,
                opponent=args.opponent or "",
                seed=args.seed,
                episodes=args.episodes,
            )
        overrides = list(args.set or [])
        if args.device:
            overrides.append(f"train.device={args.device}")
        config = apply_overrides(config, overrides)
    except ConfigError as err:
        _fail(str(err))
    if config.train.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            _fail("--device cuda was given but torch sees no CUDA device; use --device cpu")
    return config


def _progress(total: int, desc: str):
    from tqdm.auto import tqdm

    return tqdm(
        total=total, desc=desc, unit="ep", unit_scale=True, dynamic_ncols=True, disable=None
    )


def cmd_train(args: argparse.Namespace) -> int:
    from somlab.runs import train_run

    resume = None
    if args.resume:
        from somlab import tracking

        try:
            config, state = tracking.load_checkpoint(args.resume)
        except tracking.RunNotFound as err:
            _fail(str(err))
        if tracking.get_run(args.resume).info.status == "FINISHED":
            _fail(f"run {args.resume} has already finished; nothing to resume")
        resume = (args.resume, state)
    else:
        config = build_config(args)
    print(config.to_json())
    with _progress(config.episodes, config.run_name) as bar:
        run_id, metrics = train_run(config, progress=bar, resume=resume)
    summary = ", ".join(f"{k}={v:.3f}" for k, v in metrics.items() if not k.startswith("perf"))
    print(f"final: {summary}")
    print(f"run id: {run_id}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from somlab import tracking
    from somlab.runs import eval_run

    if args.episodes < 1:
        _fail(f"--episodes must be >= 1, got {args.episodes}")
    try:
        tracking.load_run(args.run_id)  # checked before any run is created
    except tracking.RunNotFound as err:
        _fail(str(err))
    with _progress(args.episodes, f"eval {args.run_id[:8]}") as bar:
        run_id, metrics = eval_run(args.run_id, args.episodes, args.seed, progress=bar)
    for k, v in metrics.items():
        print(f"{k}: {v:.4f}")
    print(f"run id: {run_id}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from somlab import reproduce

    if args.profile not in reproduce.PROFILES:
        _fail(f"unknown profile {args.profile!r}; choose one of {', '.join(reproduce.PROFILES)}")
    if args.workers < 1:
        _fail(f"--workers must be >= 1, got {args.workers}")
    _check_storage(args.storage)
    out = reproduce.reproduce(
        args.profile, args.storage, args.workers, args.dry_run, args.figures_dir
    )
    if not args.dry_run:
        print(f"{len(out['runs'])} runs finished; figures and REPORT.md in {args.figures_dir}/")
    return 0


def cmd_study(args: argparse.Namespace) -> int:
    from studies import NAMES

    if args.name not in NAMES:
        _fail(f"unknown study {args.name!r}; choose one of {', '.join(NAMES)}")
    if args.trials < 1 or args.workers < 1:
        _fail("--trials and --workers must be >= 1")
    _check_storage(args.storage)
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
        )
    except ConfigError as err:
        _fail(str(err))
    finished = [t for t in study.get_trials(deepcopy=False) if t.value is not None]
    print(f"study {study.study_name}: {len(study.trials)} trials, {len(finished)} with a value")
    if finished:
        best = study.best_trial
        print(f"best trial {best.number}: {best.value:.4f} with {best.params}")
    return 0


def cmd_figures(args: argparse.Namespace) -> int:
    import analysis

    analysis.draw_all(args.out)
    return 0


def _check_storage(url: str | None) -> None:
    if (
        url
        and "://" in url
        and not url.split("://", 1)[0].startswith(("postgresql", "mysql", "sqlite"))
    ):
        _fail(
            f"--storage must be a journal file path or a postgresql:// / mysql:// URL, got {url!r}"
        )


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit status 2, like every other error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        _fail(f"{message} (see {self.prog} --help)")


def parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="somlab",
        description="Self Other-Modeling: train and evaluate the paper's models on its games; "
        "every run is logged to MLflow (default store: ./mlflow.db).",
    )
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    t = sub.add_parser(
        "train",
        help="train a model (or play a scripted player) on a game",
        description="Train SOM, TOG, NOM, IPP or SPP on Coin, Recipe or Door "
        "(or play a scripted reference player), logging the run to "
        "MLflow. Prints the run id at the end.",
    )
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
    t.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    t.add_argument(
        "--episodes",
        type=int,
        default=100_000,
        help="training episodes (Recipe: after pre-training; default 100000)",
    )
    t.add_argument("--device", default="", help="cpu (default) or cuda")
    t.add_argument(
        "--set",
        action="append",
        metavar="FIELD=VALUE",
        help="override a config field, e.g. --set train.lr=3e-4 "
        "--set inference.num_steps=5 (repeatable)",
    )
    t.add_argument(
        "--from-trial",
        default="",
        metavar="STUDY:N",
        help="re-run the config of trial N of an Optuna study (see somlab study)",
    )
    t.add_argument(
        "--storage", default=None, help="Optuna storage for --from-trial (default ./optuna.journal)"
    )
    t.add_argument(
        "--resume",
        default="",
        metavar="RUN_ID",
        help="continue an unfinished (killed or crashed) run from its checkpoint, in the same "
        "MLflow run",
    )
    t.set_defaults(func=cmd_train)

    e = sub.add_parser(
        "eval",
        help="play a trained run without learning",
        description="Play N episodes with a trained run's networks (no "
        "learning); log eval metrics and a per-episode trace "
        "(goals, estimate per step, t_inf, outcome) as a new run.",
    )
    e.add_argument("run_id", help="MLflow run id of a training run")
    e.add_argument("--episodes", type=int, default=1000, help="episodes to play (default 1000)")
    e.add_argument(
        "--seed", type=int, default=None, help="evaluation seed (default: the run's seed + 10000)"
    )
    e.set_defaults(func=cmd_eval)

    r = sub.add_parser(
        "reproduce",
        help="run the paper's whole protocol, then figures+report",
        description="Run every run of the paper's protocol (all games, models, "
        "Recipe pairings, the Door pool, seeds, evaluations, the "
        "inference-steps sweep) from a queue held in Optuna's "
        "storage, then draw the figures and write REPORT.md. "
        "Prints the plan and an ETA first; re-running skips "
        "finished runs.",
    )
    r.add_argument("--profile", default="paper", help="paper (default), quick or smoke")
    r.add_argument("--workers", type=int, default=1, help="worker processes on this machine")
    r.add_argument(
        "--storage",
        default=None,
        help="Optuna storage holding the queue: a journal file (default "
        "./optuna.journal) or a postgresql:// URL shared by several machines",
    )
    r.add_argument("--dry-run", action="store_true", help="print the plan and ETA, run nothing")
    r.add_argument("--figures-dir", default="figures", help="where figures and REPORT.md go")
    r.set_defaults(func=cmd_reproduce)

    st = sub.add_parser(
        "study",
        help="run an Optuna study of studies/ (each trial a run)",
        description="Run (or continue) an Optuna study from studies/: inference (SOM "
        "inference lr, steps, temperature), ninf (grid over 1, 5, 10, 20 inference steps), a2c "
        "(lr, batch size, entropy). Each trial is an MLflow run nested under the study's "
        "parent run.",
    )
    st.add_argument("name", help="inference, ninf or a2c")
    st.add_argument("--trials", type=int, default=8, help="trials to add (default 8)")
    st.add_argument("--workers", type=int, default=1, help="worker processes")
    st.add_argument(
        "--storage",
        default=None,
        help="journal file (default ./optuna.journal) or postgresql:// URL",
    )
    st.add_argument("--study-name", default=None, help="default: the study module's name")
    st.add_argument("--game", default="", help="override the study's game")
    st.add_argument("--model", default="", help="override the study's model")
    st.add_argument("--episodes", type=int, default=None, help="episodes per trial")
    st.set_defaults(func=cmd_study)

    f = sub.add_parser(
        "figures",
        help="redraw the paper's figures from the logged runs",
        description="Redraw every figure from whatever runs MLflow has, write "
        "REPORT.md, and say which figure lacks which runs.",
    )
    f.add_argument("--out", default="figures", help="output folder (default figures/)")
    f.set_defaults(func=cmd_figures)
    return p


def _sigterm(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    import signal

    args: Any = parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _sigterm)  # a stopped run is checkpointed and marked KILLED
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("somlab: interrupted; the run was checkpointed and marked KILLED", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
