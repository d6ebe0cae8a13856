"""``somlab`` command line: train, eval, replay (studies and figures build on these).

Bad input — an unknown game, model or field, a value out of range, a run id that does not
exist or cannot be resumed or evaluated, a corrupt checkpoint, a tracking store or Optuna
storage that cannot be opened — prints one line and exits with status 2 before any MLflow
run or Optuna trial is created. A run that fails on a NaN/inf loss prints one line and
exits with status 1 (its last good checkpoint is kept, ``--resume`` continues it).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any, NoReturn

from somlab.config import (
    GAME_NAMES,
    POLICY_ESTIMATES,
    ConfigError,
    RunConfig,
    apply_overrides,
)
from somlab.outbox import ServerAway
from somlab.stop import Stopped, StopRequest

EXIT_USAGE = 2
DEFAULT_EPISODES = 100_000
RESUME_CONFLICTS = ("game", "model", "opponent", "device", "set", "from_trial", "storage")
"""``train`` options that make no sense with ``--resume`` (the run keeps its config)."""


def _fail(message: str) -> NoReturn:
    print(f"somlab: error: {message}", file=sys.stderr)
    raise SystemExit(EXIT_USAGE)


def build_config(args: argparse.Namespace) -> RunConfig:
    """The run's config from ``train``'s options: ``--game``/``--model`` or a study trial's
    config (``--from-trial``, where ``--seed`` and ``--episodes`` override the trial's),
    then ``--set`` and ``--device`` overrides."""
    overrides = list(args.set or [])
    try:
        if args.from_trial:
            if args.game or args.model or args.opponent:
                _fail(
                    "--from-trial takes the trial's game and models; drop --game/--model/"
                    "--opponent (change fields with --set)"
                )
            config = _trial_config(args.from_trial, args.storage)
            top = {"seed": args.seed, "episodes": args.episodes}
            overrides[:0] = [f"{k}={v}" for k, v in top.items() if v is not None]
        else:
            if args.storage is not None:
                _fail("--storage is only used with --from-trial")
            if not args.game or not args.model:
                _fail("--game and --model are required (or --from-trial STUDY:N)")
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
        _fail(str(err))
    if config.train.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            _fail("--device cuda was given but torch sees no CUDA device; use --device cpu")
    from somlab.memory import check_fits

    try:
        check_fits(config)  # before the store is opened: nothing is written
    except ConfigError as err:
        _fail(str(err))
    return config


def _trial_config(spec: str, storage: str | None) -> RunConfig:
    """The config trial ``STUDY:N`` ran with (one-line errors for a bad spec or storage)."""
    from somlab.study import config_from_trial

    _check_storage(storage)
    try:
        return config_from_trial(spec, storage)
    except ValueError as err:  # includes ConfigError: a trial config this version refuses
        _fail(str(err))
    except Exception as err:  # a storage Optuna cannot read (locked, not a journal, down)
        from somlab.queue import default_storage
        from somlab.tracking import first_line

        where = storage or default_storage()
        _fail(f"cannot read the Optuna storage {where!r}: {first_line(err)}")


class _Progress:
    """A tqdm bar drawn on first use, when the run has started: an error found before
    then is the only line on stderr, with no empty bar above it."""

    def __init__(self, desc: str) -> None:
        self.desc = desc
        self.bar: Any = None

    def __getattr__(self, name: str) -> Any:
        if self.bar is None:
            from tqdm.auto import tqdm

            self.bar = tqdm(
                desc=self.desc, unit="ep", unit_scale=True, dynamic_ncols=True, disable=None
            )
        return getattr(self.bar, name)

    def __enter__(self) -> _Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.bar is not None:
            self.bar.close()


def cmd_train(args: argparse.Namespace) -> int:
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
            _fail(str(err))
    print(config.to_json())
    started: list[str] = []
    try:
        with _Progress(config.run_name) as bar:
            run_id, metrics = train_run(
                config, progress=bar, resume=resume, on_start=started.append, stop=args.stop
            )
    except ConfigError as err:  # found before the run was created or resumed
        _fail(str(err))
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
        _fail(f"--resume continues a run with its own config; drop {' '.join(given)}")
    run_id = args.resume
    try:
        config, state = tracking.load_checkpoint(run_id)
        run = tracking.get_run(run_id)
    except (tracking.RunNotFound, tracking.StoreError) as err:
        _fail(str(err))
    budget = tracking.run_budget(run)
    liveness = tracking.run_liveness(run)
    if liveness == "alive":
        _fail(
            f"run {run_id} is still running ({tracking.owner_description(run)}); stop that "
            "process first (SIGTERM checkpoints it), then resume (a run on another host "
            f"counts as stale {tracking.STALE_AFTER_S / 60:.0f} min after its last heartbeat)"
        )
    if args.episodes is not None:
        if args.episodes < budget:
            _fail(
                f"--episodes {args.episodes:,} is below run {run_id}'s budget of {budget:,}; "
                "a run can be extended, not cut"
            )
        try:  # the new config validates itself (RunConfig.__post_init__)
            config = dataclasses.replace(config, episodes=args.episodes)
        except ConfigError as err:
            _fail(str(err))
    if liveness == "finished" and config.episodes <= budget:
        _fail(
            f"run {run_id} has already finished its {budget:,} episodes; nothing to resume "
            f"(--episodes N above that extends it)"
        )
    return config, (run_id, state)


def cmd_eval(args: argparse.Namespace) -> int:
    from somlab import tracking
    from somlab.runs import eval_run

    if args.episodes < 1:
        _fail(f"--episodes must be >= 1, got {args.episodes}")
    if not 0 <= args.replays <= args.episodes:
        _fail(f"--replays must be in [0, --episodes={args.episodes}], got {args.replays}")
    if _is_agents_file(args.run_id) or args.estimate != "inferred":
        return _eval_without_store(args)
    if args.out:
        _fail("--out is for an agents file or an --estimate ablation; a run's eval is logged")
    try:
        with _Progress(f"eval {args.run_id[:8]}") as bar:
            run_id, metrics = eval_run(args.run_id, args.episodes, args.seed, progress=bar)
    except (tracking.RunNotFound, tracking.StoreError, ConfigError) as err:
        _fail(str(err))  # raised before the eval run is created
    for k, v in metrics.items():
        print(f"{k}: {v:.4f}")
    if args.replays:
        from somlab.replay import write_replays

        loaded = tracking.load_run(args.run_id)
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
    from somlab import tracking
    from somlab.evaluate import eval_config

    if args.episodes < 1:
        _fail(f"--episodes must be >= 1, got {args.episodes}")
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not out.is_dir():
        _fail(f"--out {args.out!r} is a file; give a folder (new or existing)")
    from_file = _is_agents_file(args.run_id)
    try:
        loaded = _played_agents(args.run_id)
        if args.seed is not None:
            eval_config(loaded.config, args.seed)
    except (tracking.RunNotFound, tracking.StoreError, ConfigError) as err:
        _fail(str(err))  # nothing is written before this point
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


def _played_agents(run: str):
    """The config and networks to play: of a file written by ``somlab save-agents`` (no
    MLflow store is opened), or of the MLflow run ``run``."""
    from somlab import tracking

    if not _is_agents_file(run):
        return tracking.load_run(run)
    from somlab.evaluate import load_agents_file

    config, agents, source_run = load_agents_file(Path(run))
    return tracking.LoadedRun(source_run, config, agents, None)


def _eval_without_store(args: argparse.Namespace) -> int:
    """``somlab eval`` of an agents file, or with an ``--estimate`` ablation: no MLflow run;
    the metrics are printed and written, with the trace, to ``--out`` (default
    ``$SOMLAB_HOME/evals/<name>/``). An ablation is kept out of the store so that the figures
    and the report, which read every eval run of a SOM run, never mix it in."""
    from somlab import tracking
    from somlab.evaluate import eval_config, evaluate, write_eval

    if args.replays and args.estimate != "inferred":
        _fail("--replays draw the paper's input (--estimate inferred); drop one of the two")
    try:
        loaded = _played_agents(args.run_id)
        seed = loaded.config.seed + 10_000 if args.seed is None else args.seed
        eval_config(loaded.config, seed)
    except (tracking.RunNotFound, tracking.StoreError, ConfigError) as err:
        _fail(str(err))
    from_file = _is_agents_file(args.run_id)
    name = Path(args.run_id).stem if from_file else args.run_id
    name += f"-s{seed}" + ("" if args.estimate == "inferred" else f"-estimate-{args.estimate}")
    out = Path(args.out) if args.out else tracking.project_root() / "evals" / name
    with _Progress(f"eval {name[:24]}") as bar:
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
    from somlab import tracking
    from somlab.evaluate import save_agents

    out = Path(args.out)
    if out.is_dir():
        _fail(f"--out {args.out!r} is a folder; give a file name (e.g. som-coin-s0.pt)")
    try:
        config, state = tracking.load_checkpoint(args.run_id)
        size = save_agents(out, state, config, args.run_id, args.dtype)
    except (tracking.RunNotFound, tracking.StoreError, ConfigError) as err:
        _fail(str(err))
    kinds = ", ".join(state["agent_kinds"])
    print(
        f"{out}: {size} bytes, {args.dtype} weights of {kinds} ({config.run_name}) and its config"
    )
    print(f"play it with no store: somlab eval {out}  /  somlab replay {out}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from somlab import reproduce

    if args.profile not in reproduce.PROFILES:
        _fail(f"unknown profile {args.profile!r}; choose one of {', '.join(reproduce.PROFILES)}")
    if args.workers < 0:
        _fail(f"--workers must be >= 0, got {args.workers}")
    if args.probe_budget is not None and args.probe_budget < 0:
        _fail(f"--probe-budget must be >= 0 seconds, got {args.probe_budget}")
    games = tuple(g for g in args.games.split(",") if g)
    unknown = [g for g in games if g not in GAME_NAMES]
    if unknown:
        _fail(f"unknown game {unknown[0]!r} in --games; choose from {', '.join(GAME_NAMES)}")
    _check_storage(args.storage)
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
    from studies import NAMES

    if args.name not in NAMES:
        _fail(f"unknown study {args.name!r}; choose one of {', '.join(NAMES)}")
    if args.trials < 1 or args.workers < 0:
        _fail("--trials must be >= 1 and --workers >= 0")
    if args.episodes is not None and args.episodes < 1:
        _fail(f"--episodes must be >= 1, got {args.episodes}")
    if args.heartbeat < 1 or args.grace <= args.heartbeat:
        _fail(f"need 1 <= --heartbeat < --grace, got {args.heartbeat} and {args.grace}")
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
            overrides=args.set,
            heartbeat_interval=args.heartbeat,
            grace_period=args.grace,
            stop=args.stop,
        )
    except ConfigError as err:
        _fail(str(err))
    finished = [t for t in study.get_trials(deepcopy=False) if t.value is not None]
    print(f"study {study.study_name}: {len(study.trials)} trials, {len(finished)} with a value")
    if finished:
        best = study.best_trial
        print(f"best trial {best.number}: {best.value:.4f} with {best.params}")
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    if (args.study is None) == (args.profile is None):
        _fail("give one queue to work on: --study NAME or --profile NAME")
    if args.heartbeat < 1 or args.grace <= args.heartbeat:
        _fail(f"need 1 <= --heartbeat < --grace, got {args.heartbeat} and {args.grace}")
    if args.threads < 0:
        _fail(f"--threads must be >= 0, got {args.threads}")
    from somlab import reproduce

    if args.profile is not None and args.profile not in reproduce.PROFILES:
        _fail(f"unknown profile {args.profile!r}; choose one of {', '.join(reproduce.PROFILES)}")
    _check_storage(args.storage)
    from somlab.queue import default_storage

    storage = args.storage or default_storage()
    if "://" not in storage and not os.path.exists(storage):
        _fail(f"no queue at {storage}: queue runs first (somlab study/reproduce --workers 0)")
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
        _fail(f"no study named {args.study!r} in {storage} (queue it with somlab study)")
    ran = work(args.study, storage, args.threads, **beat)
    print(f"worker: {ran} trials of study {args.study} run; its queue is empty")
    return 0


def cmd_figures(args: argparse.Namespace) -> int:
    import analysis
    from analysis.source import ExportError, ExportSource
    from somlab import tracking
    from somlab.tracking import StoreError

    out = args.out or str(tracking.project_root() / "figures")
    try:
        runs = ExportSource(args.runs) if args.runs else None
        _has_runs(runs)
        result = analysis.draw_all(out, log_to_mlflow=not args.no_mlflow, runs=runs)
    except (ExportError, StoreError) as err:
        _fail(str(err))
    print(f"report: {result['report']}")
    if result["run_id"]:
        print(f"MLflow run: {result['run_id']} (experiment 'report')")
    return 0


def _has_runs(runs: Any) -> None:
    """Fails (one line, exit 2) when the figures would have no run to draw: an MLflow store
    that does not exist yet (it is not created) or holds no finished training run, or an
    export without one."""
    from analysis.source import MlflowSource
    from somlab import tracking

    uri = tracking.tracking_uri()
    if runs is not None:
        where = f"the export {runs.folder}"
    else:
        where = f"the MLflow store {uri.split('?', 1)[0]}"
    hint = "train runs first (somlab train, somlab reproduce) or give an export with --runs"
    if runs is None:
        path = uri.removeprefix("sqlite:///").split("?", 1)[0]
        if uri.startswith("sqlite:///") and not os.path.exists(path):
            _fail(f"no runs to draw: {where} does not exist; {hint}")
        runs = MlflowSource()
    if all(not len(runs.finished_runs(game, "train")) for game in GAME_NAMES):
        _fail(f"no runs to draw: {where} holds no finished training run; {hint}")


def cmd_export(args: argparse.Namespace) -> int:
    from analysis.source import ExportError, export_runs
    from somlab.tracking import StoreError

    try:
        manifest = export_runs(args.out, keep_personal=args.keep_personal)
    except (ExportError, StoreError) as err:
        _fail(str(err))
    counts = manifest["counts"]
    runs = sum(n for by_type in counts["runs"].values() for n in by_type.values())
    size = sum(f["bytes"] for f in manifest["files"].values())
    print(
        f"exported {runs} runs ({counts['metric_points']} metric points, "
        f"{counts['eval_traces']} eval traces) from {manifest['tracking_uri']} to "
        f"{args.out} ({size / 1e6:.2f} MB)"
    )
    return 0


def _check_storage(url: str | None) -> None:
    """A storage option that cannot work fails here, before anything is written: a journal
    path whose folder is missing or that is a folder, a URL of another kind, or one
    SQLAlchemy cannot build an engine for (malformed, no driver). Connecting is left to
    the command (a server that is down is not bad input)."""
    if not url:
        return
    if "://" not in url:
        path = Path(url)
        if path.is_dir() or not path.absolute().parent.is_dir():
            _fail(f"--storage {url!r}: a journal file path must be a file in an existing folder")
        return
    if not url.split("://", 1)[0].startswith(("postgresql", "mysql", "sqlite")):
        _fail(
            f"--storage must be a journal file path or a postgresql:// / mysql:// URL, got {url!r}"
        )
    import sqlalchemy

    try:
        sqlalchemy.create_engine(url).dispose()
    except Exception as err:  # ArgumentError, NoSuchModuleError, ImportError, ValueError
        from somlab.tracking import first_line

        _fail(f"--storage {url!r} is not a usable database URL ({first_line(err)})")


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit status 2, like every other error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        _fail(f"{message} (see {self.prog} --help)")


def parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="somlab",
        description="Self Other-Modeling: train and evaluate the paper's models on its games; "
        "every run is logged to MLflow (default store: $SOMLAB_HOME/mlflow.db; SOMLAB_HOME "
        "is the current folder when unset).",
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
    t.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    t.add_argument(
        "--episodes",
        type=int,
        default=None,
        help=f"training episodes (Recipe: after pre-training; default {DEFAULT_EPISODES})",
    )
    t.add_argument("--device", default="", help="cpu (default) or cuda")
    _set_option(t, "override a config field, e.g. --set train.lr=3e-4 --set inference.num_steps=5")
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
    t.set_defaults(func=cmd_train)

    e = sub.add_parser(
        "eval",
        help="play a trained run without learning",
        description="Play N episodes with a trained run's networks (no "
        "learning); log eval metrics and a per-episode trace "
        "(goals, estimate per step, t_inf, outcome) as a new run.",
    )
    _played_run_options(e, episodes=1000, what="episodes to play")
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
    e.set_defaults(func=cmd_eval)

    sa = sub.add_parser(
        "save-agents",
        help="write a trained run's final networks to one small file",
        description="Write a trained run's final networks (weights only, float16 by default) "
        "and its config into one file, which `somlab eval FILE` and `somlab replay FILE` "
        "play with no MLflow store.",
    )
    sa.add_argument("run_id", help="MLflow run id of a training run")
    sa.add_argument("--out", required=True, metavar="FILE", help="the file to write")
    sa.add_argument(
        "--dtype", choices=("float16", "float32"), default="float16", help="default float16"
    )
    sa.set_defaults(func=cmd_save_agents)

    rp = sub.add_parser(
        "replay",
        help="draw a trained run's evaluation episodes as GIF and HTML replays",
        description="Play N evaluation episodes with a trained run's networks (no learning; "
        "the first N that `somlab eval --episodes N --seed S` plays) and draw each step: the "
        "grid, the agent that moved, and each agent's belief about the other (SOM: softmax of "
        "its estimate with the inferred goal and t_inf; TOG: the true goal; IPP/SPP: the "
        "predicted next action; NOM: none). Writes an animated GIF and a self-contained HTML "
        "page with a step slider per episode, and logs them to the run under replays/.",
    )
    _played_run_options(rp, episodes=1, what="episodes to replay")
    rp.add_argument(
        "--format", choices=("gif", "html", "both"), default="both", help="default both"
    )
    rp.add_argument(
        "--out", default="", help="local folder (default $SOMLAB_HOME/replays/<run_id>/)"
    )
    rp.set_defaults(func=cmd_replay)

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
    r.add_argument(
        "--profile",
        default="overnight",
        help="overnight (default: 12-14 h on 2 cores with --workers 2), paper (the paper's "
        "scale: 5 seeds, cluster-sized), quick (~1 h) or smoke (minutes, for tests)",
    )
    _queue_options(r, "jobs")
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
    _queue_options(st, "trials")
    st.add_argument("--study-name", default=None, help="default: the study module's name")
    st.add_argument("--game", default="", help="override the study's game")
    st.add_argument("--model", default="", help="override the study's model")
    st.add_argument("--episodes", type=int, default=None, help="episodes per trial")
    _set_option(st, "override a config field of every trial")
    _heartbeat_options(st)
    st.set_defaults(func=cmd_study)

    w = sub.add_parser(
        "worker",
        help="drain a queue (a study or a reproduce profile), then exit",
        description="Take queued runs from a study (somlab study NAME --workers 0) or a "
        "reproduce profile (somlab reproduce --workers 0) and run them until the queue is "
        "empty; exits 0. Run any number of workers, on any machines that reach the storage "
        "and the MLflow tracking server (MLFLOW_TRACKING_URI=http://HOST:PORT); a run whose "
        "worker died is retried by another from its last checkpoint.",
    )
    queue_of = w.add_mutually_exclusive_group()
    queue_of.add_argument("--study", default=None, metavar="NAME", help="a study's name")
    queue_of.add_argument("--profile", default=None, metavar="NAME", help="a reproduce profile")
    _queue_options(w, "")
    w.add_argument(
        "--threads", type=int, default=0, help="torch threads (default 0: torch's own choice)"
    )
    _heartbeat_options(w)
    w.set_defaults(func=cmd_worker)

    f = sub.add_parser(
        "figures",
        help="redraw the paper's figures from the logged runs",
        description="Redraw every figure from whatever runs MLflow has (or an export of "
        "them, --runs), write REPORT.md, and say which figure lacks which runs. Also "
        "`python -m analysis`.",
    )
    f.add_argument("--out", default=None, help="output folder (default $SOMLAB_HOME/figures/)")
    f.add_argument(
        "--no-mlflow", action="store_true", help="do not log the figures as an MLflow run"
    )
    f.add_argument(
        "--runs",
        metavar="DIR",
        help="read the runs from this export (made by `somlab export`) instead of MLflow: "
        "no store is opened or created and no report run is logged",
    )
    f.set_defaults(func=cmd_figures)

    x = sub.add_parser(
        "export",
        help="write the runs the figures read as a compact export (to commit)",
        description="Write what the figures and REPORT.md read from the MLflow store "
        "(MLFLOW_TRACKING_URI, else $SOMLAB_HOME/mlflow.db) into DIR, small enough to "
        "commit, so that `somlab figures --runs DIR` redraws them with no store: the "
        "FINISHED train and eval runs of coin, recipe and door without Optuna trials "
        "(runs.csv.gz: params, tags, last metrics), every logged point of their metrics "
        "(metrics.csv.gz), the eval runs' trace tables (eval_traces.csv.gz) and "
        "manifest.json (date, git commit, store, counts, sizes, SHA-256). Floats round-trip "
        "exactly. DIR must be new, empty or an earlier export (replaced); it is written "
        "beside and renamed into place, so a failure leaves it as it was.",
    )
    x.add_argument("--out", required=True, metavar="DIR", help="the export folder to write")
    x.add_argument(
        "--keep-personal",
        action="store_true",
        help="keep user names, host names and absolute paths (tags mlflow.user, somlab.host, "
        "mlflow.source.*, the store's folder), which are left out by default",
    )
    x.set_defaults(func=cmd_export)
    return p


def _set_option(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE", help=f"{what} (repeatable)"
    )


def _played_run_options(p: argparse.ArgumentParser, episodes: int, what: str) -> None:
    """A trained run and the episodes it plays without learning (eval, replay)."""
    p.add_argument(
        "run_id", help="MLflow run id of a training run, or a file from somlab save-agents"
    )
    p.add_argument("--episodes", type=int, default=episodes, help=f"{what} (default {episodes})")
    seed_help = "evaluation seed (default: the run's seed + 10000)"
    p.add_argument("--seed", type=int, default=None, help=seed_help)


def _queue_options(p: argparse.ArgumentParser, jobs: str) -> None:
    """``--storage`` of a queue and, where the command queues ``jobs``, ``--workers``."""
    if jobs:
        workers_help = (
            f"worker processes on this machine (0: only queue the {jobs}, for somlab worker)"
        )
        p.add_argument("--workers", type=int, default=1, help=workers_help)
    storage_help = (
        "the queue's Optuna storage: a journal file (default $SOMLAB_HOME/optuna.journal) or a "
        "postgresql:// URL shared by several machines"
    )
    p.add_argument("--storage", default=None, help=storage_help)


def _heartbeat_options(p: argparse.ArgumentParser) -> None:
    """``--heartbeat`` and ``--grace``: how a database storage finds a dead worker."""
    p.add_argument(
        "--heartbeat",
        type=int,
        default=60,
        metavar="S",
        help="database storage: seconds between a running trial's heartbeats (default 60)",
    )
    p.add_argument(
        "--grace",
        type=int,
        default=180,
        metavar="S",
        help="database storage: a trial silent this long is failed and retried, "
        "continuing its MLflow run (default 180)",
    )


def _stop_handler(stop: StopRequest):
    """The SIGINT/SIGTERM handler: a training run stops after its current batch (so its
    resume is exact); anything else, or a second signal, stops at once."""

    def handle(signum: int, frame: Any) -> None:
        if not stop.request():
            raise KeyboardInterrupt(f"signal {signum}")
        print("somlab: stopping after this batch (again to stop now)", file=sys.stderr)

    return handle


def _interrupted(args: argparse.Namespace) -> str:
    """The line for an interrupt that no command turned into :class:`Stopped` (one outside
    any run: a run stopped while it exists says itself what it saved): what it leaves."""
    if args.command == "reproduce" and args.dry_run:
        return "stopped: a dry run writes nothing, and nothing was written"
    lines = {
        "train": "stopped before the run was made: nothing was trained or checkpointed",
        "eval": "stopped before the evaluation run was made: nothing was written",
        "replay": "stopped: the replays are written once all are drawn; none or only some "
        "were written, run it again",
        "save-agents": f"stopped: {getattr(args, 'out', '')} was not written",
        "reproduce": "stopped before any run started or after all finished; the runs and "
        "the queue are kept, the same command continues",
        "study": "stopped; a trial that was training is checkpointed and queued again, the "
        "same command continues the study",
        "worker": "worker stopped; a trial that was training is checkpointed and queued again",
        "export": "stopped: the export folder is as it was (a leftover .tmp folder beside it "
        "is removed by the next export)",
        "figures": "stopped: the figures and REPORT.md may be partly redrawn; run it again",
    }
    return lines.get(args.command, f"{args.command} stopped before it finished; run it again")


def main(argv: list[str] | None = None) -> int:
    import signal

    args: Any = parser().parse_args(argv)
    args.stop = StopRequest()  # the command's trainers watch it; the handler sets it
    # a command says what a stop saved (Stopped); the caller's handlers come back after
    handler = _stop_handler(args.stop)
    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    from somlab.tracking import RunBusy, StoreError

    try:
        return args.func(args)
    except (StoreError, RunBusy) as err:  # a store that cannot be used; a run another holds
        _fail(str(err))
    except ServerAway as err:  # a tracking server away for longer than the outage limit
        print(f"somlab: {err}", file=sys.stderr)
        return 1
    except Stopped as stopped:  # a stop that saved what it could says what
        print(f"somlab: {stopped}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print(f"somlab: {_interrupted(args)}", file=sys.stderr)
        return 130
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


if __name__ == "__main__":
    sys.exit(main())
