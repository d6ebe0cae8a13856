"""Episode replays: a trained run's evaluation episodes as an animated GIF and an HTML page.

Each frame is one step played: the grid after the move (the agent that moved ringed, its
action in the title), and for each slot a panel of what it believes about the other (SPEC
§2's models):

| kind     | panel                                                                       |
| som      | softmax(z̃_other) after the step's inference, K bars; argmax, t_inf marked  |
| tog      | the true goal it is given                                                   |
| ipp, spp | its last prediction of the other's next action, the actual one marked       |
| nom      | no model of the other (said so)                                             |

The episodes are played as :func:`somlab.evaluate.evaluate` plays them (the evaluation
seed, batches of ``min(batch_size, episodes)``, Door's pair drawn the same way) but with the
reference backend's per-agent rollout (:func:`somlab.reference.play_batch`), whose recorder
sees each step's estimate logits and predicted distributions; its actions and estimates are
the pooled rollout's (tests/test_backends.py). So the replays of ``--episodes N --seed S``
are the first N episodes that ``somlab eval --episodes N --seed S`` plays.
"""

from __future__ import annotations

import base64
import html
import io
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from somlab import tracking
from somlab.config import RunConfig
from somlab.evaluate import eval_config
from somlab.factories import build_game, draw_agent_ids, make_generator
from somlab.metrics import inference_outcome
from somlab.models.agents import Agent
from somlab.reference import StepRecord, play_batch
from somlab.rollout import InferenceSettings

FORMATS = ("gif", "html")
ARTIFACT_DIR = "replays"
FPS = 2
DPI = 100
TITLE_PT, TEXT_PT, TICK_PT = 11, 10, 9
"""Text sizes of a frame (points): read at the GIF's own size, 960 x 540 pixels."""
SLOT_COLOURS = ("tab:blue", "tab:orange")
COIN_COLOURS = ("tab:red", "tab:green", "tab:purple")
COIN_COLOUR_NAMES = ("red", "green", "purple")
ITEM_SYMBOLS = ("S", "R", "M", "L")  # sun, staR, moon, lightning (render_text's letters)
ITEM_COLOURS = ("goldenrod", "tab:olive", "slategrey", "tab:purple")
RECIPE_NAMES = ("sun+sun+star", "star+star+moon", "moon+moon+lightning", "lightning+lightning+sun")


# ----------------------------------------------------------------------------- recording


@dataclass
class Step:
    """One step played of one episode: the state after the move and each slot's panel."""

    t: int  # game step, 0-based
    acting: int
    action: int
    state: dict[str, np.ndarray]  # the game's state after the move (:func:`_snapshot`)
    beliefs: list[np.ndarray | None]  # per slot: the panel's values (None: NOM)
    targets: list[int | None]  # per slot, IPP/SPP: the action the prediction was about


@dataclass
class Episode:
    """One recorded episode (index ``index`` of the evaluation)."""

    game: str
    index: int
    kinds: tuple[str, str]  # model of each slot
    agent_ids: tuple[int, int]  # learner (Door: pool member) of each slot
    goals: tuple[int, int]
    first_mover: int
    action_names: tuple[str, ...]
    num_goals: int
    t_inf: dict[int, int]  # SOM slots: the 1-based step of t_inf, -1 if not inferred
    outcome: str
    steps: list[Step] = field(default_factory=list)


def _snapshot(game: Any) -> dict[str, torch.Tensor]:
    """The state a frame draws, ``[B, ...]`` copies (after the step's move)."""
    state = {"pos": game.pos.clone()}
    if game.name == "coin":
        state |= {"coins": game.coins.clone(), "collected": game.collected.clone()}
    elif game.name == "recipe":
        state |= {
            "items": game.items.clone(),
            "picked": game.picked.clone(),
            "crafted": game.crafted.clone(),
        }
    else:
        state |= {"open": game.open_doors().clone(), "reached": game.reached.clone()}
    return state


def _outcome(game: str, stats: dict[str, torch.Tensor], b: int) -> str:
    if game == "coin":
        return f"reward {float(stats['reward'][b]):g}"
    if game == "recipe":
        crafted = ["crafted" if stats["crafted"][b, s] else "not crafted" for s in (0, 1)]
        return f"agent 0 {crafted[0]}, agent 1 {crafted[1]}"
    won = "success" if stats["success"][b] else "failure"
    return f"{won} after {int(stats['length'][b])} steps"


class _Recorder:
    """Keeps each :class:`StepRecord` with a copy of the state it points at."""

    def __init__(self, records: list[tuple[StepRecord, dict[str, torch.Tensor]]]) -> None:
        self.records = records

    def keep(self, rec: StepRecord) -> None:
        self.records.append((rec, _snapshot(rec.game)))


def record_episodes(
    config: RunConfig,
    agents: list[Agent],
    episodes: int,
    seed: int,
    batch_width: int | None = None,
) -> list[Episode]:
    """Plays ``episodes`` as :func:`~somlab.evaluate.evaluate` would with ``seed`` (in
    batches of ``batch_width``, default ``min(batch_size, episodes)``; no learning) and
    records every step of each. ``batch_width`` lets ``somlab eval --replays`` replay the
    first episodes of a longer evaluation exactly."""
    played_config = eval_config(config, seed)
    generator = make_generator(played_config)
    width = batch_width or min(config.batch_size, episodes)
    game = build_game(played_config, generator, overlap=True, batch_size=width)
    inference = InferenceSettings.from_config(config, episodes)
    kinds = [a.kind for a in agents]
    for a in agents:
        a.eval()
    recorded: list[Episode] = []
    while len(recorded) < episodes:
        ids = draw_agent_ids(played_config, game.batch_size, generator, game.device)
        records: list[tuple[StepRecord, dict[str, torch.Tensor]]] = []

        with torch.no_grad():
            ro = play_batch(
                game, agents, ids, generator, inference, recorder=_Recorder(records).keep
            )
        t_inf = {}
        slot_kinds = [kinds[int(ids[0, s])] for s in (0, 1)]  # the same in every row
        for s in (0, 1):
            if slot_kinds[s] == "som":
                t_inf[s] = inference_outcome(ro, s)[2]
        n = min(game.batch_size, episodes - len(recorded))
        for b in range(n):
            recorded.append(_episode(config, game, ro, records, b, len(recorded), kinds, t_inf))
    return recorded


def _episode(config, game, ro, records, b, index, kinds, t_inf) -> Episode:
    slot_kinds = tuple(kinds[int(ro.agent_ids[b, s])] for s in (0, 1))
    goals = (int(ro.goals[b, 0]), int(ro.goals[b, 1]))
    ep = Episode(
        game=config.game,
        index=index,
        kinds=slot_kinds,
        agent_ids=(int(ro.agent_ids[b, 0]), int(ro.agent_ids[b, 1])),
        goals=goals,
        first_mover=int(ro.first_mover[b]),
        action_names=tuple(game.action_names),
        num_goals=game.num_goals,
        t_inf={s: int(v[b]) for s, v in t_inf.items()},
        outcome=_outcome(config.game, ro.stats, b),
    )
    T = len(records)
    played = [t for t in range(T) if bool(records[t][0].live[b])]
    last_prediction: list[tuple[np.ndarray, int | None] | None] = [None, None]
    for t in played:
        rec, state = records[t]
        acting = int(rec.acting[b])
        beliefs: list[np.ndarray | None] = [None, None]
        targets: list[int | None] = [None, None]
        if slot_kinds[acting] in ("ipp", "spp"):  # a new prediction of the next move
            nxt = int(ro.actions[t + 1, b]) if t + 1 < T and ro.step_valid[t + 1, b] else None
            last_prediction[acting] = (rec.predicted[b].numpy().copy(), nxt)
        for s in (0, 1):
            kind = slot_kinds[s]
            if kind == "som":
                beliefs[s] = torch.softmax(rec.estimate_logits[b, s], -1).numpy().copy()
            elif kind == "tog":
                beliefs[s] = np.eye(game.num_goals)[goals[1 - s]]
            elif kind in ("ipp", "spp") and last_prediction[s] is not None:
                beliefs[s], targets[s] = last_prediction[s]
        ep.steps.append(
            Step(
                t=t,
                acting=acting,
                action=int(rec.actions[b]),
                state={k: v[b].numpy().copy() for k, v in state.items()},
                beliefs=beliefs,
                targets=targets,
            )
        )
    return ep


# ----------------------------------------------------------------------------- drawing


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
    ax.set_ylim(0, 1.05)
    ax.tick_params(labelsize=TICK_PT)
    if kind == "nom":
        ax.set_title(f"{title}: no model of the other", fontsize=TEXT_PT)
        ax.text(
            0.5,
            0.5,
            "NOM keeps no belief\nabout the other agent",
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
        ax.text(true, min(float(values[true]) + 0.03, 0.95), "true", ha="center", fontsize=TICK_PT)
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


def _frames(ep: Episode, fig) -> Any:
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
    fig.suptitle(f"{who}; episode outcome: {ep.outcome}", fontsize=TEXT_PT, y=0.995)
    for i, step in enumerate(ep.steps):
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


def _frame_writer():
    """matplotlib's PillowWriter, handing back each frame it grabs: one draw per frame
    serves both the GIF and the HTML page."""
    from matplotlib.animation import PillowWriter

    class FrameWriter(PillowWriter):
        def grab_frame(self, **savefig_kwargs: Any) -> Any:
            super().grab_frame(**savefig_kwargs)
            return self._frames[-1]

    return FrameWriter(fps=FPS)


def write_episode(ep: Episode, folder: Path, formats: tuple[str, ...] = FORMATS) -> list[Path]:
    """Writes ``ep`` as ``<game>-episode-NNN.gif`` and/or ``.html`` in ``folder``; returns
    the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stem = folder / f"{ep.game}-episode-{ep.index:03d}"
    gif = stem.with_suffix(".gif" if "gif" in formats else ".frames.gif")
    fig = plt.figure(figsize=(9.6, 5.4))
    pngs: list[str] = []
    try:
        writer = _frame_writer()
        with writer.saving(fig, str(gif), DPI):
            for _ in _frames(ep, fig):
                image = writer.grab_frame()
                if "html" in formats:
                    buf = io.BytesIO()
                    image.save(buf, format="png")
                    pngs.append(base64.b64encode(buf.getvalue()).decode("ascii"))
    finally:
        plt.close(fig)
    written = [gif] if "gif" in formats else []
    if "gif" not in formats:
        gif.unlink()
    if "html" in formats:
        page = stem.with_suffix(".html")
        page.write_text(_html(ep, pngs))
        written.append(page)
    return written


def _html(ep: Episode, pngs: list[str]) -> str:
    """A page with every frame inline (base64 PNG), a step slider and a little JS."""
    title = html.escape(f"somlab replay: {ep.game} episode {ep.index} ({ep.outcome})")
    frames = ",\n".join(f'"data:image/png;base64,{p}"' for p in pngs)
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{title}</title>
<style>body{{font-family:sans-serif;margin:1em}} input[type=range]{{width:640px}}</style>
</head><body>
<h3>{title}</h3>
<div><button id="play">play</button>
<input type="range" id="step" min="0" max="{len(pngs) - 1}" value="0">
<span id="label"></span></div>
<img id="frame" alt="step frame">
<script>
const frames = [
{frames}
];
const slider = document.getElementById("step"), img = document.getElementById("frame");
const label = document.getElementById("label");
function show(i) {{ img.src = frames[i]; slider.value = i;
  label.textContent = "frame " + (Number(i) + 1) + " / " + frames.length; }}
slider.addEventListener("input", () => show(slider.value));
let timer = null;
document.getElementById("play").addEventListener("click", () => {{
  if (timer) {{ clearInterval(timer); timer = null; return; }}
  timer = setInterval(() => show((Number(slider.value) + 1) % frames.length), {1000 // FPS});
}});
document.addEventListener("keydown", (e) => {{
  if (e.key === "ArrowRight") show(Math.min(frames.length - 1, Number(slider.value) + 1));
  if (e.key === "ArrowLeft") show(Math.max(0, Number(slider.value) - 1));
}});
show(0);
</script></body></html>
"""


# ----------------------------------------------------------------------------- the command


def default_folder(run_id: str) -> Path:
    """``$SOMLAB_HOME/replays/<run_id>/``."""
    return tracking.project_root() / ARTIFACT_DIR / run_id


def write_replays(
    loaded: tracking.LoadedRun,
    episodes: int,
    seed: int | None = None,
    formats: tuple[str, ...] = FORMATS,
    out: Path | None = None,
    log_to: str | None = None,
    batch_width: int | None = None,
    log: bool = True,
) -> tuple[Path, list[Path]]:
    """Records ``episodes`` of ``loaded``'s run (seed default: the run's seed + 10000, as
    ``somlab eval``), writes them into ``out`` (default :func:`default_folder` of ``log_to``)
    and logs them to the MLflow run ``log_to`` (default the trained run) under ``replays/``.
    ``log=False`` logs nothing (agents from a file, no store).
    Everything is drawn in a temporary folder first, so a failure leaves ``out`` as it was.
    Returns the folder and the files."""
    config = loaded.config
    seed = config.seed + 10_000 if seed is None else seed
    log_to = log_to or loaded.run_id
    out = Path(out) if out is not None else default_folder(log_to)
    recorded = record_episodes(config, loaded.agents, episodes, seed, batch_width)
    with tempfile.TemporaryDirectory() as tmp:
        names = [p.name for ep in recorded for p in write_episode(ep, Path(tmp), formats)]
        if log:
            tracking.log_artifacts(log_to, Path(tmp), ARTIFACT_DIR)
        out.mkdir(parents=True, exist_ok=True)
        for name in names:
            shutil.copyfile(Path(tmp) / name, out / name)
    return out, [out / name for name in names]
