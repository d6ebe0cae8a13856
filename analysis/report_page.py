"""REPORT.md as one self-contained HTML page, ``REPORT.html``, beside it in the report run.

MLflow's Markdown viewer puts each table of REPORT.md in a fixed-height box of its own that
scrolls (at 1600 px the summary's first table showed 6 of its 25 claims), and it does not
show the figures that REPORT.md names by relative path. So the report run also holds this
page: the same Markdown rendered by markdown-it (CommonMark with tables; raw HTML in the
Markdown is escaped, not passed on), every figure it names embedded as a ``data:`` URI, so
the page needs no other file, and a style sheet that lets a table take the page's width and
an image scale down to it. MLflow's download button for it gives the whole report, figures
included, in one file that any browser opens. (MLflow 3.18's own HTML preview stayed on its
loading placeholder in headless Chromium for every HTML artifact we tried, 74 bytes
included: docs/results/screenshots/README.md.)

REPORT.md stays the source: the page adds nothing to it, and is written only for the logged
run (GitHub and a local folder read REPORT.md itself).
"""

from __future__ import annotations

import base64
import html
from pathlib import Path
from urllib.parse import unquote

from markdown_it import MarkdownIt

STYLE = """
body { font: 15px/1.45 system-ui, sans-serif; margin: 1.5em auto; max-width: 1100px;
       padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.8em 0; width: 100%; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.5em; vertical-align: top; text-align: left; }
th { background: #f3f3f3; }
code { font-size: 90%; background: #f5f5f5; padding: 0 0.2em; }
img { max-width: 100%; height: auto; display: block; margin: 0.5em 0; }
"""


def _embedded(folder: Path, src: str) -> str:
    """``src`` (as markdown-it percent-encodes it) as a data URI when it names a PNG in
    ``folder``, else unchanged."""
    name = unquote(src)
    path = folder / name
    if name.endswith(".png") and "/" not in name and path.is_file():
        return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")
    return src


def report_page(markdown: str, folder: Path, title: str = "somlab report") -> str:
    """The HTML page of ``markdown`` (REPORT.md's text), its figures read from ``folder``."""
    md = MarkdownIt("commonmark", {"html": False}).enable("table")
    tokens = md.parse(markdown)
    for token in tokens:
        for child in token.children or ():
            if child.type == "image":
                child.attrSet("src", _embedded(folder, str(child.attrGet("src") or "")))
    body = md.renderer.render(tokens, md.options, {})
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{html.escape(title)}</title>\n<style>{STYLE}</style>\n</head>\n"
        f"<body>\n{body}</body>\n</html>\n"
    )


def write_report_page(report: Path, out: Path) -> Path:
    """Writes ``out/REPORT.html`` from the REPORT.md at ``report`` and the figures beside it."""
    page = out / "REPORT.html"
    text = report.read_text()
    headings = [line[2:].strip() for line in text.splitlines() if line.startswith("# ")]
    page.write_text(report_page(text, report.parent, headings[0] if headings else "somlab report"))
    return page
