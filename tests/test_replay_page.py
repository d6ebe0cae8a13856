"""A replay frame and page, drawn on hand-made episodes: the true goal's bar in the goal's
own colour, ``t_inf`` and the final outcome only from the frame where they have happened,
readable text, and a page whose frame scales to the window."""

from __future__ import annotations

import re

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.text import Text

from somlab.replay.files import DPI, _html
from somlab.replay.frames import (
    COIN_COLOURS,
    ITEM_COLOURS,
    SLOT_COLOURS,
    TEXT_PT,
    _draw_belief,
    draw_frames,
    goal_colour,
    outcome_status,
    som_status,
)
from somlab.replay.record import Episode, Step, running_outcome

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


def played_coin_episode() -> Episode:
    """A Coin episode of 3 steps between two SOM agents (goals red and purple) with a final
    reward of 2: agent 0 collects a red coin at step 2 (reward so far 1) and agent 1 a purple
    one at step 3."""
    ep = Episode(
        "coin", 5, ("som", "som"), (0, 1), (0, 2), 0, ("up", "down"), 3, {0: 2, 1: -1}, "reward 2"
    )
    coins = np.full(64, -1)
    coins[[9, 10, 20]] = [0, 2, 1]
    collected = np.zeros((2, 3), dtype=int)
    belief = np.array([0.2, 0.2, 0.6])
    for t, (cell, slot, colour) in enumerate([(None, 0, 0), (9, 0, 0), (10, 1, 2)]):
        if cell is not None:
            coins[cell] = -1
            collected = collected.copy()
            collected[slot, colour] += 1
        state = {"coins": coins.copy(), "pos": np.array([[1, 1], [1, 2]]), "collected": collected}
        outcome = running_outcome("coin", state, ep.goals)
        ep.steps.append(Step(t, t % 2, 0, state, [belief, belief], [None, None], outcome))
    return ep


def drawn_frames(ep: Episode) -> list[dict[str, float]]:
    """Each frame of ``ep`` as :func:`write_episode` draws it (9.6 x 5.4 in at its DPI):
    every text shown, with its size in pixels."""
    fig = Figure(figsize=(9.6, 5.4), dpi=DPI)
    frames = []
    for _ in draw_frames(ep, fig):
        fig.canvas.draw()
        texts = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text()]
        frames.append({t.get_text(): t.get_fontsize() * DPI / 72 for t in texts})
    return frames


def test_the_outcome_so_far_and_the_final_one_only_on_the_last_frame():
    assert outcome_status("reward so far 1", "reward 2", last=False) == "reward so far 1"
    assert outcome_status("reward so far 2", "reward 2", last=True) == "episode over: reward 2"
    ep = played_coin_episode()
    assert [st.outcome for st in ep.steps] == [
        "reward so far 0",
        "reward so far 1",
        "reward so far 2",
    ]
    tops = [" | ".join(texts) for texts in drawn_frames(ep)]
    for top in tops[:-1]:
        assert "reward 2" not in top and "episode over" not in top
    assert "reward so far 0" in tops[0] and "reward so far 1" in tops[1]
    assert "episode over: reward 2" in tops[-1] and "reward so far" not in tops[-1]


def test_every_text_of_a_frame_is_at_least_12_pixels_at_its_own_size():
    """At 100 dpi a frame's smallest text (9 pt) is 12.5 px: readable at the frame's own
    960 x 540, and larger on the page, which scales the frame up to fill a wider window
    (1.67 times at 1600 x 1000)."""
    for sizes in drawn_frames(played_coin_episode()):
        assert min(sizes.values()) >= 12, min(sizes.items(), key=lambda kv: kv[1])


def test_the_page_scales_the_frame_to_the_window_and_keeps_the_end_for_the_end():
    """The frame fills what the title line leaves of the window (width and height, its aspect
    ratio kept), so the slider stays in view; the page's title names no outcome."""
    page = _html(played_coin_episode(), ["AAAA", "BBBB", "CCCC"])
    css = re.search(r"<style>(.*?)</style>", page, re.S).group(1).replace(" ", "")
    assert "html,body{height:100%;margin:0}" in css
    assert re.search(r"body\{[^}]*display:flex;flex-direction:column", css)
    assert re.search(r"#view\{[^}]*flex:1[^}]*min-height:0", css)
    assert re.search(r"#frame\{[^}]*width:100%;height:100%;object-fit:contain", css)
    assert '<div id="view"><img id="frame"' in page
    bar = page.index('<div id="bar">')
    assert bar < page.index('id="step"') < page.index('<div id="view">')  # controls on top
    title = re.search(r"<title>(.*?)</title>", page).group(1)
    assert "reward" not in title and "reward" not in page[bar : page.index("<script>")]
