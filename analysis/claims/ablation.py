"""The ablation's SOM-against-NOM rows (the paper's frame and reward timing) and SOM-exact
against SOM: tables beside the claims, and the ablation's notes under them."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from analysis.claims.base import (
    ACC_KEY,
    DEFAULT_SETTING,
    PAPER_SETTING,
    T_INF_KEY,
    Claim,
    Measurements,
)
from analysis.runs import (
    EXACT,
    RATE_KEY,
    curves_of,
    eval_traces,
    runs_of,
)
from analysis.stats import (
    RunCurve,
    final_value,
    median_value,
)

# ----------------------------------------------------------------------------- the ablation


def final_upto(curve: RunCurve, episodes: float) -> float:
    """The final value (:func:`final_value`) of a curve cut at ``episodes``."""
    return final_value(curve.values[curve.steps <= episodes])


def som_vs_nom(
    m: Measurements, setting: str, cap: float = math.inf
) -> tuple[list[dict[str, Any]], list[str]]:
    """Coin: SOM's and NOM's reward on each seed both trained, at the episodes both
    reached, or at ``cap`` where that is fewer (each run's final value up to that count)."""
    runs, cache = m.runs["coin"], m.cache["coin"]
    som = {x.seed: x for x in curves_of(runs_of(runs, "som"), "train/reward", cache)}
    nom = {x.seed: x for x in curves_of(runs_of(runs, "nom"), "train/reward", cache)}
    rows = []
    for seed in sorted(set(som) & set(nom)):
        episodes = min(som[seed].last_step, nom[seed].last_step, cap)
        s, n = final_upto(som[seed], episodes), final_upto(nom[seed], episodes)
        rows.append(
            {
                "setting": setting,
                "seed": seed,
                "episodes": int(episodes),
                "som": s,
                "nom": n,
                "som_minus_nom": s - n,
            }
        )
    missing = [
        f"coin ({setting}): seed {s} has SOM or NOM only" for s in sorted(set(som) ^ set(nom))
    ]
    if not rows:
        missing.append(f"coin ({setting}): no seed with both SOM and NOM train/reward")
    return rows, missing


def _coin_budget(m: Measurements) -> int:
    """The most episodes of ``m``'s Coin SOM and NOM runs (0: none)."""
    runs = m.runs["coin"]
    both = pd.concat([runs_of(runs, "som"), runs_of(runs, "nom")])
    return int(both["episodes"].max()) if len(both) else 0


def seed_wins(rows: list[dict[str, Any]], setting: str) -> str:
    mine = [r for r in rows if r["setting"] == setting]
    if not mine:
        return "no seed with both"
    wins = sum(r["som_minus_nom"] > 0 for r in mine)
    diffs = [r["som_minus_nom"] for r in mine]
    std = f" ± {np.std(diffs, ddof=1):.3f}" if len(diffs) > 1 else ""
    return f"SOM > NOM on {wins} of {len(mine)} seeds (SOM − NOM {np.mean(diffs):+.3f}{std})"


def attach_ablation(
    claims: list[Claim], m: Measurements, ablation: Measurements, groups: tuple
) -> None:
    """Measures every claim again on the ablation's runs and writes, under each claim with a
    check that could be made there, how that check fares with the paper's setting. The
    SOM-vs-NOM rows at equal episodes go to ``coin-som-beats-baselines``."""
    again = {c.id: c for group in groups for c in group(ablation)}
    budgets = [_coin_budget(x) for x in (ablation, m)]
    shorter = (
        f"The ablation's runs trained {budgets[0]:,} Coin episodes, the main runs "
        f"{budgets[1]:,}: a check that fails with {PAPER_SETTING} may also lack the episodes."
        if budgets[0] < budgets[1]
        else ""
    )
    for c in claims:
        a = again.get(c.id)
        if a is None or not a.checks:
            continue
        c.ablation = a
        if shorter:
            c.notes.append(shorter)
        for name, ok in c.checks.items():
            if name not in a.checks:
                continue
            if ok and not a.checks[name]:
                c.notes.append(
                    f"“{name}” holds only under somlab's deviations from the paper: "
                    f"it fails with {PAPER_SETTING}."
                )
            elif ok:
                c.notes.append(f"“{name}” holds with {PAPER_SETTING} too.")
            elif a.checks[name]:
                c.notes.append(
                    f"“{name}” fails with {DEFAULT_SETTING} but holds with {PAPER_SETTING}."
                )
            else:
                c.notes.append(f"“{name}” fails with {PAPER_SETTING} too.")
    target = next((c for c in claims if c.id == "coin-som-beats-baselines"), None)
    if target is None:
        return
    # The ablation may train fewer episodes than the main runs (overnight: 700k against
    # Coin's 3M): the defaults' rows are read at the ablation's episodes, so that each seed
    # compares the two settings at one budget.
    paper_rows, _ = som_vs_nom(ablation, "paper")
    cap = max((r["episodes"] for r in paper_rows), default=math.inf)
    rows, _ = som_vs_nom(m, "defaults", cap)
    target.table = rows + paper_rows
    if paper_rows:
        target.notes.append(
            "At equal episodes on each seed (section Ablation): with the defaults "
            f"{seed_wins(target.table, 'defaults')}; with {PAPER_SETTING} "
            f"{seed_wins(target.table, 'paper')}."
        )


def exact_vs_sgd(m: Measurements) -> list[dict[str, Any]]:
    """Coin: SOM (its SGD inference) and SOM-exact on each seed both trained, at the episodes
    both reached (each run's final value up to that count): reward, inference accuracy, the
    mean t_inf of the inferred episodes (``t_inf_train``) and training episodes per second
    (the median of its log intervals up to that count);
    and, from each one's evaluation traces, the fraction of
    its episode-slots whose goal was inferred and the mean t_inf of those. The traces are
    played at each run's final checkpoint, so they are left out (None) where the two runs'
    budgets differ; None too where a run logged no such value."""
    runs, cache = m.runs["coin"], m.cache["coin"]

    def by_seed(model: str, key: str) -> dict[int, RunCurve]:
        return {x.seed: x for x in curves_of(runs_of(runs, model), key, cache)}

    models = (("som", "sgd"), (EXACT, "exact"))
    traces = {"som": eval_traces("coin")[0], EXACT: eval_traces("coin", EXACT)[0]}
    keys = (
        ("train/reward", "reward"),
        (ACC_KEY, "accuracy"),
        (T_INF_KEY, "t_inf_train"),
        (RATE_KEY, "episodes_per_s"),
    )
    curves = {(model, key): by_seed(model, key) for model, _ in models for key, _ in keys}
    reward = {model: curves[model, "train/reward"] for model, _ in models}
    rows = []
    for seed in sorted(set(reward["som"]) & set(reward[EXACT])):
        ends = (reward["som"][seed].last_step, reward[EXACT][seed].last_step)
        episodes = min(ends)
        row: dict[str, Any] = {"seed": int(seed), "episodes": int(episodes)}
        for model, name in models:
            for key, label in keys:
                curve = curves[model, key].get(seed)
                if curve is None:
                    value = float("nan")
                elif key == RATE_KEY:  # a rate: the median of its intervals up to there
                    value = median_value(curve.values[curve.steps <= episodes])
                else:
                    value = float(final_upto(curve, episodes))
                row[f"{label}_{name}"] = value if math.isfinite(value) else None
            t = traces[model]
            t = t[t["seed"] == seed] if not t.empty and ends[0] == ends[1] else t.iloc[:0]
            inferred = t["inferred"].astype(bool) if len(t) else pd.Series(dtype=bool)
            row[f"slots_{name}"] = len(t)
            row[f"inferred_{name}"] = float(inferred.mean()) if len(t) else None
            row[f"t_inf_{name}"] = (
                float(t.loc[inferred, "t_inf"].mean()) if inferred.any() else None
            )
        rows.append(row)
    return rows
