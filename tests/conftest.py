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


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        module = item.path.name
        group = "postgres" if module in ON_SHARED_POSTGRES else str(item.path)
        item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture
def somlab_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty project folder: ``SOMLAB_HOME`` and cwd point at it, no MLFLOW_TRACKING_URI
    (see :func:`tests.cli_helpers.somlab_home_at`)."""
    with somlab_home_at(tmp_path, monkeypatch):
        yield tmp_path
