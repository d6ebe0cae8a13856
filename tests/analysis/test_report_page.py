"""REPORT.html, the report run's page for MLflow's viewer (analysis.report_page): every table
of the Markdown as one HTML table, every figure it names embedded, raw HTML escaped."""

from __future__ import annotations

import base64
import re
from pathlib import Path

from analysis.report_page import report_page, write_report_page

REPO = Path(__file__).resolve().parents[2]
PNG = base64.b64decode(
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg=="
)


def test_tables_figures_and_html_in_the_markdown(tmp_path):
    (tmp_path / "coin_reward.png").write_bytes(PNG)
    text = (
        "# Report\n\n| claim | verdict |\n| --- | --- |\n"
        "| a <br> b | holds |\n| c | not reached |\n\n"
        "![coin_reward](coin_reward.png)\n\n![absent](absent.png)\n"
    )
    page = report_page(text, tmp_path)
    assert page.count("<table>") == 1 and page.count("<tr>") == 3
    assert "a &lt;br&gt; b" in page and "<br>" not in page  # raw HTML is shown, not obeyed
    embedded = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert [base64.b64decode(e) for e in embedded] == [PNG]
    assert 'src="absent.png"' in page  # a figure not drawn stays a plain (broken) link


def test_the_committed_report_as_a_page(tmp_path):
    report = REPO / "docs/results/overnight/REPORT.md"
    page = write_report_page(report, tmp_path).read_text()
    text = report.read_text()
    tables = sum(
        1
        for a, b in zip(text.splitlines(), text.splitlines()[1:], strict=False)
        if a.startswith("|") and b.startswith("| ---")
    )
    assert tables > 3 and page.count("<table>") == tables
    figures = re.findall(r"!\[[^]]*\]\(([^)]+\.png)\)", text)
    assert figures and page.count("data:image/png;base64,") == len(figures)
    assert page.startswith("<!DOCTYPE html>") and "<title>" in page
