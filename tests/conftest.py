"""Shared fixtures: an isolated somlab project folder so no test touches a real MLflow store.

``make test`` runs the tests on several processes (pytest-xdist, ``--dist loadgroup``): each
test module stays on one process, so that its module-scoped fixtures (trained runs, servers)
are made once, and the modules on CI's shared PostgreSQL share one process, because one of
them crashes that server on purpose (tests/test_servers.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.cli_helpers import somlab_home_at

ON_SHARED_POSTGRES = {"test_servers.py", "test_study_workers.py"}


def _group(item: pytest.Item) -> str:
    return "postgres" if item.path.name in ON_SHARED_POSTGRES else str(item.path)


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Marks each test with its group; the PostgreSQL group, the longest (~5 min of a
    busy CI), goes first, so that the other process drains the rest meanwhile."""
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))
    items.sort(key=lambda item: _group(item) != "postgres")


@pytest.fixture
def somlab_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty project folder: ``SOMLAB_HOME`` and cwd point at it, no MLFLOW_TRACKING_URI
    (see :func:`tests.cli_helpers.somlab_home_at`)."""
    with somlab_home_at(tmp_path, monkeypatch):
        yield tmp_path
