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
    config = build_config(args)
    from somlab import tracking
    from somlab.train import Trainer, run_scripted

    print(config.to_json())
    run = tracking.TrainingRun(config)
    status = "FAILED"
    try:
        if config.is_scripted:
            with _progress(config.episodes, config.run_name) as bar:
                metrics = run_scripted(config, run.log_metrics, bar)
        else:
            trainer = Trainer(config, log=run.log_metrics, checkpoint=run.log_checkpoint)
            with _progress(trainer.total_episodes(), config.run_name) as bar:
                trainer.progress = bar
                metrics = trainer.run()
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        run.end(status)
    summary = ", ".join(f"{k}={v:.3f}" for k, v in metrics.items() if not k.startswith("perf"))
    print(f"final: {summary}")
    print(f"run id: {run.run_id}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from somlab import tracking
    from somlab.evaluate import evaluate

    if args.episodes < 1:
        _fail(f"--episodes must be >= 1, got {args.episodes}")
    try:
        loaded = tracking.load_run(args.run_id)
    except tracking.RunNotFound as err:
        _fail(str(err))
    config = loaded.config
    seed = args.seed if args.seed is not None else config.seed + 10_000
    run = tracking.TrainingRun(
        config,
        run_type="eval",
        extra_tags={"somlab.source_run": args.run_id},
        run_name=f"{config.run_name}-eval",
    )
    status = "FAILED"
    try:
        import mlflow

        mlflow.log_params(
            {"eval.episodes": args.episodes, "eval.seed": seed, "eval.source_run": args.run_id}
        )
        with _progress(args.episodes, f"eval {config.run_name}") as bar:
            metrics, trace = evaluate(config, loaded.agents, args.episodes, seed, bar)
        run.log_metrics(metrics, step=args.episodes)
        run.log_table(trace, "eval_trace.json")
        status = "FINISHED"
    finally:
        run.end(status)
    for k, v in metrics.items():
        print(f"{k}: {v:.4f}")
    print(f"run id: {run.run_id}")
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="somlab",
        description="Self Other-Modeling: train and evaluate the paper's models on its games; "
        "every run is logged to MLflow (default store: ./mlflow.db).",
    )
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser(
        "train",
        help="train a model (or play a scripted player) on a game",
        description="Train SOM, TOG, NOM, IPP or SPP on Coin, Recipe or Door "
        "(or play a scripted reference player), logging the run to "
        "MLflow. Prints the run id at the end.",
    )
    t.add_argument("--game", required=True, help="coin, recipe or door")
    t.add_argument(
        "--model",
        required=True,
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
    return p


def main(argv: list[str] | None = None) -> int:
    args: Any = parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
