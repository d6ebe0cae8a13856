"""A replay frame's belief panel, drawn on hand-made episodes: the true goal's bar in the
goal's own colour, ``t_inf`` only from the frame where it has happened, readable text."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure

from somlab.replay.frames import (
    COIN_COLOURS,
    ITEM_COLOURS,
    SLOT_COLOURS,
    TEXT_PT,
    _draw_belief,
    goal_colour,
    som_status,
)
from somlab.replay.record import Episode, Step

NAMES = ["red", "green", "purple"]


def coin_episode(t_inf: int, steps: int = 4, kinds=("som", "tog")) -> Episode:
    """Slot 0 (SOM) watches slot 1, whose goal is purple (2): slot 1 is orange."""
    ep = Episode("coin", 0, kinds, (0, 1), (0, 2), 0, ("up", "down"), 3, {0: t_inf}, "reward 1")
    belief = np.array([0.2, 0.2, 0.6])
    for t in range(steps):
        ep.steps.append(Step(t, t % 2, 0, {}, [belief, None], [None, None]))
    return ep


@pytest.mark.parametrize(
    ("game", "goal", "owner", "colour"),
    [
        ("coin", 2, 1, COIN_COLOURS[2]),
        ("recipe", 1, 0, ITEM_COLOURS[1]),
        ("door", 3, 1, SLOT_COLOURS[1]),
    ],
)
def test_a_goal_has_the_colour_the_grid_draws_it_in(game, goal, owner, colour):
    assert goal_colour(game, goal, owner) == colour


def test_the_true_bar_is_the_goals_colour_not_the_agents():
    ax = Figure().add_subplot()
    ep = coin_episode(t_inf=2)
    _draw_belief(ax, ep, ep.steps[0], 0)
    bars = ax.containers[0]
    assert bars[2].get_facecolor() == pytest.approx(to_rgba("tab:purple"))
    assert bars[2].get_facecolor() != pytest.approx(to_rgba(SLOT_COLOURS[1]))
    assert bars[0].get_facecolor() == pytest.approx(to_rgba("lightgrey"))


def test_t_inf_shows_from_the_frame_it_happens_and_its_absence_on_the_last():
    belief = np.array([0.2, 0.2, 0.6])
    before = som_status(NAMES, belief, 2, t_inf=3, t=1, last=False)
    at = som_status(NAMES, belief, 2, t_inf=3, t=2, last=False)
    assert "t_inf" not in before and before == "argmax purple ✓"
    assert at.endswith("t_inf = step 3")
    assert "t_inf" not in som_status(NAMES, belief, 2, t_inf=-1, t=2, last=False)
    assert som_status(NAMES, belief, 0, t_inf=-1, t=3, last=True).endswith(
        "no t_inf (the final estimate is wrong)"
    )
    uniform = som_status(NAMES, np.full(3, 1 / 3), 2, t_inf=1, t=0, last=False)
    assert uniform.startswith("uniform") and uniform.endswith("t_inf = step 1")


def test_the_drawn_titles_follow_the_frames_and_read_at_ten_points():
    ep = coin_episode(t_inf=3)
    titles = []
    for step in ep.steps:
        ax = Figure().add_subplot()
        _draw_belief(ax, ep, step, 0)
        titles.append(ax.get_title())
        assert ax.title.get_fontsize() >= TEXT_PT >= 10
    assert ["t_inf" in t for t in titles] == [False, False, True, True]
