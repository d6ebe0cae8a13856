"""Reading logged runs back for the figures and the report (SPEC §5–6).

Everything comes from the current run source (:mod:`analysis.source`: the MLflow store
through :mod:`somlab.tracking`, or an export of it); nothing here trains or plays a game.

Conventions every figure and claim shares:

- **Runs used**: FINISHED runs with tag ``somlab.type`` = train of the game's experiment,
  except Optuna trials (tag ``somlab.study``). Figure 7 uses the runs tagged ``somlab.sweep``
  = ``ninf``; the other figures use every other run plus the sweep's points at the default
  number of inference steps (:data:`MAIN_NUM_STEPS`: 10, Recipe 5), which are the main SOM runs (the
  reproduce protocol tags them so). Where several runs share a model (pair), seed and number
  of inference steps, the most recently started one is used, so a rerun replaces the run it
  repeats.
- **Curves over seeds**: every seed's curve is linearly interpolated onto one episode grid (the
  union of the logged episode counts, thinned to at most :data:`MAX_GRID_POINTS`) restricted to
  the range every seed covers, so a curve ends at the shortest seed's last logged point; the
  band is the mean ± the sample standard deviation (ddof = 1; 0 for a single seed).
- **Final value** of a run: the mean of its last :data:`FINAL_FRACTION` (10%) of logged points
  of that metric (at least one point); over seeds, the mean and sample std of the finals.
- **Yardsticks**: a scripted player's value is the mean over its runs of each run's mean over
  all its logged points (a scripted player does not learn, so every point is a sample).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter

from analysis.source import current_source
from somlab.config import NUM_STEPS_DEFAULT

GAMES = ("coin", "recipe", "door")
MODELS = ("som", "tog", "nom", "ipp", "spp")
LABEL = {
    "som": "SOM",
    "tog": "TOG",
    "nom": "NOM",
    "ipp": "IPP",
    "spp": "SPP",
    "random": "random",
    "greedy-own": "greedy-own",
    "greedy-both": "greedy-both",
    "greedy-all": "greedy-all",
}
# the paper's colours (Figures 2 and 4 captions)
COLOR = {
    "som": "tab:green",
    "tog": "tab:blue",
    "nom": "tab:red",
    "ipp": "m",
    "spp": "tab:orange",
}
GAME_COLOR = {"coin": "tab:blue", "recipe": "tab:red", "door": "tab:green"}
GAME_TITLE = {"coin": "Coin", "recipe": "Recipe", "door": "Door"}
X_LABEL = "training episodes"
X_LABEL_RECIPE = "training episodes (adversarial game, after pre-training)"
NINF_SWEEP = "ninf"
NINF_STEPS = (1, 5, 10, 20)
MAIN_NUM_STEPS = NUM_STEPS_DEFAULT
"""The number of inference steps of each game's main runs (the config default: the paper's 10,
and 5 on Recipe)."""
FINAL_FRACTION = 0.1
MAX_GRID_POINTS = 400
DEFAULT_OUT = Path("figures")

# the metric that measures "how well a model plays" each game (its Figure 1/3/4 quantity)
SCORE_KEY = {"coin": "train/reward", "recipe": "recipe/win", "door": "door/success"}
SCORE_LABEL = {
    "coin": "mean reward per episode",
    "recipe": "win fraction",
    "door": "success fraction",
}


# ----------------------------------------------------------------------------- results


@dataclass
class Missing:
    """A figure (or claim) that lacks runs: ``items`` say which, one line each, e.g.
    ``"coin: no finished runs of model spp"``. ``paths`` holds what could still be drawn
    from the runs that do exist (empty when nothing could be drawn)."""

    figure: str
    items: list[str]
    paths: list[Path] = field(default_factory=list)

    def __str__(self) -> str:
        drawn = "partly drawn" if self.paths else "not drawn"
        return f"{self.figure} ({drawn}): " + "; ".join(self.items)


DrawResult = list[Path] | Missing


def finish(figure: str, paths: list[Path], missing: list[str]) -> DrawResult:
    """``paths`` when nothing is missing, else a :class:`Missing` carrying them."""
    return Missing(figure, missing, paths) if missing else paths


def result_paths(result: DrawResult) -> list[Path]:
    return result.paths if isinstance(result, Missing) else list(result)


def result_missing(result: DrawResult) -> list[str]:
    return result.items if isinstance(result, Missing) else []


def missing_model(game: str, model: str) -> str:
    return f"{game}: no finished runs of model {model}"


def missing_pair(a: str, b: str) -> str:
    if a == b:
        return f"recipe: no finished runs of pair {a}-vs-{a}"
    return f"recipe: no finished runs of pair {a}-vs-{b} (either slot order)"


def missing_yardstick(game: str, name: str) -> str:
    return f"{game}: no finished runs of scripted player {name} (yardstick)"


def missing_metric(game: str, what: str, key: str) -> str:
    return f"{game}: finished runs of {what} log no {key}"


# ----------------------------------------------------------------------------- one snapshot

_SNAPSHOT: dict[tuple, Any] | None = None


@contextmanager
def snapshot() -> Iterator[None]:
    """Within this block every query to the run source is made once and its answer reused,
    so that all figures and the report of one :func:`analysis.draw_all` read the same runs
    (and read them once). Outside it, every call reads the source afresh."""
    global _SNAPSHOT
    outer = _SNAPSHOT
    _SNAPSHOT = {} if outer is None else outer
    try:
        yield
    finally:
        _SNAPSHOT = outer


def _remember(key: tuple, compute: Callable[[], Any]) -> Any:
    if _SNAPSHOT is None:
        return compute()
    key = (current_source().key, *key)
    if key not in _SNAPSHOT:
        _SNAPSHOT[key] = compute()
    return _SNAPSHOT[key]


# ----------------------------------------------------------------------------- runs


def train_runs(game: str, sweep: str | None = None, ablation: str | None = None) -> pd.DataFrame:
    """Finished training runs of ``game`` (not Optuna trials), one row per run, the latest
    per setting.

    ``sweep=None``: the main runs (no ``somlab.sweep`` tag, or the sweep's point at
    :data:`MAIN_NUM_STEPS`); else the runs with that ``somlab.sweep`` tag value.
    ``ablation=None``: runs without a ``somlab.ablation`` tag (the defaults); else only the
    runs with that tag value (the same models under a changed setting).
    Columns: run_id, model, opponent (the slot-1 model, never empty), seed (int), num_steps
    (int, ``inference.num_steps``), episodes (int, the ``episodes`` param), frozen (int,
    ``train.recipe_frozen_episodes``), start_time.
    """
    return _remember(
        ("train_runs", game, sweep, ablation), lambda: _train_runs(game, sweep, ablation)
    ).copy()


def _steps(frame: pd.DataFrame, game: str) -> pd.Series:
    """SOM's inference steps of each run: ``inference.num_steps``, where 0 (the default)
    stands for the game's :data:`MAIN_NUM_STEPS`."""
    steps = _ints(_column(frame, "params.inference.num_steps"))
    return steps.where(steps != 0, MAIN_NUM_STEPS[game])


def _train_runs(game: str, sweep: str | None, ablation: str | None = None) -> pd.DataFrame:
    frame = current_source().finished_runs(game, "train")
    columns = [
        "run_id",
        "model",
        "opponent",
        "seed",
        "num_steps",
        "episodes",
        "frozen",
        "start_time",
    ]
    if frame.empty:
        return pd.DataFrame(columns=columns)
    frame = frame[_column(frame, "tags.somlab.study").fillna("").astype(str) == ""]
    frame = frame[_column(frame, "tags.somlab.ablation").fillna("").astype(str) == (ablation or "")]
    sweep_tag = _column(frame, "tags.somlab.sweep").fillna("").astype(str)
    if sweep:
        frame = frame[sweep_tag == sweep]
    else:
        num_steps = _steps(frame, game)
        frame = frame[(sweep_tag == "") | (num_steps == MAIN_NUM_STEPS[game])]
    if frame.empty:
        return pd.DataFrame(columns=columns)
    model = _column(frame, "params.model").fillna("").astype(str)
    opponent = _column(frame, "params.opponent").fillna("").astype(str)
    out = pd.DataFrame(
        {
            "run_id": frame["run_id"].astype(str),
            "model": model,
            "opponent": opponent.where(opponent != "", model),
            "seed": _ints(_column(frame, "params.seed")),
            "num_steps": _steps(frame, game),
            "episodes": _ints(_column(frame, "params.episodes")),
            "frozen": _ints(_column(frame, "params.train.recipe_frozen_episodes")),
            "start_time": frame["start_time"],
        }
    )
    out = out.sort_values("start_time").drop_duplicates(
        ["model", "opponent", "seed", "num_steps"], keep="last"
    )
    return out.sort_values(["model", "opponent", "num_steps", "seed"]).reset_index(drop=True)


def _column(frame: pd.DataFrame, name: str) -> pd.Series:
    if name in frame:
        return frame[name]
    return pd.Series([None] * len(frame), index=frame.index, dtype=object)


def _ints(series: pd.Series) -> pd.Series:
    return pd.to_numeric(series, errors="coerce").fillna(-1).astype(int)


def runs_of(runs: pd.DataFrame, model: str, opponent: str | None = None) -> pd.DataFrame:
    """The rows of ``model`` in slot 0 and ``opponent`` (default: the same) in slot 1."""
    if runs.empty:
        return runs
    opponent = opponent or model
    return runs[(runs["model"] == model) & (runs["opponent"] == opponent)]


# ----------------------------------------------------------------------------- curves


@dataclass
class RunCurve:
    """One run's logged history of one quantity (steps = episode counts, ascending)."""

    run_id: str
    seed: int
    steps: np.ndarray
    values: np.ndarray

    @property
    def last_step(self) -> int:
        return int(self.steps[-1])

    @property
    def final(self) -> float:
        return final_value(self.values)


def final_value(values: Sequence[float] | np.ndarray) -> float:
    """The mean of the last :data:`FINAL_FRACTION` of ``values`` (at least one point)."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return math.nan
    k = max(1, math.ceil(FINAL_FRACTION * values.size))
    return float(values[-k:].mean())


def histories(runs: pd.DataFrame, keys: Iterable[str]) -> dict[tuple[str, str], RunCurve]:
    """``{(run_id, key): RunCurve}`` for every run in ``runs`` that logged ``key``."""
    keys = list(dict.fromkeys(keys))
    if runs.empty or not keys:
        return {}
    seeds = dict(zip(runs["run_id"], runs["seed"], strict=True))
    out: dict[tuple[str, str], RunCurve] = {}
    for run_id, seed in seeds.items():
        for key in keys:
            curve = _remember(("history", run_id, key), lambda r=run_id, k=key: _history(r, k))
            if curve is not None:
                out[(run_id, key)] = RunCurve(run_id, int(seed), curve[0], curve[1])
    return out


def _history(run_id: str, key: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(episode counts, values) of one metric of one run, one value per episode count (the
    last logged wins), ascending; None when the run never logged it."""
    long = current_source().metric_history([run_id], [key])
    if long.empty:
        return None
    long = long.drop_duplicates("step", keep="last").sort_values("step")
    return long["step"].to_numpy(dtype=float), long["value"].to_numpy(dtype=float)


def curves_of(
    runs: pd.DataFrame, key: str, cache: dict[tuple[str, str], RunCurve] | None = None
) -> list[RunCurve]:
    """The curves of ``key`` of every run in ``runs`` that logged it (seed order)."""
    cache = cache if cache is not None else histories(runs, [key])
    found = [cache[(r, key)] for r in runs["run_id"] if (r, key) in cache]
    return sorted(found, key=lambda c: c.seed)


def mean_of_curves(a: RunCurve, b: RunCurve) -> RunCurve:
    """The pointwise mean of two quantities of one run (at the episode counts both logged)."""
    common, ia, ib = np.intersect1d(a.steps, b.steps, return_indices=True)
    return RunCurve(a.run_id, a.seed, common, (a.values[ia] + b.values[ib]) / 2)


@dataclass
class Band:
    """Curves of several seeds on one episode grid: mean and sample std over seeds."""

    grid: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    seeds: list[int]


def band(curves: Sequence[RunCurve]) -> Band:
    """Aligns ``curves`` (one per seed) on a common episode grid; see the module docstring."""
    if not curves:
        raise ValueError("band() needs at least one curve")
    lo = max(c.steps[0] for c in curves)
    hi = min(c.steps[-1] for c in curves)
    grid = np.unique(np.concatenate([c.steps for c in curves]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    if grid.size == 0:  # the seeds share no episode range: fall back to the shortest
        shortest = min(curves, key=lambda c: c.steps[-1])
        grid = shortest.steps
    if grid.size > MAX_GRID_POINTS:
        grid = grid[np.linspace(0, grid.size - 1, MAX_GRID_POINTS).round().astype(int)]
    stacked = np.stack([np.interp(grid, c.steps, c.values) for c in curves])
    std = stacked.std(axis=0, ddof=1) if len(curves) > 1 else np.zeros(grid.size)
    return Band(grid, stacked.mean(axis=0), std, [c.seed for c in curves])


@dataclass
class Final:
    """The final values of one quantity, one per run (= per seed; see :func:`final_value`)."""

    values: np.ndarray
    seeds: list[int]
    run_ids: list[str]
    episodes: list[int]
    """Last logged episode count of each run (its training budget as reached)."""

    @property
    def mean(self) -> float:
        return float(self.values.mean())

    @property
    def std(self) -> float:
        return float(self.values.std(ddof=1)) if self.values.size > 1 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean,
            "std": self.std,
            "n_seeds": int(self.values.size),
            "seeds": self.seeds,
            "per_run": [float(v) for v in self.values],
            "episodes": [min(self.episodes), max(self.episodes)],
            "run_ids": self.run_ids,
        }


def finals(curves: Sequence[RunCurve]) -> Final | None:
    """Final value of each curve; None when there is none."""
    if not curves:
        return None
    ordered = sorted(curves, key=lambda c: c.seed)
    return Final(
        np.array([c.final for c in ordered], dtype=float),
        [c.seed for c in ordered],
        [c.run_id for c in ordered],
        [c.last_step for c in ordered],
    )


# ----------------------------------------------------------------------------- Recipe pairs


def pair_curves(
    runs: pd.DataFrame, a: str, b: str, cache: dict[tuple[str, str], RunCurve] | None = None
) -> tuple[list[RunCurve], list[RunCurve]]:
    """Recipe: the win-fraction curves of player ``a`` and of player ``b`` in the pairing
    a–b, from runs in either slot order (slot 0 logs ``recipe/win``, slot 1
    ``recipe/win_opponent``). For a same-type pair (a == b) both lists hold, per run, the
    mean of the two slots' win fractions (the win fraction of one player of that type)."""
    keys = ("recipe/win", "recipe/win_opponent")
    if a == b:
        rows = runs_of(runs, a)
        cache = cache if cache is not None else histories(rows, keys)
        both = [
            mean_of_curves(cache[(r, keys[0])], cache[(r, keys[1])])
            for r in rows["run_id"]
            if (r, keys[0]) in cache and (r, keys[1]) in cache
        ]
        both.sort(key=lambda c: c.seed)
        return both, both
    forward, backward = runs_of(runs, a, b), runs_of(runs, b, a)
    if cache is None:
        cache = histories(pd.concat([forward, backward]), keys)
    wins_a = curves_of(forward, keys[0], cache) + curves_of(backward, keys[1], cache)
    wins_b = curves_of(forward, keys[1], cache) + curves_of(backward, keys[0], cache)
    return sorted(wins_a, key=lambda c: c.seed), sorted(wins_b, key=lambda c: c.seed)


def som_runs(runs: pd.DataFrame, game: str) -> dict[str, pd.DataFrame]:
    """The runs in which a SOM agent plays, by label: ``{"SOM": rows}`` on Coin and Door;
    on Recipe one entry per pairing, ``"SOM vs NOM"`` (either slot order), ``"SOM vs SOM"``."""
    if runs.empty:
        return {}
    if game != "recipe":
        rows = runs_of(runs, "som")
        return {"SOM": rows} if not rows.empty else {}
    out = {}
    for other in MODELS:
        rows = pd.concat([runs_of(runs, "som", other), runs_of(runs, other, "som")])
        rows = rows.drop_duplicates("run_id")
        if not rows.empty:
            out[f"SOM vs {LABEL[other]}"] = rows
    return out


# ----------------------------------------------------------------------------- yardsticks


def yardsticks(game: str, key: str, names: Sequence[str]) -> tuple[dict[str, float], list[str]]:
    """Scripted players' mean ``key``: ``({name: value}, missing)`` (see module docstring)."""
    runs = train_runs(game)
    values: dict[str, float] = {}
    missing: list[str] = []
    for name in names:
        rows = runs_of(runs, name)
        curves = curves_of(rows, key)
        if curves:
            values[name] = float(np.mean([c.values.mean() for c in curves]))
        else:
            missing.append(missing_yardstick(game, name))
    return values, missing


def draw_yardsticks(ax: Axes, values: dict[str, float]) -> None:
    """Horizontal dashed grey lines, each labelled with its player's name at the right;
    players at the same value (to two decimals) share one label instead of overprinting."""
    styles = ("--", "-.", ":", (0, (5, 1)))
    groups: dict[str, list[str]] = {}
    for i, (name, value) in enumerate(values.items()):
        ax.axhline(value, color="0.45", lw=1.0, ls=styles[i % len(styles)], zorder=1)
        groups.setdefault(f"{value:.2f}", []).append(LABEL.get(name, name))
    for shown, names in groups.items():
        ax.annotate(
            f"{' = '.join(names)} ({shown})",
            xy=(1.0, float(shown)),
            xycoords=("axes fraction", "data"),
            xytext=(-2, 2),
            textcoords="offset points",
            ha="right",
            va="bottom",
            fontsize=7,
            color="0.35",
        )


# ----------------------------------------------------------------------------- drawing


def new_figure(
    panels: int = 1, width: float | None = None, height: float = 3.2, sharey: bool = False
) -> Figure:
    """A figure with one row of ``panels`` axes (the paper's layout), drawn by the Agg
    canvas: no display, no pyplot, and the caller's matplotlib backend left alone."""
    width = width or (5.5 if panels == 1 else 3.4 * panels)
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    fig.subplots(1, panels, squeeze=False, sharey=sharey)
    return fig


def draw_band(ax: Axes, b: Band, label: str, color: str, ls: str = "-") -> None:
    """The mean line and a shaded ± std band; the legend label says how many seeds."""
    n = len(b.seeds)
    text = f"{label} ({n} seed{'s' if n != 1 else ''})"
    ax.plot(b.grid, b.mean, color=color, lw=1.5, ls=ls, label=text)
    if n > 1:
        ax.fill_between(b.grid, b.mean - b.std, b.mean + b.std, color=color, alpha=0.2, lw=0)


def _episodes(x: float, _pos: Any = None) -> str:
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:g}{suffix}"
    return f"{x:g}"


def episode_axis(ax: Axes, label: str = X_LABEL) -> None:
    """x-axis in real units: training episodes, ticks like 500k, 2M."""
    ax.set_xlabel(label)
    ax.xaxis.set_major_formatter(FuncFormatter(_episodes))


def no_data(ax: Axes, text: str = "no runs") -> None:
    """An empty panel that says so (its x-axis keeps its label, loses its ticks)."""
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.5")
    ax.set_xticks([])


def save(fig: Figure, name: str, out_dir: Path | str = DEFAULT_OUT) -> list[Path]:
    """Writes ``<out_dir>/<name>.png`` (150 dpi) and ``.pdf``; returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{name}.png", out / f"{name}.pdf"]
    fig.savefig(paths[0], dpi=150)
    # the layout is solved once, for the PNG; the PDF keeps it (same inches, same points)
    fig.set_layout_engine("none")
    fig.savefig(paths[1])
    return paths


# ----------------------------------------------------------------------------- by model


def model_curves(
    runs: pd.DataFrame,
    game: str,
    key: str,
    models: Sequence[str] = MODELS,
    cache: dict[tuple[str, str], RunCurve] | None = None,
) -> tuple[dict[str, list[RunCurve]], list[str]]:
    """``({model: curves of key, one per seed}, missing)`` for models playing themselves."""
    cache = cache if cache is not None else histories(runs, [key])
    out: dict[str, list[RunCurve]] = {}
    missing: list[str] = []
    for model in models:
        rows = runs_of(runs, model)
        curves = curves_of(rows, key, cache)
        if rows.empty:
            missing.append(missing_model(game, model))
        elif not curves:
            missing.append(missing_metric(game, f"model {model}", key))
        else:
            out[model] = curves
    return out, missing


def som_slot_curves(
    rows: pd.DataFrame, game: str, key: str, cache: dict[tuple[str, str], RunCurve]
) -> list[RunCurve]:
    """The SOM player's ``key`` in each run of ``rows``. On Recipe the score keys are per
    slot (``recipe/win`` = slot 0, ``recipe/win_opponent`` = slot 1): the SOM slot's key is
    taken (the mean of both when SOM plays SOM). ``cache`` must hold both slot keys."""
    if game != "recipe" or key != "recipe/win":
        return curves_of(rows, key, cache)
    out = []
    for row in rows.itertuples():
        a, b = (row.run_id, "recipe/win"), (row.run_id, "recipe/win_opponent")
        if row.model == "som" and row.opponent == "som":
            if a in cache and b in cache:
                out.append(mean_of_curves(cache[a], cache[b]))
        elif row.model == "som" and a in cache:
            out.append(cache[a])
        elif row.opponent == "som" and b in cache:
            out.append(cache[b])
    return sorted(out, key=lambda c: c.seed)


def game_keys(game: str, key: str) -> list[str]:
    """The keys to fetch so that :func:`som_slot_curves` can pick the SOM slot's ``key``."""
    return ["recipe/win", "recipe/win_opponent"] if key == "recipe/win" else [key]


# ----------------------------------------------------------------------------- eval traces


def eval_traces(game: str) -> tuple[pd.DataFrame, list[str]]:
    """The SOM slots' rows of the ``eval_trace.json`` tables of evaluation runs of the
    game's finished (main, not sweep) training runs in which SOM plays.

    Returns ``(rows, missing)``; rows have columns episode, slot, inferred (bool), t_inf
    (int, game step, 1-based, -1 if not inferred), eval_run, source_run, seed.
    """
    rows, missing = _remember(("eval_traces", game), lambda: _eval_traces(game))
    return rows.copy(), list(missing)


def _eval_traces(game: str) -> tuple[pd.DataFrame, list[str]]:
    columns = ["episode", "slot", "inferred", "t_inf", "eval_run", "source_run", "seed"]
    runs = train_runs(game)
    groups = list(som_runs(runs, game).values())
    if not groups:
        return pd.DataFrame(columns=columns), [missing_model(game, "som")]
    sources = pd.concat(groups)
    seed_of = dict(zip(sources["run_id"], sources["seed"], strict=True))
    evals = current_source().finished_runs(game, "eval")
    pairs: list[tuple[str, str]] = []
    if not evals.empty:
        source = _column(evals, "tags.somlab.source_run")
        keep = source.isin(list(seed_of))
        pairs = list(zip(evals["run_id"][keep], source[keep], strict=True))
    parts = []
    for eval_run, source_run in pairs:
        table = current_source().eval_trace(eval_run)  # None: the run has no table
        if table is None or table.empty or not {"model", "inferred", "t_inf"} <= set(table):
            continue
        som = table[(table["model"] == "som") & table["inferred"].notna()]
        parts.append(
            pd.DataFrame(
                {
                    "episode": som["episode"].astype(int),
                    "slot": som["slot"].astype(int),
                    "inferred": som["inferred"].astype(bool),
                    "t_inf": som["t_inf"].astype(int),
                    "eval_run": eval_run,
                    "source_run": source_run,
                    "seed": int(seed_of[source_run]),
                }
            )
        )
    if not parts:
        return pd.DataFrame(columns=columns), [
            f"{game}: no eval traces (eval_trace.json) of finished SOM training runs"
        ]
    return pd.concat(parts, ignore_index=True)[columns], []


def draw_model_curves(
    name: str,
    game: str,
    key: str,
    yardstick_names: Sequence[str],
    ylabel: str,
    title: str,
    out_dir: Path | str,
    ylim: tuple[float, float] | None = None,
) -> DrawResult:
    """One panel: ``key`` vs episodes for the five models (mean ± std over seeds) with the
    scripted yardsticks as dashed lines (Figures 1 and 4)."""
    curves, missing = model_curves(train_runs(game), game, key, MODELS)
    ys, ys_missing = yardsticks(game, key, yardstick_names)
    missing += ys_missing
    if not curves and not ys:
        return Missing(name, missing)
    fig = new_figure(1, width=6.0, height=4.0)
    ax = fig.axes[0]
    for model, runs in curves.items():
        draw_band(ax, band(runs), LABEL[model], COLOR[model])
    draw_yardsticks(ax, ys)
    episode_axis(ax)
    ax.set_ylabel(ylabel)
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.set_title(title)
    if curves:
        ax.legend(fontsize=8, loc="upper left")
    return finish(name, save(fig, name, out_dir), missing)
