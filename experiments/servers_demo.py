"""Workers of one reproduce profile on ``make servers``, with the servers restarted mid-run.

    .venv/bin/python experiments/servers_demo.py --profile quick --games recipe,door \\
        --workers 2 --restart-after 300 --away 20 --dir ~/somlab-runs/servers-demo

What a cluster does, on one machine: ``tools/servers.sh`` (PostgreSQL with the queue and the
MLflow tracking store, ``mlflow server --serve-artifacts``), the profile's part queued by
``somlab reproduce --workers 0``, and N ``somlab worker`` processes, each with a
``SOMLAB_HOME`` of its own (no shared files: checkpoints live on the server). After
``--restart-after`` seconds both servers are stopped (SIGTERM, as Ctrl-C) and started again
``--away`` seconds later on the same data. Then it waits for the workers and prints:

- the runs: FINISHED against the plan, and any job with more than one run;
- the metric points: for every learned run, its ``train/reward`` (and Recipe's
  ``pretrain/train/reward``) steps against the trainer's log schedule (missing, repeated);
- what the restart cost: how long the servers were away, the points made meanwhile (and
  delivered later), and each worker's longest pause between two runs against its median.

Needs PostgreSQL's server binaries (as ``make servers``) and free ports 5000 and 5433 (or
``--port``, ``--pg-port``). Its folder is created anew: give one that does not exist.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from somlab.config import SCRIPTED_MODELS  # noqa: E402
from somlab.reproduce import JOB, finished_run_ids, plan  # noqa: E402
from somlab.reproduce.worker import _job_study  # noqa: E402


def log_schedule(episodes: int, batch: int, log_every: int, offset: int = 0) -> list[int]:
    """The steps the trainer logs a phase of ``episodes`` at (``Trainer._run_phase``)."""
    steps, done, next_log = [], 0, log_every
    while done < episodes:
        done += batch
        if done >= next_log or done >= episodes:
            steps.append(offset + done)
            next_log += log_every
    return steps


def expected_points(job) -> dict[str, list[int]]:
    """``{metric: steps}`` a learned job's run logs its reward at."""
    config = job.config()
    tc, batch = config.train, config.batch_size
    if config.game != "recipe":
        return {"train/reward": log_schedule(config.episodes, batch, tc.log_every)}
    out = {}
    if tc.recipe_pretrain_episodes:
        out["pretrain/train/reward"] = log_schedule(
            tc.recipe_pretrain_episodes, batch, tc.log_every
        )
    frozen = log_schedule(tc.recipe_frozen_episodes, batch, tc.log_every)
    train = log_schedule(config.episodes, batch, tc.log_every, tc.recipe_frozen_episodes)
    out["train/reward"] = frozen + train
    return out


class Servers:
    """``bash tools/servers.sh`` in a session of its own."""

    def __init__(self, env: dict[str, str], log: Path) -> None:
        self.env, self.log, self.proc, self.starts = env, log, None, 0

    def start(self) -> None:
        self.starts += 1
        out = open(self.log, "a")
        self.proc = subprocess.Popen(
            ["bash", "tools/servers.sh"], cwd=ROOT, env=self.env, stdout=out,
            stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
        out.close()
        deadline = time.time() + 300
        while self.log.read_text().count("Ctrl-C stops both servers") < self.starts:
            if self.proc.poll() is not None or time.time() > deadline:
                sys.exit(f"servers did not start; see {self.log}")
            time.sleep(0.5)

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=120)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="quick")
    ap.add_argument("--games", default="recipe,door", help="the part of the profile to run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--restart-after", type=float, default=300.0, help="seconds into the run")
    ap.add_argument("--away", type=float, default=20.0, help="seconds the servers stay away")
    ap.add_argument("--dir", type=Path, required=True, help="a new folder for everything")
    ap.add_argument("--port", type=int, default=5000)
    ap.add_argument("--pg-port", type=int, default=5433)
    args = ap.parse_args()
    if args.dir.exists():
        print(f"servers_demo: {args.dir} exists; give a new folder", file=sys.stderr)
        return 2
    games = tuple(g for g in args.games.split(",") if g)
    jobs = plan(args.profile, games)
    args.dir.mkdir(parents=True)
    pg_data = Path("/var/lib/somlab") / f"demo-{args.dir.name}" if os.getuid() == 0 else None
    env = dict(
        os.environ,
        HOST="127.0.0.1",
        PORT=str(args.port),
        PG_PORT=str(args.pg_port),
        SOMLAB_SERVERS=str(args.dir / "servers"),
        **({"SOMLAB_PG_DATA": str(pg_data)} if pg_data else {}),
    )
    uri = f"http://127.0.0.1:{args.port}"
    storage = f"postgresql+psycopg://somlab@127.0.0.1:{args.pg_port}/somlab"
    servers = Servers(env, args.dir / "servers.out")
    servers.start()
    somlab = [sys.executable, "-m", "somlab.cli"]
    os.environ["PGPASSFILE"] = str(args.dir / "servers" / "pgpass")  # make servers' password
    worker_env = dict(os.environ, MLFLOW_TRACKING_URI=uri, OMP_NUM_THREADS="1")
    home = args.dir / "queue"
    home.mkdir()
    queued = subprocess.run(
        [*somlab, "reproduce", "--profile", args.profile, "--games", ",".join(games),
         "--storage", storage, "--workers", "0"],
        cwd=home, env=dict(worker_env, SOMLAB_HOME=str(home)), capture_output=True, text=True,
    )  # fmt: skip
    print(queued.stdout)
    if queued.returncode:
        print(queued.stderr[-2000:], file=sys.stderr)
        servers.stop()
        return 1
    t0 = time.time()
    procs = []
    for i in range(args.workers):
        wh = args.dir / f"worker{i}"
        wh.mkdir()
        out = open(wh / "worker.out", "w")
        procs.append(
            subprocess.Popen(
                [
                    *somlab,
                    "worker",
                    "--profile",
                    args.profile,
                    "--storage",
                    storage,
                    "--threads",
                    "1",
                ],
                cwd=wh,
                env=dict(worker_env, SOMLAB_HOME=str(wh)),
                stdout=out,
                stderr=subprocess.STDOUT,
            )  # fmt: skip
        )
    while time.time() - t0 < args.restart_after and any(p.poll() is None for p in procs):
        time.sleep(1)
    away = [time.time(), 0.0]
    servers.stop()
    time.sleep(args.away)
    servers.start()
    away[1] = time.time()
    gone = away[1] - away[0]
    print(f"servers stopped at {away[0] - t0:.0f} s and answering again {gone:.0f} s later")
    codes = [p.wait() for p in procs]
    wall = time.time() - t0
    print(f"workers exited {codes} after {wall / 60:.1f} min")
    try:
        report(args.profile, jobs, storage, uri, away)
    finally:
        servers.stop()
    return 0 if not any(codes) else 1


def report(profile: str, jobs, storage: str, uri: str, away: list[float]) -> None:
    from mlflow.tracking import MlflowClient

    from somlab.queue import open_storage

    study = _job_study(open_storage(storage), profile)
    client = MlflowClient(uri)
    done = finished_run_ids(study)
    keys = [t.user_attrs.get(JOB) for t in study.get_trials(deepcopy=False)]
    runs = {j.key: client.get_run(done[j.key]) for j in jobs if j.key in done}
    finished = [k for k, r in runs.items() if r.info.status == "FINISHED"]
    print(f"runs FINISHED: {len(finished)} of {len(jobs)} planned")
    exps = [e.experiment_id for e in client.search_experiments()]
    every = client.search_runs(exps, "", max_results=5000)
    by_job: dict[str, int] = {}
    for r in every:
        key = r.data.tags.get("somlab.job")
        if key:
            by_job[key] = by_job.get(key, 0) + 1
    twice = {k: n for k, n in by_job.items() if n > 1}
    print(f"jobs with more than one run: {len(twice)} {twice or ''}; tickets {len(keys)}")
    missing = repeated = checked = during = 0
    for job in jobs:
        if (
            job.kind != "train"
            or job.key not in runs
            or job.model in SCRIPTED_MODELS.get(job.game, ())
        ):
            continue
        run_id = runs[job.key].info.run_id
        for metric, want in expected_points(job).items():
            hist = sorted(client.get_metric_history(run_id, metric), key=lambda m: m.timestamp)
            got = [m.step for m in hist]
            checked += len(want)
            missing += len(set(want) - set(got))
            repeated += len(got) - len(set(got))
            if got != sorted(got):
                print(f"  {job.key} {metric}: steps out of order")
            during += sum(away[0] <= m.timestamp / 1000 <= away[1] for m in hist)
    print(
        f"metric points: {checked} expected, {missing} missing, {repeated} repeated; "
        f"{during} made while the servers were away (delivered after)"
    )
    pauses: dict[str, list[tuple[float, float]]] = {}
    for r in runs.values():
        pid = f"{r.data.tags.get('somlab.host')}:{r.data.tags.get('somlab.pid')}"
        pauses.setdefault(pid, []).append((r.info.start_time / 1000, r.info.end_time / 1000))
    for pid, spans in pauses.items():
        spans.sort()
        gaps = [b[0] - a[1] for a, b in zip(spans, spans[1:], strict=False)]
        if gaps:
            print(
                f"worker {pid}: {len(spans)} runs; pause between runs median "
                f"{statistics.median(gaps):.1f} s, longest {max(gaps):.1f} s"
            )


if __name__ == "__main__":
    sys.exit(main())
