"""The runs the figures and claims use, read from the current run source into frames and curves.

Everything comes from :mod:`analysis.source` (the MLflow store through :mod:`somlab.tracking`,
or an export of it); nothing here trains or plays a game.

- **Runs used** (:func:`train_runs`): FINISHED runs with tag ``somlab.type`` = train of the
  game's experiment, except Optuna trials (tag ``somlab.study``). Figure 7 uses the runs tagged
  ``somlab.sweep`` = ``ninf``; the other figures use every other run plus the sweep's points at
  the default number of inference steps (:data:`MAIN_NUM_STEPS`: 10, Recipe 5), which are the
  main SOM runs (the reproduce protocol tags them so). Where several runs share a model (pair),
  seed and number of inference steps, the most recently started one is used, so a rerun
  replaces the run it repeats. SOM runs with ``inference.method = "exact"`` are the model
  ``som-exact`` (:data:`EXACT`), drawn beside SOM where they exist.
- **Yardsticks** (:func:`yardsticks`): a scripted player's value is the mean over its runs of
  each run's mean over all its logged points (a scripted player does not learn, so every point
  is a sample). The bounds (:func:`scripted_pair`; ``somlab.config.BOUND_PAIRS``, issue #29,
  not the paper's) are read the same way, a Recipe pairing from runs in either slot order.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
import pandas as pd

from analysis.source import current_source
from analysis.stats import RunCurve, mean_of_curves
from somlab import tracking
from somlab.config import BOUND_MODELS, LEARNED_MODELS, NUM_STEPS_DEFAULT

GAMES = ("coin", "recipe", "door")
MODELS = LEARNED_MODELS
EXACT = "som-exact"
"""SOM with exact goal inference (``inference.method = "exact"``): a model of its own in
the figures, not one of the paper's, drawn where its runs exist and never reported missing."""
LABEL = {
    "som": "SOM",
    EXACT: "SOM-exact",
    "tog": "TOG",
    "nom": "NOM",
    "ipp": "IPP",
    "spp": "SPP",
    "random": "random",
    "greedy-own": "greedy-own",
    "greedy-both": "greedy-both",
    "greedy-all": "greedy-all",
    **{name: name for names in BOUND_MODELS.values() for name in names},
}
NINF_SWEEP = "ninf"
MAIN_NUM_STEPS = NUM_STEPS_DEFAULT
"""The number of inference steps of each game's main runs (the config default: the paper's 10,
and 5 on Recipe)."""

# the metric that measures "how well a model plays" each game (its Figure 1/3/4 quantity)
SCORE_KEY = {"coin": "train/reward", "recipe": "recipe/win", "door": "door/success"}

RATE_KEY = tracking.INTERVAL_RATE_KEY
"""Each log interval's training episodes per second: as the trainer logs it, else derived
from ``perf/wall_s`` (:func:`somlab.tracking.interval_rate_curve`). The logged
``perf/episodes_per_s`` is the mean since the process started the phase, which a pause of
the queue (SIGSTOP, to run CI on a quiet machine) drags down for the rest of the sitting."""

Histories = dict[tuple[str, str], RunCurve]
"""``{(run_id, key): RunCurve}``, as :func:`histories` gives them."""


# ----------------------------------------------------------------------------- what is missing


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
    frame = frame[~_against_a_still_opponent(frame)]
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
    exact = _column(frame, "params.inference.method").fillna("").astype(str) == "exact"
    model = model.where(~(exact & (model == "som")), EXACT)
    opponent = opponent.where(~(exact & (opponent == "som")), EXACT)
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


def _against_a_still_opponent(frame: pd.DataFrame) -> pd.Series:
    """Runs of a learned model against an opponent that does not learn (a scripted player,
    or a learned one frozen by ``train.opponent_learns``; issue #29, not the paper's): they
    are ``experiments/frozen_opponents.py``'s, never the figures' pairings."""
    model = _column(frame, "params.model").fillna("").astype(str)
    opponent = _column(frame, "params.opponent").fillna("").astype(str)
    scripted = model.isin(LEARNED_MODELS) & (opponent != "") & ~opponent.isin(LEARNED_MODELS)
    learns = _column(frame, "params.train.opponent_learns").fillna("True").astype(str)
    return scripted | (learns == "False")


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


def som_runs(runs: pd.DataFrame, game: str, exact: bool = False) -> dict[str, pd.DataFrame]:
    """The runs in which a SOM agent plays, by label: ``{"SOM": rows}`` on Coin and Door;
    on Recipe one entry per pairing, ``"SOM vs NOM"`` (either slot order), ``"SOM vs SOM"``.
    ``exact``: also ``{"SOM-exact": rows}`` where such runs exist (Coin and Door)."""
    if runs.empty:
        return {}
    if game != "recipe":
        out = {}
        for model in ("som", EXACT) if exact else ("som",):
            rows = runs_of(runs, model)
            if not rows.empty:
                out[LABEL[model]] = rows
        return out
    out = {}
    for other in MODELS:
        rows = pd.concat([runs_of(runs, "som", other), runs_of(runs, other, "som")])
        rows = rows.drop_duplicates("run_id")
        if not rows.empty:
            out[f"SOM vs {LABEL[other]}"] = rows
    return out


# ----------------------------------------------------------------------------- curves


def histories(runs: pd.DataFrame, keys: Iterable[str]) -> Histories:
    """``{(run_id, key): RunCurve}`` for every run in ``runs`` that logged ``key``."""
    keys = list(dict.fromkeys(keys))
    if runs.empty or not keys:
        return {}
    seeds = dict(zip(runs["run_id"], runs["seed"], strict=True))
    out: Histories = {}
    for run_id, seed in seeds.items():
        for key in keys:
            curve = _remember(("history", run_id, key), lambda r=run_id, k=key: _history(r, k))
            if curve is not None:
                out[(run_id, key)] = RunCurve(run_id, int(seed), curve[0], curve[1])
    return out


def _history(run_id: str, key: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(episode counts, values) of one metric of one run, one value per episode count (the
    last logged wins), ascending; None when the run never logged it. :data:`RATE_KEY` is
    :func:`somlab.tracking.interval_rate_curve`: logged, else derived from the run's
    wall-clock points."""
    if key == RATE_KEY:
        long = current_source().metric_history([run_id], [RATE_KEY, tracking.WALL_KEY])
        rates = tracking.interval_rate_curve(long)
        if not rates:
            return None
        steps, values = zip(*rates, strict=True)
        return np.array(steps, dtype=float), np.array(values, dtype=float)
    long = current_source().metric_history([run_id], [key])
    if long.empty:
        return None
    long = long.drop_duplicates("step", keep="last").sort_values("step", kind="stable")
    return long["step"].to_numpy(dtype=float), long["value"].to_numpy(dtype=float)


def curves_of(runs: pd.DataFrame, key: str, cache: Histories | None = None) -> list[RunCurve]:
    """The curves of ``key`` of every run in ``runs`` that logged it (seed order)."""
    cache = cache if cache is not None else histories(runs, [key])
    found = [cache[(r, key)] for r in runs["run_id"] if (r, key) in cache]
    return sorted(found, key=lambda c: c.seed)


def model_curves(
    runs: pd.DataFrame,
    game: str,
    key: str,
    models: Sequence[str] = MODELS,
    cache: Histories | None = None,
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


def pair_curves(
    runs: pd.DataFrame, a: str, b: str, cache: Histories | None = None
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


def som_slot_curves(rows: pd.DataFrame, game: str, key: str, cache: Histories) -> list[RunCurve]:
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


def missing_bound(game: str, a: str, b: str) -> str:
    what = a if a == b else f"{a}-vs-{b} (either slot order)"
    return f"{game}: no finished runs of scripted pair {what} (bound)"


def scripted_pair(game: str, a: str, b: str) -> float | None:
    """A scripted pairing's score, read as :func:`yardsticks` reads a yardstick: on Recipe
    the win fraction of player ``a`` against player ``b`` (from runs in either slot order;
    ``a == b``: of one player of the pair), on Door (``a == b``) the pair's success; None
    where no run of the pairing logged it."""
    runs = train_runs(game)
    if game == "recipe":
        curves, _ = pair_curves(runs, a, b)
    else:
        curves = curves_of(runs_of(runs, a, b), SCORE_KEY[game]) if a == b else []
    if not curves:
        return None
    return float(np.mean([c.values.mean() for c in curves]))


# ----------------------------------------------------------------------------- eval traces


def eval_traces(game: str, model: str = "som") -> tuple[pd.DataFrame, list[str]]:
    """The SOM slots' rows of the ``eval_trace.json`` tables of evaluation runs of the
    game's finished (main, not sweep) training runs in which SOM plays (``model`` =
    :data:`EXACT`: SOM-exact's runs instead).

    Returns ``(rows, missing)``; rows have columns episode, slot, inferred (bool), t_inf
    (int, game step, 1-based, -1 if not inferred), eval_run, source_run, seed.
    """
    rows, missing = _remember(("eval_traces", game, model), lambda: _eval_traces(game, model))
    return rows.copy(), list(missing)


def _som_evals(game: str, model: str) -> tuple[list[tuple[str, str]], dict[str, int], list[str]]:
    """The (eval run, training run) pairs of the evaluations of the game's main training
    runs in which SOM (``model`` = :data:`EXACT`: SOM-exact) plays, each training run's
    seed, and what is missing when there are no such training runs."""
    runs = train_runs(game)
    if model == EXACT:
        exact = runs_of(runs, EXACT)
        groups = [exact] if not exact.empty else []
    else:
        groups = list(som_runs(runs, game).values())
    if not groups:
        return [], {}, [missing_model(game, model)]
    sources = pd.concat(groups)
    seed_of = dict(zip(sources["run_id"], sources["seed"], strict=True))
    evals = current_source().finished_runs(game, "eval")
    pairs: list[tuple[str, str]] = []
    if not evals.empty:
        source = _column(evals, "tags.somlab.source_run")
        keep = source.isin(list(seed_of))
        pairs = list(zip(evals["run_id"][keep], source[keep], strict=True))
    return pairs, seed_of, []


def eval_tables(game: str) -> tuple[pd.DataFrame, list[str]]:
    """Every slot's rows of the ``eval_trace.json`` tables of the evaluations of the game's
    main SOM training runs (as :func:`eval_traces` finds them), with all their columns, for
    :mod:`analysis.mechanism`; ``episode`` made unique across the tables (``<eval run>:<n>``),
    and the columns eval_run, source_run, seed added. Returns ``(rows, missing)``; a run
    without a readable table is left out, and no table at all gives an empty frame and a
    line saying so, never an error."""
    rows, missing = _remember(("eval_tables", game), lambda: _eval_tables(game))
    return rows.copy(), list(missing)


def _eval_tables(game: str) -> tuple[pd.DataFrame, list[str]]:
    pairs, seed_of, missing = _som_evals(game, "som")
    if missing:
        return pd.DataFrame(), missing
    parts = []
    for eval_run, source_run in pairs:
        table = current_source().eval_trace(eval_run)
        if table is None or table.empty or not {"episode", "slot", "model"} <= set(table):
            continue
        table = table.assign(
            episode=[f"{eval_run}:{int(e)}" for e in table["episode"]],
            eval_run=eval_run,
            source_run=source_run,
            seed=int(seed_of[source_run]),
        )
        parts.append(table)
    if not parts:
        return pd.DataFrame(), [
            f"{game}: no eval traces (eval_trace.json) of finished SOM training runs"
        ]
    return pd.concat(parts, ignore_index=True), []


def _eval_traces(game: str, model: str) -> tuple[pd.DataFrame, list[str]]:
    columns = ["episode", "slot", "inferred", "t_inf", "eval_run", "source_run", "seed"]
    pairs, seed_of, missing = _som_evals(game, model)
    if missing:
        return pd.DataFrame(columns=columns), missing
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
