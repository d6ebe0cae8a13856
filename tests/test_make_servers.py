"""``make servers`` (tools/servers.sh): a lasting PostgreSQL and an MLflow tracking server for
people. A run logged through them is still there after the servers stop and start again; a
second instance on the same data refuses (exit 2) and stops nothing of the first. PostgreSQL
lets in no one without the generated password (kept in a 0600 file), and its role
``somlab`` is no superuser."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import psycopg
import pytest
from mlflow.tracking import MlflowClient

from tests.test_servers import SERVER_START_S, free_port

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not (shutil.which("initdb") or list(Path("/usr/lib/postgresql").glob("*/bin/initdb"))),
        reason="no PostgreSQL server binaries",
    ),
]


class Servers:
    """One ``bash tools/servers.sh`` in its own session, on the given ports and folders."""

    def __init__(self, env: dict[str, str], log: Path) -> None:
        self.env, self.log = env, log
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        with open(self.log, "w") as out:
            self.proc = subprocess.Popen(
                ["bash", "tools/servers.sh"],
                cwd=ROOT,
                env=self.env,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        deadline = time.time() + SERVER_START_S
        while "Ctrl-C stops both servers" not in self.log.read_text():
            assert self.proc.poll() is None, self.log.read_text()[-3000:]
            assert time.time() < deadline, "the servers did not come up"
            time.sleep(0.5)

    def answers(self) -> bool:
        try:
            url = f"http://127.0.0.1:{self.env['PORT']}/health"
            with urllib.request.urlopen(url, timeout=5) as answer:
                return answer.status == 200
        except OSError:
            return False

    def stop(self) -> int:
        """SIGTERM, as Ctrl-C's trap: the script stops both servers, then exits."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=120)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        pid = Path(self.env["SOMLAB_SERVERS"]) / "mlflow.pid"  # the server's own session
        if pid.exists():
            try:
                os.killpg(int(pid.read_text()), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass


@pytest.fixture
def folders(tmp_path):
    # PostgreSQL's data where its user (as root: `postgres`) can reach it; pytest's own
    # temporary folders are private to root
    pg = Path(tempfile.mkdtemp(prefix="somlab-make-servers-", dir="/tmp"))
    pg.chmod(0o755)
    yield tmp_path, pg
    shutil.rmtree(pg, ignore_errors=True)


def psql(*args: str, user: str | None = None) -> subprocess.CompletedProcess:
    """``psql -w`` (never asks for a password) as ``user`` (root only), with no password
    file or password in its environment."""
    binary = shutil.which("psql") or str(next(Path("/usr/lib/postgresql").glob("*/bin/psql")))
    env = {k: v for k, v in os.environ.items() if k not in ("PGPASSFILE", "PGPASSWORD")}
    env["PGPASSFILE"] = "/nonexistent"
    command = [binary, "-w", "-tA", *args]
    if user is not None:
        command = ["runuser", "-u", user, "--", *command]
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=60, cwd="/")


def check_password_login(env: dict[str, str]) -> None:
    """Nobody gets in without the password; with it, ``somlab`` owns its databases but is no
    superuser (so no ``copy ... from program``); a worker reads the password file."""
    passfile = Path(env["SOMLAB_SERVERS"]) / "pgpass"
    assert passfile.stat().st_mode & 0o777 == 0o600
    port = env["PG_PORT"]
    target = ["-h", "127.0.0.1", "-p", port, "-U", "somlab", "-d", "somlab", "-c", "select 1"]
    for user in ("nobody", None) if os.getuid() == 0 else (None,):
        refused = psql(*target, user=user)
        assert refused.returncode != 0, refused.stdout
        assert "password" in refused.stderr, refused.stderr  # "no password supplied"
    for user in ("postgres", "somlab"):  # no way in over TCP but `somlab` to its databases
        other = psql("-h", "127.0.0.1", "-p", port, "-U", user, "-d", "postgres", "-c", "select 1")
        assert other.returncode != 0 and "no pg_hba.conf entry" in other.stderr, other.stderr

    password = passfile.read_text().strip().split(":")[-1]
    url = f"host=127.0.0.1 port={port} user=somlab password={password}"
    with psycopg.connect(url + " dbname=somlab", autocommit=True) as conn:
        assert (
            conn.execute("select rolsuper from pg_roles where rolname = 'somlab'").fetchone()[0]
            is False
        )
        with pytest.raises(psycopg.errors.InsufficientPrivilege):
            conn.execute("create temp table out (line text); copy out from program 'id'")
    with psycopg.connect(url + " dbname=mlflow") as conn:
        owner = conn.execute(
            "select pg_get_userbyid(datdba) from pg_database where datname = current_database()"
        ).fetchone()[0]
        assert owner == "somlab"

    home = Path(env["SOMLAB_SERVERS"]).parent / "queue-home"
    (home / "servers").mkdir(parents=True)
    shutil.copy(passfile, home / "servers" / "pgpass")  # a worker given a copy of the file
    (home / "servers" / "pgpass").chmod(0o600)
    queue = f"postgresql+psycopg://somlab@127.0.0.1:{port}/somlab"
    script = (
        "import optuna, sys; from somlab.queue import open_storage; "
        "optuna.create_study(study_name='login', storage=open_storage(sys.argv[1])); print('ok')"
    )
    no_file = {k: v for k, v in os.environ.items() if k not in ("PGPASSFILE", "PGPASSWORD")}
    worker = subprocess.run(
        [sys.executable, "-c", script, queue], env={**no_file, "SOMLAB_HOME": str(home)},
        capture_output=True, text=True, timeout=300, cwd=home,
    )  # fmt: skip
    assert worker.returncode == 0 and worker.stdout.strip() == "ok", worker.stderr[-2000:]


def test_make_servers_keeps_the_runs_and_refuses_a_second_instance(folders):
    tmp_path, pg = folders
    env = {
        **os.environ,
        "HOST": "127.0.0.1",
        "PORT": str(free_port()),
        "PG_PORT": str(free_port()),
        "SOMLAB_SERVERS": str(tmp_path / "servers"),
        "SOMLAB_PG_DATA": str(pg / "data"),
        "MLFLOW": str(Path(sys.executable).with_name("mlflow")),
    }
    servers = Servers(env, tmp_path / "servers.out")
    try:
        servers.start()
        check_password_login(env)
        home = tmp_path / "worker"
        home.mkdir()
        worker = {
            **os.environ,
            "MLFLOW_TRACKING_URI": f"http://127.0.0.1:{env['PORT']}",
            "SOMLAB_HOME": str(home),
        }
        train = subprocess.run(
            [sys.executable, "-m", "somlab.cli", "train", "--game", "coin", "--model", "nom",
             "--episodes", "16"],
            env=worker, cwd=home, capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        assert train.returncode == 0, train.stderr[-2000:]
        run_id = train.stdout.strip().splitlines()[-1].split()[-1]

        second = {**env, "PORT": str(free_port()), "PG_PORT": str(free_port())}
        refused = subprocess.run(
            ["bash", "tools/servers.sh"], cwd=ROOT, env=second, capture_output=True,
            text=True, timeout=120,
        )  # fmt: skip
        assert refused.returncode == 2, refused.stderr
        assert "already runs" in refused.stderr and servers.answers()

        assert servers.stop() == 130
        assert not servers.answers()
        servers.start()  # the same data: the run and its checkpoint are there
        client = MlflowClient(worker["MLFLOW_TRACKING_URI"])
        run = client.get_run(run_id)
        assert run.info.status == "FINISHED"
        assert run.info.artifact_uri.startswith("mlflow-artifacts:")
        assert "checkpoints" in [a.path for a in client.list_artifacts(run_id)]
        assert servers.stop() == 130
    finally:
        servers.kill()
        if (pg / "data" / "postmaster.pid").exists():  # a failed test's PostgreSQL
            ctl = next(Path("/usr/lib/postgresql").glob("*/bin/pg_ctl"), None)
            stop = [str(ctl or "pg_ctl"), "-D", str(pg / "data"), "-m", "immediate", "stop"]
            if os.getuid() == 0:
                stop = ["runuser", "-u", "postgres", "--", *stop]
            subprocess.run(stop, capture_output=True, timeout=60)
