"""Yardstick lines of the figures (analysis/plotting.py)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from analysis.plotting import draw_yardsticks  # noqa: E402


def test_equal_yardsticks_share_one_label():
    fig, ax = plt.subplots()
    draw_yardsticks(ax, {"random": 0.001, "greedy-own": 0.0, "greedy-both": 1.0})
    labels = {t.get_text() for t in ax.texts}
    plt.close(fig)
    assert len(ax.lines) == 3  # one line per player
    assert labels == {"random = greedy-own (0.00)", "greedy-both (1.00)"}
