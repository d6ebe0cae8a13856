"""Drawing one replay frame: the grid after a move and each slot's belief about the other.

Each frame is one step played: the grid after the move (the agent that moved ringed, its
action in the title), the outcome so far on its top line (the final one on the last
frame only: :func:`outcome_status`), and for each slot a panel of what it believes about
the other (SPEC §2's models):

| kind     | panel                                                                       |
| som      | softmax(z̃_other) after the step's inference, K bars; argmax, t_inf marked  |
| tog      | the true goal it is given                                                   |
| ipp, spp | its last prediction of the other's next action, the actual one marked       |
| nom      | no model of the other (said so)                                             |
| a script | a scripted opponent (Recipe's ``--opponent doubled-first``): no belief      |

:func:`draw_frames` draws a recorded episode's frames in turn on one matplotlib figure;
:mod:`somlab.replay.files` writes them as a GIF and an HTML page.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from somlab.config import LEARNED_MODELS
from somlab.replay.record import Episode, Step

TITLE_PT, TEXT_PT, TICK_PT = 11, 10, 9
"""Text sizes of a frame (points): read at the GIF's own size, 960 x 540 pixels."""
SLOT_COLOURS = ("tab:blue", "tab:orange")
COIN_COLOURS = ("tab:red", "tab:green", "tab:purple")
COIN_COLOUR_NAMES = ("red", "green", "purple")
ITEM_SYMBOLS = ("S", "R", "M", "L")  # sun, staR, moon, lightning (render_text's letters)
ITEM_COLOURS = ("goldenrod", "tab:olive", "slategrey", "tab:purple")
RECIPE_NAMES = ("sun+sun+star", "star+star+moon", "moon+moon+lightning", "lightning+lightning+sun")


def _goal_names(game: str, num_goals: int) -> list[str]:
    if game == "coin":
        return list(COIN_COLOUR_NAMES)
    if game == "recipe":
        return [n.replace("lightning", "light") for n in RECIPE_NAMES]
    return [f"goal {k}" for k in range(num_goals)]


def goal_colour(game: str, goal: int, owner: int) -> str:
    """The colour the grid draws goal ``goal`` in, so its bar in a belief panel matches: a
    Coin goal's coin colour, a Recipe goal's doubled item (recipe k is item k twice and item
    k + 1), a Door goal's owner's colour (the grid writes each slot's goal door in it)."""
    if game == "coin":
        return COIN_COLOURS[goal]
    if game == "recipe":
        return ITEM_COLOURS[goal]
    return SLOT_COLOURS[owner]


def som_status(
    names: list[str], values: np.ndarray, true: int, t_inf: int, t: int, last: bool
) -> str:
    """The second line of a SOM panel's title at game step ``t`` (0-based): the argmax and
    whether it is right, then ``t_inf`` only once it has happened (``t_inf`` is the 1-based
    step from which the estimate stays right to the end, -1 if it never does: a frame
    before then cannot know it), and on the last frame that there is none."""
    if float(values.max() - values.min()) == 0.0:  # the paper's 1/K start
        head = "uniform: no move of the other seen yet"
    else:
        guess = int(np.argmax(values))
        head = f"argmax {names[guess]} {'✓' if guess == true else '✗'}"
    if 0 < t_inf <= t + 1:
        return f"{head}; t_inf = step {t_inf}"
    if last:
        return f"{head}; no t_inf (the final estimate is wrong)"
    return head


def outcome_status(running: str, final: str, last: bool) -> str:
    """The outcome a frame's top line gives: the outcome so far at that step (``running``,
    the recorded step's), and the episode's final outcome (``final``) only on the last
    frame, labelled as the end: an earlier frame cannot know it (as :func:`som_status`
    shows ``t_inf`` only once it has happened)."""
    if last:
        return f"episode over: {final}"
    return running


def _draw_agents(ax, pos: np.ndarray, acting: int, labels: tuple[str, str]) -> None:
    import matplotlib.patches as mpatches

    shared = bool((pos[0] == pos[1]).all())
    for s in (0, 1):
        r, c = pos[s]
        dx = (-0.18 if s == 0 else 0.18) if shared else 0.0
        ring = 3.5 if s == acting else 1.0
        ax.add_patch(
            mpatches.Circle(
                (c + dx, r),
                0.3,
                facecolor=SLOT_COLOURS[s],
                edgecolor="black",
                linewidth=ring,
                zorder=5,
            )
        )
        ax.text(
            c + dx,
            r,
            labels[s],
            ha="center",
            va="center",
            color="white",
            fontsize=9,
            fontweight="bold",
            zorder=6,
        )


def _grid_axes(ax, height: int, width: int) -> None:
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xticks([])  # cell lines drawn as two collections: ticks cost most of a frame
    ax.set_yticks([])
    ax.vlines(np.arange(-0.5, width), -0.5, height - 0.5, color="lightgrey", linewidth=0.8)
    ax.hlines(np.arange(-0.5, height), -0.5, width - 0.5, color="lightgrey", linewidth=0.8)


def _draw_coin(ax, ep: Episode, step: Step) -> str:
    import matplotlib.patches as mpatches

    _grid_axes(ax, 8, 8)
    coins = step.state["coins"].reshape(8, 8)
    for r, c in zip(*np.nonzero(coins >= 0), strict=True):
        ax.add_patch(mpatches.Circle((c, r), 0.22, color=COIN_COLOURS[coins[r, c]], zorder=3))
    _draw_agents(ax, step.state["pos"], step.acting, ("0", "1"))
    got = step.state["collected"]  # [2, 3]
    lines = [
        f"agent {s}: goal {COIN_COLOUR_NAMES[ep.goals[s]]}, collected "
        + " ".join(f"{COIN_COLOUR_NAMES[k]} {got[s, k]}" for k in range(3))
        for s in (0, 1)
    ]
    return "\n".join(lines)


def _draw_recipe(ax, ep: Episode, step: Step) -> str:
    _grid_axes(ax, 4, 6)
    items = step.state["items"]
    for r, c in zip(*np.nonzero(items >= 0), strict=True):
        k = items[r, c]
        ax.text(
            c,
            r,
            ITEM_SYMBOLS[k],
            ha="center",
            va="center",
            fontsize=16,
            fontweight="bold",
            color=ITEM_COLOURS[k],
            zorder=3,
        )
    _draw_agents(ax, step.state["pos"], step.acting, ("0", "1"))
    picked, crafted = step.state["picked"], step.state["crafted"]
    lines = []
    for s in (0, 1):
        held = " ".join(f"{ITEM_SYMBOLS[k]}{picked[s, k]}" for k in range(4) if picked[s, k])
        done = ", crafted" if crafted[s] else ""
        lines.append(f"agent {s}: {RECIPE_NAMES[ep.goals[s]]}, holds {held or 'nothing'}{done}")
    lines.append("items: S sun, R star, M moon, L lightning")
    return "\n".join(lines)


def _draw_door(ax, ep: Episode, step: Step) -> str:
    import matplotlib.patches as mpatches

    H, W = 5, 9
    _grid_axes(ax, H, W)
    opened = step.state["open"]
    for k in range(H):
        mine = [s for s in (0, 1) if ep.goals[s] == k]
        colour = SLOT_COLOURS[mine[0]] if len(mine) == 1 else ("black" if mine else "grey")
        ax.text(
            0,
            k,
            f"G{k}",
            ha="center",
            va="center",
            fontsize=10,
            color=colour,
            fontweight="bold" if mine else "normal",
        )
        if opened[k]:
            ax.add_patch(
                mpatches.Rectangle(
                    (0.55, k - 0.45),
                    0.9,
                    0.9,
                    fill=False,
                    edgecolor="saddlebrown",
                    linestyle="--",
                    zorder=2,
                )
            )
        else:
            ax.add_patch(
                mpatches.Rectangle((0.55, k - 0.45), 0.9, 0.9, color="saddlebrown", zorder=2)
            )
        ax.add_patch(mpatches.Rectangle((W - 1.4, k - 0.4), 0.8, 0.8, color="khaki", zorder=1))
        ax.text(W - 1, k + 0.3, f"s{k}", ha="center", va="center", fontsize=TICK_PT, zorder=2)
    _draw_agents(ax, step.state["pos"], step.acting, ("0", "1"))
    doors = " ".join(f"{k}:{'open' if opened[k] else 'shut'}" for k in range(H))
    lines = [f"agent {s}: pool #{ep.agent_ids[s]}, goal G{ep.goals[s]}" for s in (0, 1)] + [
        f"doors {doors}"
    ]
    return "\n".join(lines)


DRAW_GRID = {"coin": _draw_coin, "recipe": _draw_recipe, "door": _draw_door}


def _draw_belief(ax, ep: Episode, step: Step, s: int) -> None:
    kind = ep.kinds[s]
    other = 1 - s
    values = step.beliefs[s]
    title = f"agent {s} ({kind.upper()})"
    bold = "bold" if s != step.acting else "normal"  # the observer is the one updated
    ax.set_ylim(0, 1.16)  # room above a bar at 1.0 for its "true" label
    ax.set_yticks(np.linspace(0.0, 1.0, 6))
    ax.tick_params(labelsize=TICK_PT)
    if kind == "nom" or kind not in LEARNED_MODELS:  # NOM, or a scripted opponent
        what, why = (
            ("no model of the other", "NOM keeps no belief\nabout the other agent")
            if kind == "nom"
            else ("a scripted player", "a scripted player keeps\nno belief about the other")
        )
        ax.set_title(f"{title}: {what}", fontsize=TEXT_PT)
        ax.text(
            0.5,
            0.5,
            why,
            ha="center",
            va="center",
            transform=ax.transAxes,
            fontsize=TEXT_PT,
            color="grey",
        )
        ax.set_xticks([])
        ax.set_yticks([])
        return
    if kind in ("som", "tog"):
        names = _goal_names(ep.game, ep.num_goals)
        true = ep.goals[other]
        colours = ["lightgrey"] * len(names)
        colours[true] = goal_colour(ep.game, true, other)
        if kind == "som":
            guess = int(np.argmax(values))
            last = step is ep.steps[-1]
            status = som_status(names, values, true, ep.t_inf.get(s, -1), step.t, last)
            head = f"{title}: belief on agent {other}'s goal\n"
            ax.set_title(head + status, fontsize=TEXT_PT, fontweight=bold)
        else:
            guess = true
            ax.set_title(f"{title}: given agent {other}'s true goal", fontsize=TEXT_PT)
        bars = ax.bar(range(len(names)), values, color=colours)
        if float(values.max() - values.min()) > 0.0:  # the argmax, once there is one
            bars[guess].set_edgecolor("black")
            bars[guess].set_linewidth(2.0)
        ax.set_xticks(range(len(names)), names, rotation=20 if ep.game == "recipe" else 0)
        ax.text(
            true, float(values[true]) + 0.02, "true", ha="center", va="bottom", fontsize=TICK_PT
        )
        return
    names = list(ep.action_names)
    ax.set_xticks(range(len(names)), names)
    if values is None:
        ax.set_title(f"{title}: no prediction yet", fontsize=TEXT_PT)
        return
    bars = ax.bar(range(len(names)), values, color="lightgrey")
    bars[int(np.argmax(values))].set_edgecolor("black")
    bars[int(np.argmax(values))].set_linewidth(2.0)
    target = step.targets[s]
    if target is not None:
        bars[target].set_color(SLOT_COLOURS[other])
        ax.text(
            target,
            min(float(values[target]) + 0.03, 0.95),
            "actual",
            ha="center",
            fontsize=TICK_PT,
        )
    ax.set_title(
        f"{title}: predicted next action of agent {other}", fontsize=TEXT_PT, fontweight=bold
    )


def draw_frames(ep: Episode, fig) -> Any:
    """Draws each step of ``ep`` on ``fig`` in turn (a generator: one frame per yield)."""
    T = len(ep.steps)
    who = ", ".join(
        f"agent {s} = {ep.kinds[s].upper()}"
        + (f" (pool #{ep.agent_ids[s]})" if ep.game == "door" else "")
        for s in (0, 1)
    )
    gs = fig.add_gridspec(2, 2, width_ratios=(1.35, 1), hspace=0.75, wspace=0.15)
    grid = fig.add_subplot(gs[:, 0])
    panels = [fig.add_subplot(gs[s, 1]) for s in (0, 1)]
    for i, step in enumerate(ep.steps):
        outcome = outcome_status(step.outcome, ep.outcome, i == T - 1)
        fig.suptitle(f"{who}; {outcome}" if outcome else who, fontsize=TEXT_PT, y=0.995)
        for ax in (grid, *panels):
            _clear(ax)
        caption = DRAW_GRID[ep.game](grid, ep, step)
        grid.set_xlabel(caption, fontsize=TICK_PT, loc="left")
        grid.set_title(
            f"{ep.game.capitalize()} episode {ep.index}, step {step.t + 1} ({i + 1}/{T}): "
            f"agent {step.acting} chose {ep.action_names[step.action]}",
            fontsize=TITLE_PT,
        )
        for s in (0, 1):
            _draw_belief(panels[s], ep, step, s)
        yield i


def _clear(ax) -> None:
    """Removes what the last frame drew on ``ax``, keeping the axes and their ticks
    (re-creating them with ``cla()`` would cost most of a frame)."""
    for container in list(ax.containers):
        container.remove()
    for artist in [*ax.patches, *ax.texts, *ax.collections, *ax.lines]:
        artist.remove()
