"""Shared fixtures: an isolated somlab project folder so no test touches a real MLflow store."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest


@pytest.fixture
def somlab_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty project folder: ``SOMLAB_HOME`` and cwd point at it, no MLFLOW_TRACKING_URI.

    ``mlflow.set_tracking_uri`` (called by ``somlab.tracking.setup``) writes
    MLFLOW_TRACKING_URI into ``os.environ``; the empty value (= unset for somlab) makes
    monkeypatch restore the variable afterwards, and MLflow's own choice is reset too.
    """
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "")
    monkeypatch.setenv("SOMLAB_HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    mlflow = sys.modules.get("mlflow")
    if mlflow is not None:
        mlflow.set_tracking_uri(None)
