"""The results committed under docs/results are what the code draws from their exports.

A change to the analysis that moves a number or a verdict of a committed report fails here
until the results are redrawn: ``somlab figures --runs docs/results/<profile>/export --out
docs/results/<profile> --no-mlflow``, and the READMEs beside them read again. Only the
text outputs are compared; the figures' pixels depend on the fonts of the machine.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from analysis import draw_all
from analysis.source import ExportSource

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"


def _without_date(text: str) -> list[str]:
    return [line for line in text.splitlines() if not line.startswith("Drawn on ")]


@pytest.mark.parametrize("profile", ["quick", "overnight", "overnight-700k"])
def test_a_committed_report_is_what_its_export_gives(profile, tmp_path):
    committed = RESULTS / profile  # a folder of docs/results, named for its profile
    draw_all(tmp_path, runs=ExportSource(committed / "export"))
    drawn = (tmp_path / "REPORT.md").read_text()
    assert _without_date(drawn) == _without_date((committed / "REPORT.md").read_text())
    assert json.loads((tmp_path / "report.json").read_text()) == json.loads(
        (committed / "report.json").read_text()
    )
