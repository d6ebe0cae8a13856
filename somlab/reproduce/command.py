"""The ``somlab reproduce`` command: the first screen, the workers, the progress, the stop.

:func:`reproduce` prints the plan, where the figures go, the MLflow UI's address
(:func:`ui_hint`), what a restart continues (:func:`continues_line`) and the ETA, then
drains the queue with its workers (:func:`_start_workers`, watched by :func:`_watch`'s
progress bar, stopped by :func:`_signal_workers`) and says what a stop saved
(:func:`stopped_line`). :func:`running_fractions` reads how far the unfinished runs are,
:func:`plan_params` is the plan as the report run's params.
"""

from __future__ import annotations

import os
import time
from typing import Any

from somlab import queue
from somlab.config import DEFAULT_THREADS
from somlab.reproduce.eta import (
    describe,
    job_seconds,
    makespan,
    remaining_seconds,
    workers_for,
)
from somlab.reproduce.probe import PROBE_BUDGET_S, Throughput, measure_throughput
from somlab.reproduce.profiles import PROFILES, Job, job_episodes, plan
from somlab.reproduce.worker import (
    JOB,
    STOPPED_EXIT,
    _job_study,
    _short,
    _worker_process,
    finished_run_ids,
    sync_queue,
    work,
)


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
    table, _ = describe(jobs, state, measured.rates, fractions)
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
        say(f"  to finish in 24 h: {needed} such worker{'s' if needed != 1 else ''}")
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
