"""Shared fixtures: an isolated somlab project folder so no test touches a real MLflow store."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.cli_helpers import somlab_home_at


@pytest.fixture
def somlab_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty project folder: ``SOMLAB_HOME`` and cwd point at it, no MLFLOW_TRACKING_URI
    (see :func:`tests.cli_helpers.somlab_home_at`)."""
    with somlab_home_at(tmp_path, monkeypatch):
        yield tmp_path
