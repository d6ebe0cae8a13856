"""Workers that share nothing but two servers: a real ``mlflow server`` (PostgreSQL backend
store, artifacts served by the server) and an Optuna study on the same PostgreSQL, as on a
cluster. Each worker process has its own ``SOMLAB_HOME`` and no shared files; checkpoints
travel through the server's artifact store.

Needs the throwaway PostgreSQL of ``.ci/postgres.sh`` (``SOMLAB_TEST_POSTGRES_URL``, as
``.ci/run`` sets it); skipped without it. The server starts once for the module, on
127.0.0.1 and a free port, with a database of its own, and is stopped at the end."""

from __future__ import annotations

import os
import shlex
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.request
import uuid
from pathlib import Path

import optuna
import pytest
from mlflow.tracking import MlflowClient
from optuna.trial import TrialState

from somlab.queue import open_storage
from somlab.study import TICKET, run_study
from tests.test_study_workers import TINY

PG_URL = os.environ.get("SOMLAB_TEST_POSTGRES_URL", "")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not PG_URL,
        reason="SOMLAB_TEST_POSTGRES_URL is unset; `bash .ci/postgres.sh CMD` runs CMD beside "
        "a throwaway PostgreSQL server (as .ci/run does)",
    ),
]
PG_CTL = os.environ.get("SOMLAB_TEST_POSTGRES_CTL", "")  # set by .ci/postgres.sh
SERVER_START_S = 300  # PostgreSQL schema migrations; ~90 s on a busy 2-core machine
WORKER_S = 600


def new_database(prefix: str) -> str:
    """A fresh database in the test server; its SQLAlchemy URL."""
    import psycopg
    from sqlalchemy.engine import make_url

    url = make_url(PG_URL)
    name = f"{prefix}_{uuid.uuid4().hex[:10]}"
    host = url.query.get("host")
    with psycopg.connect(
        dbname=url.database, user=url.username, host=host, autocommit=True
    ) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return url.set(database=name).render_as_string(hide_password=False)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class TrackingServer:
    """``mlflow server`` on its own database with ``--serve-artifacts``; it can be stopped
    and started again on the same store and port, as after a crash."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.port = free_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        self.store = new_database("mlflow")
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        log = open(self.folder / "server.log", "a")
        self.proc = subprocess.Popen(
            [
                str(Path(sys.executable).with_name("mlflow")),
                "server",
                "--backend-store-uri",
                self.store,
                "--artifacts-destination",
                str(self.folder / "artifacts"),
                "--serve-artifacts",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--workers",
                "1",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        log.close()
        deadline = time.time() + SERVER_START_S
        while not self.answers():
            assert self.proc.poll() is None, (self.folder / "server.log").read_text()[-3000:]
            assert time.time() < deadline, "the MLflow server did not come up"
            time.sleep(0.5)

    def answers(self) -> bool:
        try:
            with urllib.request.urlopen(f"{self.uri}/health", timeout=5) as answer:
                return answer.status == 200
        except OSError:
            return False

    def kill(self) -> None:
        """SIGKILL, as a crash: no clean shutdown."""
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


@pytest.fixture(scope="module")
def servers(tmp_path_factory):
    """``(tracking server, Optuna storage URL)``: the server, and a database for the
    studies."""
    server = TrackingServer(tmp_path_factory.mktemp("servers"))
    server.start()
    try:
        yield server, new_database("optuna")
    finally:
        server.kill()


@pytest.fixture
def on_servers(servers, tmp_path, monkeypatch):
    """This test process as one more machine: the servers, and a home of its own."""
    server, storage = servers
    uri = server.uri
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("SOMLAB_HOME", str(tmp_path / "here"))
    monkeypatch.chdir(tmp_path)
    yield uri, storage
    import mlflow

    mlflow.set_tracking_uri(None)


@pytest.fixture
def load(on_servers):
    """``load(name)``: the study, through one storage for the whole test. Each storage holds
    a pool of connections until it is collected: one storage per poll ran the server out of
    connections ("too many clients already") in CI."""
    storage = open_storage(on_servers[1])
    yield lambda name: optuna.load_study(study_name=name, storage=storage)
    storage.engine.dispose()


def start_worker(home: Path, uri: str, storage: str, study: str, *beat: str):
    """``somlab worker`` in a process of its own, with its own home."""
    home.mkdir(parents=True)
    env = dict(os.environ, SOMLAB_HOME=str(home), MLFLOW_TRACKING_URI=uri, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "somlab.cli", "worker", "--storage", storage, "--study", study]
    return subprocess.Popen(
        [*cmd, *beat],
        env=env,
        cwd=home,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def finish(proc) -> str:
    """Waits for a worker to exit 0; its output."""
    out, _ = proc.communicate(timeout=WORKER_S)
    assert proc.returncode == 0, out[-3000:]
    return out


def both_training(procs, load, name: str, client) -> list[str]:
    """Waits until two tickets run and both runs have logged a point; their run ids."""
    deadline = time.time() + WORKER_S
    while True:
        for proc in procs:
            assert proc.poll() is None, proc.stdout.read()
        study = load(name)
        ids = [t.user_attrs.get("run_id") for t in study.get_trials(states=(TrialState.RUNNING,))]
        if len(ids) == 2 and all(ids) and all(steps(client, i) for i in ids):
            return ids
        assert time.time() < deadline, "the runs did not start"
        time.sleep(0.2)


def study_runs(client, name: str) -> dict:
    exps = [e.experiment_id for e in client.search_experiments()]
    found = client.search_runs(exps, f"tags.`somlab.study` = '{name}'", max_results=1000)
    return {r.info.run_id: r for r in found}


def steps(client, run_id: str, metric: str = "train/reward") -> list[int]:
    history = sorted(client.get_metric_history(run_id, metric), key=lambda m: m.timestamp)
    return [m.step for m in history]


def test_four_workers_with_their_own_homes_drain_a_queue_of_twelve_runs(on_servers, load, tmp_path):
    uri, storage = on_servers
    name = f"t-{uuid.uuid4().hex[:12]}"
    run_study("inference", 12, 0, storage, name, episodes=16, overrides=TINY, prune=False)
    homes = [tmp_path / f"worker{i}" for i in range(4)]
    procs = [start_worker(h, uri, storage, name) for h in homes]
    for proc in procs:
        finish(proc)

    study = load(name)
    trials = study.get_trials()
    assert len(trials) == 12 and all(TICKET in t.user_attrs for t in trials)
    assert {t.state for t in trials} == {TrialState.COMPLETE}
    assert len({t.user_attrs[TICKET]["id"] for t in trials}) == 12
    assert len({t.user_attrs["pid"] for t in trials}) > 1, "one worker ran every trial"
    client = MlflowClient(uri)
    runs = study_runs(client, name)
    assert runs.pop(study.user_attrs["mlflow_parent_run"]).info.status == "FINISHED"
    assert sorted(t.user_attrs["run_id"] for t in trials) == sorted(runs)  # 12, none twice
    for run_id, run in runs.items():
        assert run.info.status == "FINISHED"
        assert steps(client, run_id) == [8, 16], "a metric point is missing or repeated"
        assert run.info.artifact_uri.startswith("mlflow-artifacts:")
    for home in homes:  # no store of its own: the worker wrote to the servers only
        assert not (home / "mlflow.db").exists() and not (home / "mlartifacts").exists()


def test_a_killed_workers_run_is_continued_by_another_from_the_servers_checkpoint(
    on_servers, load, tmp_path
):
    """Worker A is SIGKILLed after a checkpoint; worker B (another home, no shared files)
    finds the trial stale by its heartbeat, downloads the checkpoint from the server and
    continues the same MLflow run. The run ends equal to an uninterrupted run of the same
    config: parameters and every metric's history."""
    from somlab import tracking
    from somlab.config import RunConfig
    from somlab.runs import train_run

    uri, storage = on_servers
    name = f"t-{uuid.uuid4().hex[:12]}"
    over = dict(TINY, **{"train.checkpoint_every": 16})
    run_study(
        "inference",
        1,
        0,
        storage,
        name,
        episodes=64,
        overrides=over,
        prune=False,
        heartbeat_interval=1,
        grace_period=3,
    )
    beat = ("--heartbeat", "1", "--grace", "3")
    a = start_worker(tmp_path / "a", uri, storage, name, *beat)
    client = MlflowClient(uri)
    deadline = time.time() + WORKER_S
    run_id = None
    while time.time() < deadline:
        assert a.poll() is None, f"worker A ended before its kill:\n{a.stdout.read()}"
        study = load(name)
        running = study.get_trials(states=(TrialState.RUNNING,))
        run_id = running[0].user_attrs.get("run_id") if running else None
        if run_id and any(
            f.path.endswith("latest.pt") for f in client.list_artifacts(run_id, "checkpoints")
        ):
            break
        time.sleep(0.2)
    else:
        raise AssertionError("worker A wrote no checkpoint in time")
    a.send_signal(signal.SIGKILL)
    a.wait()
    killed_at = steps(client, run_id)
    assert client.get_run(run_id).info.status == "RUNNING"

    finish(start_worker(tmp_path / "b", uri, storage, name, *beat))

    study = load(name)
    first, retry = study.get_trials()
    assert (first.state, retry.state) == (TrialState.FAIL, TrialState.COMPLETE)
    assert retry.system_attrs.get("failed_trial") == first.number
    assert retry.user_attrs["run_id"] == run_id  # the same MLflow run, continued
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    assert max(killed_at) < steps(client, run_id)[-1] == 64
    assert steps(client, run_id) == sorted(set(steps(client, run_id)))

    config = RunConfig.from_dict(retry.user_attrs["config"])
    fresh, _ = train_run(config)  # the same config, never interrupted
    for metric in run.data.metrics:
        resumed = {m.step: m.value for m in client.get_metric_history(run_id, metric)}
        whole = {m.step: m.value for m in client.get_metric_history(fresh, metric)}
        if metric.startswith("perf/"):
            assert resumed.keys() == whole.keys(), metric  # timings differ, their steps not
        else:
            assert resumed == whole, metric
    _, resumed_state = tracking.load_checkpoint(run_id)
    _, fresh_state = tracking.load_checkpoint(fresh)
    assert_same_tensors(resumed_state["agents"], fresh_state["agents"])


def assert_same_tensors(a, b, path: str = "") -> None:
    import torch

    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b), path
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            assert_same_tensors(a[key], b[key], f"{path}/{key}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_tensors(x, y, f"{path}/{i}")
    else:
        assert a == b, path


def test_runs_train_through_a_tracking_server_outage_and_a_postgresql_crash(
    servers, on_servers, load, tmp_path
):
    """While two workers train, the tracking server is SIGKILLed for ~20 s, and meanwhile
    PostgreSQL, under both the Optuna study and the server's store, crashes
    (``pg_ctl stop -m immediate``) and starts again ~8 s later; then the server starts again
    on the same store. Both runs keep training (points made during the outage arrive late,
    with the time they were made; the workers' storage calls, the heartbeat included, wait
    for the database) and end FINISHED with every point once, in order; exactly the two
    tickets COMPLETE, none failed or re-run. (One test for both faults: each costs CI a
    server restart and two runs.)"""
    server, _ = servers
    uri, storage = on_servers
    name = f"t-{uuid.uuid4().hex[:12]}"
    episodes, every = 2048, 128  # a run may end during the outage: it then waits for it
    # compile off: a run of 256 batches compiles its kernels (train.compile=auto), and one
    # worker compiling for long while the other, warm from the disk cache, trained its whole
    # run failed this test (the runs must train side by side)
    over = dict(
        TINY, **{"train.log_every": every, "train.checkpoint_every": 1024, "train.compile": "off"}
    )
    beat = {"heartbeat_interval": 1, "grace_period": 60}  # the heartbeat meets the outage
    run_study(
        "inference", 2, 0, storage, name, episodes=episodes, overrides=over, prune=False, **beat
    )
    flags = ("--heartbeat", "1", "--grace", "60")
    procs = [start_worker(tmp_path / f"w{i}", uri, storage, name, *flags) for i in range(2)]
    client = MlflowClient(uri)
    ids = both_training(procs, load, name, client)
    server.kill()
    away = (time.time(), time.time() + 20)
    if PG_CTL:
        time.sleep(2)
        subprocess.run([*shlex.split(PG_CTL), "stop", "-m", "immediate"], check=True)
        time.sleep(8)
        subprocess.run([*shlex.split(PG_CTL), "start"], check=True)
    time.sleep(max(0.0, away[1] - time.time()))
    server.start()
    outs = [finish(proc) for proc in procs]

    for run_id in ids:
        run = client.get_run(run_id)
        assert run.info.status == "FINISHED"
        assert steps(client, run_id) == list(range(every, episodes + 1, every))
        made = [m.timestamp / 1000 for m in client.get_metric_history(run_id, "train/reward")]
        assert any(away[0] <= t <= away[1] for t in made), "no point was made during the outage"
    trials = load(name).get_trials()
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 2, "a ticket failed or re-ran"
    assert sorted(t.user_attrs["run_id"] for t in trials) == sorted(ids)
    if PG_CTL:
        assert any("database is unreachable" in out for out in outs), "no call met the crash"


class BreakingProxy:
    """A proxy in front of the tracking server that breaks the connection of the first
    request whose path contains ``path``: with a reset (RST) either ``before`` it reaches the
    server or ``after`` the server answered it, as a server closing an idle keep-alive
    connection or a load balancer dropping one does. Other requests pass, one per
    connection."""

    def __init__(self, upstream_port: int, path: str, when: str) -> None:
        self.upstream = ("127.0.0.1", upstream_port)
        self.path = path.encode()
        self.when = when
        self.broken = 0
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.uri = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:  # closed
                return
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    @staticmethod
    def _read_request(conn: socket.socket) -> bytes:
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = conn.recv(65536)
            if not chunk:
                return b""
            data += chunk
        head, body = data.split(b"\r\n\r\n", 1)
        length = 0
        for line in head.split(b"\r\n")[1:]:
            key, _, value = line.partition(b":")
            if key.strip().lower() == b"content-length":
                length = int(value)
        while len(body) < length:
            body += conn.recv(65536)
        return head + b"\r\n\r\n" + body

    @staticmethod
    def _closing(message: bytes) -> bytes:
        """``message`` with ``Connection: close``, so each connection carries one request."""
        head, _, body = message.partition(b"\r\n\r\n")
        lines = [
            line for line in head.split(b"\r\n") if not line.lower().startswith(b"connection:")
        ]
        return b"\r\n".join([*lines, b"Connection: close"]) + b"\r\n\r\n" + body

    def _serve(self, conn: socket.socket) -> None:
        with conn:
            request = self._read_request(conn)
            if not request:
                return
            breaks = self.path in request.split(b"\r\n", 1)[0] and not self.broken
            if breaks:
                self.broken += 1
            response = b""
            if not (breaks and self.when == "before"):
                with socket.create_connection(self.upstream) as up:
                    up.sendall(self._closing(request))
                    while chunk := up.recv(65536):
                        response += chunk
            if breaks:  # an RST instead of the answer
                conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                return
            conn.sendall(self._closing(response))

    def close(self) -> None:
        self.sock.close()


@pytest.mark.parametrize("when", ["before", "after"])
def test_a_run_is_made_once_when_its_creation_loses_the_connection(on_servers, monkeypatch, when):
    """CI failed once on a worker whose CreateRun met "Connection reset by peer": MLflow does
    not send a CreateRun again once it may have reached the server. somlab's runs are made
    once either way: sent again if the server never saw them, found if it made them."""
    from mlflow.exceptions import MlflowException

    from somlab import tracking
    from somlab.config import RunConfig

    uri, _ = on_servers
    server = MlflowClient(uri)
    port = int(uri.rsplit(":", 1)[1])
    game_exp = tracking.experiment_id("coin")

    # the fault, on MLflow's own client: it fails, and the run may exist all the same
    proxy = BreakingProxy(port, "/runs/create", when)
    plain = f"plain-{uuid.uuid4().hex[:8]}"
    with pytest.raises(MlflowException, match="Connection"):
        MlflowClient(proxy.uri).create_run(game_exp, run_name=plain)
    made = server.search_runs([game_exp], f"attributes.run_name = '{plain}'")
    assert len(made) == (1 if when == "after" else 0)
    proxy.close()

    proxy = BreakingProxy(port, "/runs/create", when)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", proxy.uri)
    config = RunConfig(game="coin", model="nom", seed=0, episodes=8)
    name = f"once-{uuid.uuid4().hex[:8]}"
    run = tracking.TrainingRun(config, run_name=name)
    run.end()
    proxy.close()
    assert proxy.broken == 1
    found = server.search_runs([game_exp], f"attributes.run_name = '{name}'")
    assert [r.info.run_id for r in found] == [run.run_id]
    assert found[0].info.status == "FINISHED"
    assert found[0].data.tags["model"] == "nom"
    assert found[0].data.tags["mlflow.user"]  # the tags mlflow.start_run adds itself
    assert found[0].data.params["seed"] == "0"
