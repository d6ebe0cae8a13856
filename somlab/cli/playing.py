"""``somlab eval``, ``replay`` and ``save-agents``: a trained run played without learning.

The networks come from an MLflow run, or from a file written by ``somlab save-agents``
(which needs no store). ``eval`` logs its metrics and per-episode trace as a new run (an
agents file or an ``--estimate`` ablation writes them to a folder instead); ``replay``
draws the first evaluation episodes as GIF and HTML; ``save-agents`` writes the networks
and config into one small file.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from somlab.cli.common import Progress, fail, played_run_options, verb
from somlab.config import POLICY_ESTIMATES, ConfigError
from somlab.stop import Stopped


def cmd_eval(args: argparse.Namespace) -> int:
    """Play N episodes with a trained run's networks (no learning); log eval metrics and a
    per-episode trace (goals, estimate per step, t_inf, outcome) as a new run."""
    from somlab import tracking
    from somlab.runs import eval_run

    if args.episodes < 1:
        fail(f"--episodes must be >= 1, got {args.episodes}")
    if not 0 <= args.replays <= args.episodes:
        fail(f"--replays must be in [0, --episodes={args.episodes}], got {args.replays}")
    if _is_agents_file(args.run_id) or args.estimate != "inferred":
        return _eval_without_store(args)
    if args.out:
        fail("--out is for an agents file or an --estimate ablation; a run's eval is logged")
    try:
        with Progress(f"eval {args.run_id[:8]}") as bar:
            run_id, metrics = eval_run(
                args.run_id, args.episodes, args.seed, progress=bar, backend=args.backend
            )
    except (tracking.RunNotFound, tracking.StoreError, ConfigError) as err:
        fail(str(err))  # raised before the eval run is created
    for k, v in metrics.items():
        print(f"{k}: {v:.4f}")
    if args.replays:
        from somlab.replay import write_replays

        loaded = _on_backend(tracking.load_run(args.run_id), args.backend)
        width = min(loaded.config.batch_size, args.episodes)  # the eval's first batch
        try:
            out, files = write_replays(
                loaded, args.replays, args.seed, log_to=run_id, batch_width=width
            )
        except KeyboardInterrupt:
            raise Stopped(
                f"stopped: the evaluation run {run_id} is FINISHED, without its replays "
                f"(somlab replay {args.run_id} --episodes {args.replays} draws them)"
            ) from None
        print(
            f"{len(files)} replay files of {args.replays} episodes in {out}/, logged to run "
            f"{run_id} under replays/"
        )
    print(f"run id: {run_id}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """Play N evaluation episodes with a trained run's networks (no learning; the first N that
    `somlab eval --episodes N --seed S` plays) and draw each step: the grid, the agent that
    moved, and each agent's belief about the other (SOM: softmax of its estimate with the
    inferred goal and t_inf; TOG: the true goal; IPP/SPP: the predicted next action; NOM: none).
    Writes an animated GIF and a self-contained HTML page with a step slider per episode, and
    logs them to the run under replays/."""
    from somlab import tracking
    from somlab.evaluate import eval_config
    from somlab.runs import played_agents

    if args.episodes < 1:
        fail(f"--episodes must be >= 1, got {args.episodes}")
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not out.is_dir():
        fail(f"--out {args.out!r} is a file; give a folder (new or existing)")
    from_file = _is_agents_file(args.run_id)
    try:
        loaded = _on_backend(played_agents(args.run_id), args.backend)
        if args.seed is not None:
            eval_config(loaded.config, args.seed)
    except (tracking.RunNotFound, tracking.StoreError, ConfigError) as err:
        fail(str(err))  # nothing is written before this point
    from somlab.replay import write_replays

    formats = ("gif", "html") if args.format == "both" else (args.format,)
    if from_file and out is None:
        out = tracking.project_root() / "replays" / Path(args.run_id).stem
    out, files = write_replays(loaded, args.episodes, args.seed, formats, out, log=not from_file)
    for path in files:
        print(path)
    print(
        "not logged: no MLflow store"
        if from_file
        else f"logged to run {args.run_id} under replays/"
    )
    return 0


def _is_agents_file(run: str) -> bool:
    """``run`` names a file (``somlab save-agents``), not an MLflow run id."""
    return Path(run).is_file()


def _on_backend(loaded: Any, backend: str | None) -> Any:
    """``loaded`` (a :class:`~somlab.tracking.LoadedRun`) played by ``backend`` (``--backend``;
    None: the run's own ``train.backend``)."""
    from dataclasses import replace

    from somlab.runs import on_backend

    return replace(loaded, config=on_backend(loaded.config, backend))


def _eval_without_store(args: argparse.Namespace) -> int:
    """``somlab eval`` of an agents file, or with an ``--estimate`` ablation: no MLflow run;
    the metrics are printed and written, with the trace, to ``--out`` (default
    ``$SOMLAB_HOME/evals/<name>/``). An ablation is kept out of the store so that the figures
    and the report, which read every eval run of a SOM run, never mix it in."""
    from somlab import tracking
    from somlab.evaluate import eval_config, eval_seed, evaluate, write_eval
    from somlab.runs import played_agents

    if args.replays and args.estimate != "inferred":
        fail("--replays draw the paper's input (--estimate inferred); drop one of the two")
    try:
        loaded = _on_backend(played_agents(args.run_id), args.backend)
        seed = eval_seed(loaded.config, args.seed)
        eval_config(loaded.config, seed)
    except (tracking.RunNotFound, tracking.StoreError, ConfigError) as err:
        fail(str(err))
    from_file = _is_agents_file(args.run_id)
    name = Path(args.run_id).stem if from_file else args.run_id
    name += f"-s{seed}" + ("" if args.estimate == "inferred" else f"-estimate-{args.estimate}")
    out = Path(args.out) if args.out else tracking.project_root() / "evals" / name
    with Progress(f"eval {name[:24]}") as bar:
        metrics, trace = evaluate(
            loaded.config, loaded.agents, args.episodes, seed, bar, args.estimate
        )
    for k, v in metrics.items():
        print(f"{k}: {v:.4f}")
    write_eval(out, metrics, trace)
    print(f"estimate: {args.estimate}; metrics.json and eval_trace.json in {out}/ (no MLflow run)")
    if args.replays:
        from somlab.replay import write_replays

        width = min(loaded.config.batch_size, args.episodes)  # the eval's first batch
        _, files = write_replays(
            loaded, args.replays, seed, out=out, batch_width=width, log=not from_file
        )
        print(f"{len(files)} replay files of {args.replays} episodes in {out}/")
    return 0


def cmd_save_agents(args: argparse.Namespace) -> int:
    """Write a trained run's final networks (weights only, float16 by default) and its config
    into one file, which `somlab eval FILE` and `somlab replay FILE` play with no MLflow store."""
    from somlab import tracking
    from somlab.evaluate import save_agents

    out = Path(args.out)
    if out.is_dir():
        fail(f"--out {args.out!r} is a folder; give a file name (e.g. som-coin-s0.pt)")
    try:
        config, state = tracking.load_checkpoint(args.run_id)
        size = save_agents(out, state, config, args.run_id, args.dtype)
    except (tracking.RunNotFound, tracking.StoreError, ConfigError) as err:
        fail(str(err))
    kinds = ", ".join(state["agent_kinds"])
    print(
        f"{out}: {size} bytes, {args.dtype} weights of {kinds} ({config.run_name}) and its config"
    )
    print(f"play it with no store: somlab eval {out}  /  somlab replay {out}")
    return 0


def add_parsers(sub: Any) -> None:
    """The ``eval``, ``save-agents`` and ``replay`` verbs."""
    e = verb(sub, cmd_eval, "play a trained run without learning")
    played_run_options(e, episodes=1000, what="episodes to play")
    e.add_argument(
        "--replays",
        type=int,
        default=0,
        metavar="N",
        help="also log the first N episodes as replays (GIF and HTML, see somlab replay) to "
        "the eval run under replays/ (default 0)",
    )
    e.add_argument(
        "--estimate",
        choices=POLICY_ESTIMATES,
        default="inferred",
        help="what SOM's policy is fed as the other's goal: inferred (the paper's, default), "
        "or an ablation, not the paper's: true, wrong, uniform, zero, uniform-start (1/K "
        "before any evidence); an ablation is written to --out, not logged to the store",
    )
    e.add_argument(
        "--out",
        default="",
        help="for an agents file or an --estimate ablation: the folder for metrics.json and "
        "eval_trace.json (default $SOMLAB_HOME/evals/<name>/)",
    )

    sa = verb(sub, cmd_save_agents, "write a trained run's final networks to one small file")
    sa.add_argument("run_id", help="MLflow run id of a training run")
    sa.add_argument("--out", required=True, metavar="FILE", help="the file to write")
    sa.add_argument(
        "--dtype", choices=("float16", "float32"), default="float16", help="default float16"
    )

    rp = verb(sub, cmd_replay, "draw a trained run's evaluation episodes as GIF and HTML replays")
    played_run_options(rp, episodes=1, what="episodes to replay")
    rp.add_argument(
        "--format", choices=("gif", "html", "both"), default="both", help="default both"
    )
    rp.add_argument(
        "--out", default="", help="local folder (default $SOMLAB_HOME/replays/<run_id>/)"
    )
