"""The suite's time log (``SOMLAB_TEST_CPU_LOG``, tests/conftest.py) and its summary
(benchmarks/suite_time.py): a test that burns CPU in a child process is charged for it, and
the summary names the test process that finished first and how long before the end."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from benchmarks import suite_time

ROOT = Path(__file__).resolve().parents[1]

BURN = """
import subprocess, sys

def test_child_burns():
    subprocess.run([sys.executable, "-c", "x = 0\\nfor i in range(3_000_000): x += i"], check=True)

def test_nothing():
    pass
"""


def test_each_test_is_logged_with_its_childrens_cpu(tmp_path: Path) -> None:
    (tmp_path / "test_burn.py").write_text(BURN)
    (tmp_path / "conftest.py").write_text((ROOT / "tests" / "conftest.py").read_text())
    log = tmp_path / "cpu.tsv"
    env = {**os.environ, "SOMLAB_TEST_CPU_LOG": str(log), "PYTHONPATH": str(ROOT)}
    env.pop("PYTEST_XDIST_WORKER", None)
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
         "-o", "addopts=", str(tmp_path)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    tests = {t.node.split("::")[1]: t for t in suite_time.read(log)}
    assert set(tests) == {"test_child_burns", "test_nothing"}
    assert tests["test_child_burns"].children > 0.05
    assert tests["test_nothing"].children == 0
    assert {t.worker for t in tests.values()} == {"main"}


def test_the_summary_names_the_worker_that_finished_first(tmp_path: Path, capsys) -> None:
    log = tmp_path / "cpu.tsv"
    log.write_text(
        "tests/test_a.py::test_one\t10.0\t1.0\t8.0\tgw0\t1010.0\n"
        "tests/test_b.py::test_two\t30.0\t2.0\t0.0\tgw1\t1030.0\n"
        "tests/test_a.py::test_three\t5.0\t5.0\t0.0\tgw0\t1015.0\n"
    )
    assert suite_time.main([str(log), "--top", "1"]) == 0
    out = capsys.readouterr().out
    assert "3 tests in 30 s, 16 CPU s" in out
    assert (
        "gw0: 2 tests, busy 15 s, last ended 15 s in (15 s before the end): tests/test_a.py" in out
    )
    assert (
        "gw1: 1 tests, busy 30 s, last ended 30 s in (0 s before the end): tests/test_b.py" in out
    )
    assert "   30.0     2.0  tests/test_b.py::test_two" in out


def test_a_log_that_is_not_one_exits_2(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "cpu.tsv"
    bad.write_text("tests/test_a.py::test_one\t10.0\n")
    assert suite_time.main([str(bad)]) == 2
    assert (
        capsys.readouterr().err.strip() == f"suite_time: {bad}:1: expected 6 tab-separated fields"
    )
    assert suite_time.main([str(tmp_path / "missing.tsv")]) == 2


def test_every_group_named_longest_first_is_a_test_file() -> None:
    """A renamed or deleted file left in the order would quietly lose its place."""
    from tests import conftest

    files = {p.name for p in (ROOT / "tests").rglob("test_*.py")}
    named = [name for name in conftest.LONGEST_FIRST if name != "postgres"]
    assert set(named) <= files, set(named) - files
    assert conftest.ON_SHARED_POSTGRES <= files
    assert len(named) == len(set(named))
