"""The import graph against the layers of docs/ARCHITECTURE.md (tools/layers.py)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "layers", Path(__file__).resolve().parent.parent / "tools" / "layers.py"
)
layers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(layers)

KNOWN: set[tuple[str, str]] = set()
"""Violations still to be removed. A new one fails the test, and so does one that is gone
(take it off this list)."""


def test_no_import_runs_against_the_layers():
    found = {(mod, dep) for mod, dep, _ in layers.violations(layers.graph())}
    assert found - KNOWN == set(), "new imports against the layers"
    assert KNOWN - found == set(), "fixed: take them off KNOWN"


def test_every_module_has_a_layer():
    for mod in layers.graph():
        if mod.split(".")[0] == "somlab":
            assert layers.layer(mod) is not None, mod


@pytest.mark.parametrize(
    ("graph", "why"),
    [
        ({"somlab.models.network": {"somlab.train"}}, "layer 1 imports layer 3"),
        ({"somlab.games.coin": {"somlab.tracking"}}, "layer 1 imports layer 4"),
        ({"somlab.runs": {"analysis"}}, "only the CLI draws figures"),
        ({"somlab.clix": {"analysis"}}, "only the CLI draws figures"),
        ({"analysis.runs": {"somlab.train"}}, "analysis reads runs only"),
        ({"analysis.runs": {"somlab.runs"}}, "analysis reads runs only"),
        ({"analysis.runs": {"somlab.trackingx"}}, "analysis reads runs only"),
        ({"studies.ninf": {"somlab.train"}}, "a study's definition imports only the config"),
    ],
)
def test_the_checker_finds_each_kind_of_violation(graph, why):
    ((mod, deps),) = graph.items()
    assert layers.violations(graph) == [(mod, *deps, why)]


def test_downward_and_package_imports_are_allowed():
    graph = {
        "somlab.train": {"somlab.rollout", "somlab.models.pool", "somlab.config"},
        "somlab.cli": {"analysis", "somlab.runs"},
        "somlab.cli.figures": {"analysis", "analysis.source"},
        "analysis.source": {"somlab", "somlab.tracking", "somlab.tracking.rates"},
        "somlab.games": {"somlab.games.coin"},
    }
    assert layers.violations(graph) == []


def test_from_package_import_module_is_the_module(tmp_path):
    path = tmp_path / "m.py"
    path.write_text("from somlab import tracking\nfrom somlab.config import RunConfig\n")
    assert layers.imports(path, {"somlab.tracking", "somlab.config"}) == {
        "somlab.tracking",
        "somlab.config",
    }
