"""Shared fixtures: an isolated somlab project folder so no test touches a real MLflow store.

``make test`` runs the tests on several processes (pytest-xdist, ``--dist loadgroup``): each
test module stays on one process, so that its module-scoped fixtures (trained runs, servers)
are made once, and the modules on CI's shared PostgreSQL share one process, because one of
them crashes that server on purpose (tests/test_servers.py)."""

from __future__ import annotations

import os
import resource
import time
from pathlib import Path

import pytest

from tests.cli_helpers import somlab_home_at

ON_SHARED_POSTGRES = {"test_servers.py", "test_study_workers.py"}

LONGEST_FIRST = (
    "postgres",
    "test_shipped_agents.py",
    "test_reproduce.py",
    "test_backends.py",
    "test_cli.py",
    "test_resume_kill.py",
    "test_memory.py",
    "test_frozen_opponents.py",
    "test_store_faults.py",
    "test_figures.py",
    "test_restore.py",
    "test_reproduce_stop.py",
    "test_interrupts.py",
    "test_export.py",
    "test_one_writer.py",
    "test_replay.py",
    "test_reliability.py",
    "test_make_servers.py",
)
"""The groups whose tests take longest, longest first: each starts as soon as a test process
is free, and the short ones fill in at the end, so that both processes finish together. By
wall-clock seconds per file (``SOMLAB_TEST_CPU_LOG`` and benchmarks/suite_time.py, 2026-12-21:
from 858 s for the PostgreSQL group to 123 s for test_make_servers.py on a busy machine);
the groups not named follow in the order pytest collects them."""


def _group(item: pytest.Item) -> str:
    return "postgres" if item.path.name in ON_SHARED_POSTGRES else str(item.path)


def _rank(item: pytest.Item) -> int:
    name = "postgres" if item.path.name in ON_SHARED_POSTGRES else item.path.name
    return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Marks each test with its group and puts the groups in the order of
    :data:`LONGEST_FIRST` (``make test`` keeps it: ``--no-loadscope-reorder``)."""
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))
    items.sort(key=_rank)  # stable: each group's tests keep their order


CPU_LOG = os.environ.get("SOMLAB_TEST_CPU_LOG", "")
CPU_LOG = os.path.abspath(CPU_LOG) if CPU_LOG else ""  # tests change the working folder
"""A file to which each test appends a line: its node id, wall-clock seconds, the CPU seconds
of the test process and of the child processes it waited for (setup and teardown included),
the test process (xdist's worker id) and the time it ended. Empty: nothing is logged.
Children count once they have ended and been waited for: a module's server at its last
test, processes a test kills without waiting for never (a lower bound, then). CPU
seconds read where the time goes on a busy machine, where wall-clock durations do not;
``benchmarks/suite_time.py`` sums them by file and says how long each test process worked."""


def _cpu_seconds(who: int) -> float:
    usage = resource.getrusage(who)
    return usage.ru_utime + usage.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    if not CPU_LOG:
        yield
        return
    wall = time.monotonic()
    own, children = _cpu_seconds(resource.RUSAGE_SELF), _cpu_seconds(resource.RUSAGE_CHILDREN)
    yield
    line = (
        f"{item.nodeid}\t{time.monotonic() - wall:.2f}"
        f"\t{_cpu_seconds(resource.RUSAGE_SELF) - own:.2f}"
        f"\t{_cpu_seconds(resource.RUSAGE_CHILDREN) - children:.2f}"
        f"\t{os.environ.get('PYTEST_XDIST_WORKER', 'main')}\t{time.time():.1f}\n"
    )
    with open(CPU_LOG, "a") as log:  # one short append per test: whole lines from each process
        log.write(line)


@pytest.fixture
def somlab_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty project folder: ``SOMLAB_HOME`` and cwd point at it, no MLFLOW_TRACKING_URI
    (see :func:`tests.cli_helpers.somlab_home_at`)."""
    with somlab_home_at(tmp_path, monkeypatch):
        yield tmp_path
