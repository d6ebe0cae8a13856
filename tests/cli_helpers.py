"""Running somlab's command line from tests: in-process (:func:`main_exit`) or as a child
process (:func:`run_somlab`) in a project folder of its own (:func:`somlab_home_at`), the
check every refused command must pass (:func:`assert_one_line_error`), and config
overrides as options (:func:`set_options`)."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

MODULE = (sys.executable, "-m", "somlab.cli")
"""``python -m somlab.cli``: the command line of this interpreter, installed or not."""
CONSOLE_SCRIPT = (str(Path(sys.executable).with_name("somlab")),)
"""The ``somlab`` console script that installing the package puts beside the interpreter."""


def main_exit(argv: list[str]) -> int:
    """``somlab argv`` in this process; its exit status, argparse's ``SystemExit`` included."""
    from somlab import cli  # here: the tests that only start child processes never import it

    try:
        return cli.main(argv)
    except SystemExit as stop:
        return stop.code


def set_options(*assignments: str) -> list[str]:
    """``--set KEY=VALUE`` for each of ``assignments``, in order: the command line's config
    overrides."""
    return [option for assignment in assignments for option in ("--set", assignment)]


@contextmanager
def somlab_home_at(home: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """``SOMLAB_HOME`` and the cwd at ``home`` for the block, with no MLFLOW_TRACKING_URI.

    The empty value counts as unset for somlab and makes ``monkeypatch`` restore the
    variable that ``mlflow.set_tracking_uri`` (called by ``somlab.tracking.setup``) writes;
    MLflow's own choice of store is reset when the block ends. The test's own monkeypatch,
    so that a test which points SOMLAB_HOME elsewhere is undone in order."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "")
    monkeypatch.setenv("SOMLAB_HOME", str(home))
    monkeypatch.chdir(home)
    try:
        yield home
    finally:
        mlflow = sys.modules.get("mlflow")
        if mlflow is not None:
            mlflow.set_tracking_uri(None)


def somlab_env(home: Path, **env: str) -> dict[str, str]:
    """This process's environment for a child ``somlab`` in ``home``: no
    MLFLOW_TRACKING_URI, ``SOMLAB_HOME=home``, one thread per op (tiny networks; avoids
    oversubscribing the CPUs), then ``env``."""
    full = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    full.update(SOMLAB_HOME=str(home), OMP_NUM_THREADS="1", **env)
    return full


def run_somlab(
    home: Path,
    *args: str,
    program: tuple[str, ...] = MODULE,
    timeout: float = 300,
    **env: str,
) -> subprocess.CompletedProcess:
    """``somlab *args`` as a child process in ``home`` (its cwd and :func:`somlab_env`),
    output captured as text."""
    return subprocess.run(
        [*program, *args],
        cwd=home,
        env=somlab_env(home, **env),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def assert_one_line_error(code: int | None, stderr: str, needle: str = "") -> None:
    """A refused command: exit status 2 and exactly one line on stderr, somlab's
    ``somlab: error: ...``, which names ``needle``."""
    assert code == 2, f"exit {code}; stderr:\n{stderr}"
    lines = stderr.splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{stderr}"
    assert lines[0].startswith("somlab: error: "), lines[0]
    assert needle in lines[0], lines[0]
