"""experiments/sittings.py on a real MLflow store with made-up times: a reproduction's
wall-clock is the time in which some run of its profile ran, cut where the runs stopped
logging, less the pauses it is told of."""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys
from pathlib import Path

from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from tests.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "experiments" / "sittings.py"
T0 = 1_800_000_000.0  # seconds; a made-up day
MIN = 60.0


def add_run(
    client, exp, profile, start_min, points_min, end_min, status="FINISHED", kind="train", tags=()
):
    run = client.create_run(
        exp,
        start_time=int((T0 + start_min * MIN) * 1000),
        tags={"somlab.profile": profile, "somlab.type": kind, **dict(tags)},
    )
    metrics = [
        Metric("coin/train/reward", 1.0, int((T0 + t * MIN) * 1000), i)
        for i, t in enumerate(points_min)
    ]
    if metrics:
        client.log_batch(run.info.run_id, metrics=metrics)
    end = int((T0 + end_min * MIN) * 1000) if end_min is not None else None
    client.set_terminated(run.info.run_id, status, end_time=end)


def script():
    return load_script("sittings")


def sittings(home: Path, *args: str) -> subprocess.CompletedProcess:
    """The script's main on ``home`` in this process (a process each costs seconds of
    imports; :func:`test_bad_input_is_one_line_and_exit_2` runs it as a command once)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = script().main([str(home), *args])
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def test_sittings_sum_the_time_runs_ran_and_leave_out_gaps_and_pauses(tmp_path):
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp = client.create_experiment("coin")
    every = [2 * i for i in range(16)]  # a point every 2 min, 0..30
    # sitting 1: 0..30 min, run A; a second run B beside it, 10..30
    add_run(client, exp, "overnight", 0, every, 30)
    add_run(client, exp, "overnight", 10, [10 + 2 * i for i in range(11)], 30)
    # run C killed at the end of sitting 1 (last point at 40), continued 100 min later in
    # the same run (points 140..160) and finished at 160: sitting 2 is 140..160
    add_run(client, exp, "overnight", 30, [32, 34, 36, 38, 40, 140, 142, 150, 160], 160)
    add_run(client, exp, "overnight", 160, [], 161, kind="eval")  # an evaluation: 160..161
    add_run(client, exp, "quick", 500, [502, 504], 506)  # another profile: not counted
    # few points and one long stop: the stop (600 min) is not taken for its usual gap
    add_run(client, exp, "quick", 1000, [1002, 1600], 1601)

    out = sittings(tmp_path, "--gap", "600")
    assert out.returncode == 0, out.stderr
    assert "2 sitting(s): 1.02 h with runs running" in out.stdout  # 40 + 21 min
    assert "1.02 h of reproduction" in out.stdout
    # run-hours: A 30 + B 20 + C 10 + 20 + the evaluation 1 = 81 min, 2 at once: 40.5 min
    assert "1.35 h of runs (run-hours, less the pauses): 0.68 h with 2 running" in out.stdout
    first = next(line for line in out.stdout.splitlines() if line.startswith("1 "))
    assert first.split()[-2:] == ["h", "1.5"]  # 60 run-min in its 40 min
    assert "1.35 h with 1 running" in sittings(tmp_path, "--gap", "600", "--workers", "1").stdout

    pauses = tmp_path / "pauses.txt"
    pauses.write_text(
        "# stopped for a benchmark\n"
        f"{iso(20)} {iso(26)} bench\n"  # 6 min inside sitting 1
        f"{iso(24, '+01:00')} {iso(28, '+01:00')} overlaps the one before: 2 more min\n"
        f"{iso(60)} {iso(90)} inside the gap: already left out\n"
    )
    out = sittings(tmp_path, "--gap", "600", "--pauses", str(pauses))
    assert out.returncode == 0, out.stderr
    assert "1.02 h with runs running, 0.13 h of it paused on purpose, 0.88 h" in out.stdout
    assert "1.08 h of runs" in out.stdout  # A and B both ran in the 8 paused minutes: 81 - 16

    quick = sittings(tmp_path, "--profile", "quick", "--gap", "600").stdout
    assert "3 sitting(s): 0.15 h" in quick  # 6 + 2 + 1 min

    # two scripted runs a minute apart, one worker moving from one to the next: one sitting
    add_run(client, exp, "tiny", 2000, [], 2001, kind="eval")
    add_run(client, exp, "tiny", 2002, [], 2003, kind="eval")
    assert "1 sitting(s): 0.05 h" in sittings(tmp_path, "--profile", "tiny").stdout
    apart = sittings(tmp_path, "--profile", "tiny", "--join", "30").stdout
    assert "2 sitting(s): 0.03 h" in apart  # 1 + 1 min

    # a run brought in by somlab import: its timestamps are made up, so it is left out
    add_run(client, exp, "tiny", 3000, [3001], 3100, tags={"somlab.imported_from": "abc"})
    out = sittings(tmp_path, "--profile", "tiny").stdout
    assert "left out 1 imported runs" in out and "1 sitting(s): 0.05 h" in out


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    client.create_experiment("coin")
    out = subprocess.run(  # as a command: the exit status and the one line
        [sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0
    assert "no run of profile 'overnight'" in out.stderr
    bad = tmp_path / "pauses.txt"
    bad.write_text("yesterday today\n")
    out = sittings(tmp_path, "--pauses", str(bad))
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0
    assert "pauses.txt:1" in out.stderr
    out = sittings(tmp_path, "--workers", "0")
    assert out.returncode == 2 and "--workers must be at least 1" in out.stderr


def iso(minutes: float, zone: str = "") -> str:
    """``T0 + minutes`` in ISO 8601: UTC without a zone, or the same instant at ``zone``."""
    from datetime import UTC, datetime, timedelta, timezone

    t = datetime.fromtimestamp(T0 + minutes * MIN, UTC)
    if not zone:
        return t.strftime("%Y-%m-%dT%H:%M:%S")
    hours = int(zone[1:3]) * (1 if zone[0] == "+" else -1)
    return t.astimezone(timezone(timedelta(hours=hours))).isoformat(timespec="seconds")


def test_rates_show_each_run_s_median_logged_rate_in_each_sitting(tmp_path):
    """A run that trained in two sittings, slower in the first (shared with other work):
    its row gives the median of the rates it logged in each, and their count."""
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp = client.create_experiment("door")
    run = client.create_run(
        exp,
        start_time=int(T0 * 1000),
        tags={"somlab.profile": "overnight", "somlab.type": "train", "mlflow.runName": "spp-s0"},
    )
    client.log_param(run.info.run_id, "game", "door")
    shared, quiet = [120.0, 126.0, 122.0], [182.0, 184.0]
    times = [2, 4, 6, 200, 202]  # minutes: sitting 1 is 0..6, sitting 2 200..202
    client.log_batch(
        run.info.run_id,
        metrics=[
            Metric("perf/interval_episodes_per_s", v, int((T0 + t * MIN) * 1000), i)
            for i, (t, v) in enumerate(zip(times, shared + quiet, strict=True))
        ],
    )
    client.set_terminated(run.info.run_id, "FINISHED", end_time=int((T0 + 202 * MIN) * 1000))
    add_run(client, exp, "overnight", 0, [1, 3], 5, kind="eval")  # logs no rates: no row

    out = sittings(tmp_path, "--rates")
    assert out.returncode == 0, out.stderr
    assert "2 sitting(s)" in out.stdout
    row = next(line for line in out.stdout.splitlines() if line.startswith("door/spp-s0"))
    assert row.split()[1:] == ["122", "(3)", "183", "(2)"]
    assert sum(line.startswith("door/") for line in out.stdout.splitlines()) == 1
    assert "episodes/s" not in sittings(tmp_path).stdout  # only when asked
