"""Yardstick lines of the figures (analysis/plotting.py)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from analysis.plotting import draw_yardsticks, save  # noqa: E402


def test_equal_yardsticks_share_one_label():
    fig, ax = plt.subplots()
    draw_yardsticks(ax, {"random": 0.001, "greedy-own": 0.0, "greedy-both": 1.0})
    labels = {t.get_text() for t in ax.texts}
    plt.close(fig)
    assert len(ax.lines) == 3  # one line per player
    assert labels == {"random = greedy-own (0.00)", "greedy-both (1.00)"}


def test_yardsticks_unlabelled_write_no_text_and_give_their_legend_entries():
    fig, ax = plt.subplots()
    entries = draw_yardsticks(ax, {"random": 0.0, "greedy-own": 0.5}, {"oracle": 0.6}, False)
    plt.close(fig)
    assert not ax.texts
    assert [label for _, label in entries] == [
        "random (0.00)",
        "greedy-own (0.50)",
        "bound: oracle (0.60)",
    ]
    assert [line.get_color() for line, _ in entries] == ["0.45", "0.45", "tab:cyan"]


def test_the_same_figure_saves_to_the_same_bytes(tmp_path):
    """The PDF carries no creation date, so redrawing committed figures from the same runs
    changes no file."""
    drawn = []
    for out in ("a", "b"):
        fig, ax = plt.subplots()
        ax.plot([0, 1], [1, 0])
        drawn.append(save(fig, "line", tmp_path / out))
        plt.close(fig)
    (png_a, pdf_a), (png_b, pdf_b) = drawn
    assert b"CreationDate" not in pdf_a.read_bytes()
    assert pdf_a.read_bytes() == pdf_b.read_bytes()
    assert png_a.read_bytes() == png_b.read_bytes()
