"""What a person sees: the MLflow UI and optuna-dashboard on a small store, and a committed
replay page, screenshotted in headless Chromium (Debian's ``chromium`` package:
``apt-get install -y chromium``).

    .venv/bin/python experiments/screenshots.py                  # build a store, shoot
    .venv/bin/python experiments/screenshots.py --home /tmp/store  # reuse (or build) a store
    .venv/bin/python experiments/screenshots.py --only-replay    # the replay page alone

Without ``--home`` the store is built in a temporary folder and removed at the end; with
``--home DIR`` it is built there unless ``DIR/mlflow.db`` exists already. Building it takes
a few minutes on two cores: ``somlab reproduce --profile smoke --workers 1`` (training runs,
evaluations and a report run with REPORT.md and the figures), one short ``ninf`` study, and
a one-episode GIF replay of a SOM run. Then ``make ui`` and ``make dashboard`` serve it on
free ports (``PORT=``, ``DASHBOARD_PORT=``), and Chromium saves one PNG per view into
``--out`` (default docs/results/screenshots): the views below, the report run's
``REPORT.md`` in a window tall enough for its summary table (with a warning when a table row
holds HTML, which MLflow's viewer and GitHub show as text), its ``REPORT.html`` (the same
report as one page, :mod:`analysis.report_page`) downloaded and opened as a file, and each
of its figures; a metric or image view whose main panel comes out blank is shot again with
more time. The
servers are stopped whatever happens. The replay page (``--replay``, default the committed
docs/results/replays/coin_som_s0_3m_episode3.html, drawn by ``somlab replay`` from a 3M
network) is shot at the frames of ``--replay-frames``: a copy of the page that opens on
that frame, as its slider shows it. docs/results/screenshots/README.md says what each PNG
shows.

The MLflow UI is a single-page app with hash routes: ``#/experiments/E`` (the runs),
``#/experiments/E/runs/R`` (a run's overview and description), ``.../model-metrics`` (its
metric charts, against the step, which somlab sets to the episode count) and
``.../artifacts/PATH`` (the artifact view with PATH selected).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

from mlflow.tracking import MlflowClient

REPO = Path(__file__).resolve().parent.parent
SOMLAB = REPO / ".venv" / "bin" / "somlab"
WINDOW = "1600,1000"
REPORT_WINDOW = "1600,2200"  # REPORT.md: the summary table and its claims, not just the title
REPLAY_PAGE = REPO / "docs" / "results" / "replays" / "coin_som_s0_3m_episode3.html"
REPLAY_FRAMES = "1,3,14,20"  # episode 3: no t_inf yet, agent 1's t_inf, the coins it takes
START_TIMEOUT_S = 600  # the MLflow UI starts four workers: minutes on a busy machine
CONTENT_BOX = (470, 250, 1160, 950)  # the MLflow UI's main panel in a 1600x1000 window
TRIES = 3  # a chart or an image artifact not drawn yet: shot again, with twice the time


def somlab(home: Path, *args: str) -> None:
    """Runs ``somlab ARGS`` on the store ``home``, its output into ``home/build.log``."""
    print("  somlab", " ".join(args), flush=True)
    with open(home / "build.log", "a") as log:
        subprocess.run(
            [str(SOMLAB), *args], cwd=home, env=store_env(home), stdout=log, stderr=log, check=True
        )


def store_env(home: Path) -> dict[str, str]:
    """The environment that points somlab, ``make ui`` and ``make dashboard`` at ``home``."""
    env = {
        k: v for k, v in os.environ.items() if k not in ("MLFLOW_TRACKING_URI", "OPTUNA_STORAGE")
    }
    env["SOMLAB_HOME"] = str(home)
    # uvicorn kills a worker that has not answered its health check within 5 s: on a busy
    # machine the MLflow UI's workers take longer to start, and it then never answers
    env.setdefault("UVICORN_TIMEOUT_WORKER_HEALTHCHECK", "120")
    return env


def build_store(home: Path) -> None:
    """A reproduction at the smoke profile, one short study and one replay, in ``home``."""
    home.mkdir(parents=True, exist_ok=True)
    somlab(home, "reproduce", "--profile", "smoke", "--workers", "1")
    somlab(
        home,
        "study",
        "ninf",
        "--trials",
        "2",
        "--episodes",
        "16",
        "--set",
        "train.batch_size=8",
        "--set",
        "net.hidden_size=8",
        "--set",
        "train.log_every=8",
    )
    som = som_run(client_of(home))
    somlab(home, "replay", som.info.run_id, "--episodes", "1", "--format", "gif")


def client_of(home: Path) -> MlflowClient:
    return MlflowClient(f"sqlite:///{home / 'mlflow.db'}")


def experiment(client: MlflowClient, name: str) -> str:
    exp = client.get_experiment_by_name(name)
    if exp is None:
        sys.exit(f"the store has no experiment {name!r}: build it again (no --home)")
    return exp.experiment_id


def som_run(client: MlflowClient):
    """The Coin SOM training run of the reproduction (a study's trials are SOM runs too)."""
    runs = client.search_runs(
        [experiment(client, "coin")],
        "tags.`somlab.type` = 'train' and params.model = 'som' and tags.`somlab.profile` = 'smoke'",
        order_by=["attributes.start_time ASC"],
    )
    if not runs:
        sys.exit("the store has no Coin SOM training run of the smoke profile")
    return runs[0]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``make TARGET`` on a free port (``PORT_VAR=port``) serving the store ``home``, in its
    own process group so that ``make`` and the server stop together."""

    def __init__(self, target: str, port_var: str, home: Path, probe: str) -> None:
        self.target, self.probe = target, probe
        port = free_port()
        self.url = f"http://127.0.0.1:{port}"
        self.log = home / f"{target}.log"
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen(
                ["make", "--no-print-directory", target, "HOST=127.0.0.1", f"{port_var}={port}"],
                cwd=REPO,
                env=store_env(home),
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )

    def wait(self) -> str:
        """Its URL, once ``probe`` answers 200."""
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if self.proc.poll() is not None:
                sys.exit(f"make {self.target} exited with {self.proc.returncode}: see {self.log}")
            with contextlib.suppress(OSError):
                with urllib.request.urlopen(self.url + self.probe, timeout=5) as reply:
                    if reply.status == 200:
                        print(f"  make {self.target}: {self.url}", flush=True)
                        return self.url
            if time.monotonic() > deadline:
                sys.exit(
                    f"make {self.target} did not answer on {self.url} within "
                    f"{START_TIMEOUT_S} s: see {self.log}"
                )
            time.sleep(1)

    def stop(self) -> None:
        stop(self.proc.pid)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=5)


@contextlib.contextmanager
def served(home: Path) -> Iterator[tuple[str, str]]:
    """``make ui`` and ``make dashboard`` on ``home``, started together (each takes minutes
    on a busy machine), until both answer: their URLs; both stopped on the way out."""
    servers = []
    try:
        servers.append(Server("ui", "PORT", home, "/health"))
        servers.append(Server("dashboard", "DASHBOARD_PORT", home, "/api/studies"))
        yield servers[0].wait(), servers[1].wait()
    finally:
        for server in servers:
            server.stop()


def stop(group: int) -> None:
    """Ends the process group ``group``: SIGTERM, and SIGKILL for what is left after 15 s
    (the MLflow UI's uvicorn waits on its workers, and ``make`` exits before them)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(group, signal.SIGTERM)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and group_alive(group):
        time.sleep(0.5)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(group, signal.SIGKILL)


def group_alive(group: int) -> bool:
    """Whether a process of the group ``group`` is still running (zombies do not count)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if fields[0] != "Z" and int(fields[2]) == group:
                return True
    return False


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if path := shutil.which(name):
            return path
    sys.exit("no Chromium: apt-get install -y chromium")


def shoot(url: str, png: Path, profile: Path, budget_ms: int = 15000, window: str = WINDOW) -> None:
    """Saves ``url`` as seen by a headless Chromium of ``window`` (width,height; default
    1600x1000) after ``budget_ms`` of page time (the single-page apps fetch their data after
    the first paint)."""
    subprocess.run(
        [
            chromium(),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            "--no-first-run",
            f"--user-data-dir={profile}",
            f"--window-size={window}",
            f"--virtual-time-budget={budget_ms}",
            f"--screenshot={png}",
            url,
        ],
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        timeout=600,  # a busy machine takes minutes to run the MLflow UI's scripts
    )
    print(f"  {png.name}: {url}", flush=True)


def blank(png: Path) -> bool:
    """Whether the MLflow UI's main panel in ``png`` is (nearly) empty: under 0.5% of its
    pixels dark (grey level under 160; a drawn chart, figure or GIF has 2% and more). On a
    busy machine the metric charts (spinners) and an image artifact (nothing, or MLflow's
    light grey loading skeleton: grey 232 and lighter, 7% of the panel) can still be loading
    when the page time runs out."""
    from PIL import Image

    with Image.open(png) as image:
        counts = image.convert("L").crop(CONTENT_BOX).histogram()
    return sum(counts[:160]) / sum(counts) < 0.005


def shoot_drawn(url: str, png: Path, profile: Path, budget_ms: int) -> None:
    """:func:`shoot`, again with twice the page time while the main panel comes out
    blank (up to :data:`TRIES` shots); a warning if it still is."""
    for attempt in range(1, TRIES + 1):
        shoot(url, png, profile, budget_ms)
        if not blank(png):
            return
        if attempt < TRIES:
            budget_ms *= 2
            print(f"  {png.name}: the main panel is empty; again with {budget_ms} ms", flush=True)
    print(f"  warning: {png.name} is still empty after {TRIES} shots", flush=True)


def views(client: MlflowClient) -> dict[str, str]:
    """Each screenshot's file name and the MLflow UI route it shows."""
    coin = experiment(client, "coin")
    som = som_run(client)
    runs = f"#/experiments/{coin}/runs/{som.info.run_id}"
    replays = [a.path for a in client.list_artifacts(som.info.run_id, "replays")]
    gif = next((p for p in replays if p.endswith(".gif")), "replays")
    report_exp = experiment(client, "report")
    report = report_run(client)
    if report is None:
        sys.exit("the store has no report run: the reproduction did not draw its figures")
    report_page = f"#/experiments/{report_exp}/runs/{report.info.run_id}"
    top = client.list_artifacts(report.info.run_id)
    figures = [a.path for a in top if a.path.endswith(".png")]
    for folder in (a.path for a in top if a.is_dir):  # the figures may sit in a folder
        pngs = client.list_artifacts(report.info.run_id, folder)
        figures += [a.path for a in pngs if a.path.endswith(".png")]
    pages = {
        "01-experiments.png": "#/experiments",
        "02-coin-runs.png": f"#/experiments/{coin}/runs",
        "03-som-run-overview.png": runs,
        "04-som-run-metrics.png": f"{runs}/model-metrics",
        "05-som-run-replay-gif.png": f"{runs}/artifacts/{gif}",
        "06-report-run-report-md.png": f"{report_page}/artifacts/REPORT.md",
    }
    for figure in sorted(figures):
        pages[f"07-report-run-{Path(figure).stem}.png"] = f"{report_page}/artifacts/{figure}"
    return pages


def report_run(client: MlflowClient):
    """The store's report run (the smoke reproduction's), or None."""
    (report,) = client.search_runs([experiment(client, "report")], max_results=1) or [None]
    return report


def report_html_rows(client: MlflowClient) -> list[str]:
    """The rows of the report run's REPORT.md tables that hold HTML (``<br>``, a tag):
    MLflow's Markdown viewer and GitHub show it as text (issue #31 item 4)."""
    report = report_run(client)
    with tempfile.TemporaryDirectory() as tmp:
        text = Path(client.download_artifacts(report.info.run_id, "REPORT.md", tmp)).read_text()
    tag = re.compile(r"</?[A-Za-z][A-Za-z0-9]*(\s[^<>]*)?/?>")
    return [line for line in text.splitlines() if line.startswith("|") and tag.search(line)]


def shoot_replay(page: Path, frames: list[int], out: Path, profile: Path) -> None:
    """Shoots the replay page ``page`` at each 1-based frame of ``frames``: a copy of the
    page that opens on that frame (its script ends with ``show(0);``), as its slider shows
    it; ``1N-replay-page-frameKK.png``."""
    text = page.read_text()
    if text.count("\nshow(0);") != 1:
        sys.exit(f"{page}: no single 'show(0);' to open another frame (the page changed)")
    last = int(re.search(r'id="step" min="0" max="(\d+)"', text).group(1)) + 1
    for n, frame in enumerate(frames):
        if not 1 <= frame <= last:
            sys.exit(f"--replay-frames: frame {frame} is not in 1..{last} of {page.name}")
        copy = profile / f"replay-frame{frame:02d}.html"
        copy.write_text(text.replace("\nshow(0);", f"\nshow({frame - 1});"))
        shoot(copy.as_uri(), out / f"{11 + n}-replay-page-frame{frame:02d}.png", profile, 5000)


def study_parent(client: MlflowClient) -> tuple[str, str]:
    """The ninf study's parent run: its experiment and its id."""
    for name in ("coin", "recipe", "door"):
        exp = client.get_experiment_by_name(name)
        if exp is None:
            continue
        found = client.search_runs(
            [exp.experiment_id], "tags.`somlab.type` = 'study'", max_results=1
        )
        if found:
            return exp.experiment_id, found[0].info.run_id
    sys.exit("the store has no study parent run")


def study_id(dashboard: str, name: str) -> int:
    """The id optuna-dashboard gives the study ``name`` (the journal also holds the
    reproduction's queue, a study of its own)."""
    with urllib.request.urlopen(f"{dashboard}/api/studies", timeout=30) as reply:
        studies = json.load(reply)["study_summaries"]
    for study in studies:
        if study["study_name"] == name:
            return study["study_id"]
    sys.exit(f"optuna-dashboard lists no study {name!r}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=REPO / "docs" / "results" / "screenshots",
        help="folder for the PNGs (default docs/results/screenshots)",
    )
    parser.add_argument(
        "--home",
        type=Path,
        default=None,
        help="the store (a SOMLAB_HOME) to show; built there when it has no mlflow.db "
        "(default: built in a temporary folder, removed afterwards)",
    )
    parser.add_argument(
        "--replay",
        type=Path,
        default=REPLAY_PAGE,
        help="the replay page (somlab replay --format html) to shoot "
        "(default docs/results/replays/coin_som_s0_3m_episode3.html)",
    )
    parser.add_argument(
        "--replay-frames",
        default=REPLAY_FRAMES,
        help=f"its frames to shoot, 1-based, comma-separated (default {REPLAY_FRAMES})",
    )
    parser.add_argument(
        "--only-replay", action="store_true", help="shoot the replay page only: no store"
    )
    args = parser.parse_args()
    chromium()  # fail before minutes of building
    frames = [int(f) for f in args.replay_frames.split(",") if f.strip()]
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="chromium-") as profile:
        shoot_replay(args.replay.resolve(), frames, args.out, Path(profile))
    if args.only_replay:
        print(f"screenshots in {args.out}")
        return
    with contextlib.ExitStack() as stack:
        if args.home is None:
            home = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="somlab-shots-")))
        else:
            home = args.home.resolve()
        if not (home / "mlflow.db").exists():
            print(f"building a store in {home}", flush=True)
            build_store(home)
        args.out.mkdir(parents=True, exist_ok=True)
        profile = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="chromium-")))
        with served(home) as (ui, dash):
            client = client_of(home)
            pages = views(client)
            study_exp, study_run = study_parent(client)
            pages["08-study-parent-run.png"] = f"#/experiments/{study_exp}/runs/{study_run}"
            for png, route in pages.items():
                # the UI opens in its GenAI mode (traces, "Evaluation runs"); somlab's runs
                # are the "Model training" mode's, which this query selects
                budget = 40000 if "metrics" in png else 15000  # the charts load last
                url = f"{ui}/{route}?workflowType=machine_learning"
                if "report-md" in png:
                    shoot(url, args.out / png, profile, budget, REPORT_WINDOW)
                elif "metrics" in png or "/artifacts/" in route:  # drawn after the page
                    shoot_drawn(url, args.out / png, profile, budget)
                else:
                    shoot(url, args.out / png, profile, budget)
            for row in report_html_rows(client):
                print(f"  warning: REPORT.md has HTML in a table row: {row[:120]}", flush=True)
            report = report_run(client)
            page = client.download_artifacts(report.info.run_id, "REPORT.html", str(profile))
            png = args.out / "06-report-run-report-html.png"
            shoot(Path(page).as_uri(), png, profile, 5000, REPORT_WINDOW)
            shoot(f"{dash}/dashboard", args.out / "09-dashboard-studies.png", profile)
            study = study_id(dash, "ninf")
            shoot(f"{dash}/dashboard/studies/{study}", args.out / "10-dashboard-study.png", profile)
    print(f"screenshots in {args.out}")


if __name__ == "__main__":
    main()
