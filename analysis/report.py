"""The report: each claim of SPEC §6 beside what the logged runs measure (``REPORT.md`` and
``report.json`` beside the figures).

Every claim quotes the paper's sentence and gives, for each quantity, the paper's value, the
measured value ± the std over seeds, the seeds and the episodes. Quantities are

- *measured* (:class:`~analysis.stats.Final`): a run's final value
  (:func:`analysis.stats.final_value`: the mean of its last 10% of logged points of the
  metric); over seeds, the mean and the sample std;
- *derived* (:class:`Derived`): computed from measured ones (a difference, a relative
  margin, a gain, an episode count, a fraction of evaluation episodes). Its value is computed
  from the inputs' means (or the pooled episodes), and that is what the checks use; its ± is
  the sample std of the same quantity computed seed by seed, where the inputs pair by seed.

Each claim has named checks; its verdict is

- "does not hold" when a check that could be made fails,
- "no data (missing: ...)" when every check made passes but some runs it needs are absent
  (or none could be made),
- "holds" when every check passes and nothing is missing.

The tolerances that turn the paper's words into checks are the constants below. Claims about
Coin are measured a second time on the ablation runs (SOM and NOM with the paper's frame and
reward timing, tag ``somlab.ablation``): where a check holds only with somlab's defaults, the
report says so under the claim.
"""

from __future__ import annotations

import importlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from analysis import inference_cdf, inference_steps
from analysis.plotting import GAME_TITLE, DrawResult, result_missing, result_paths
from analysis.runs import (
    EXACT,
    GAMES,
    LABEL,
    MAIN_NUM_STEPS,
    MODELS,
    RATE_KEY,
    SCORE_KEY,
    curves_of,
    eval_traces,
    histories,
    missing_metric,
    missing_model,
    missing_pair,
    pair_curves,
    runs_of,
    snapshot,
    som_runs,
    train_runs,
)
from analysis.stats import (
    FINAL_FRACTION,
    Final,
    RunCurve,
    band,
    final_value,
    finals,
    mean_of_curves,
    median_value,
)
from somlab.config import NINF_STEPS

ABOUT_EQUAL = 0.15
"""Two quantities are "about as many" when they differ by less than 15% of the larger; one is
"clearly more" (or the other "not as many") when it exceeds the other by at least that much,
and "slightly more" when it exceeds it by less."""
FEW = 0.25
""""Few Neither coins": at most a quarter of the Self coins."""
RANGE_SLACK = 0.05
"""A stated range "about 75–80%" is checked as [75 − 5, 80 + 5]%; "about 50%" as [45, 55]%."""
TIE = 0.05
"""Two win fractions "tie" when they differ by at most 5 points."""
CLEAR_MARGIN = 0.10
""""Beats clearly": wins by at least 10 points more."""
WITHIN_5_TARGET = 0.80
"""The paper: 80% of correct inferences within the first five steps (checked with the slack)."""
PAPER_GAIN_1_5 = 0.069
"""Figure 7 text: "from 1 to 5 translates into a performance gain of 6.9% on the Coin game"."""
PAPER_GAIN_10_20 = 0.0045
"""Figure 7 text: "from 10 to 20 only translates into less than 0.45% performance gain"."""
GAIN_SLACK = 0.03
"""The 6.9% gain is checked as [6.9 − 3, 6.9 + 3]%."""
LEVEL_FRACTION = 0.9
"""A curve "reaches its level" at the first episode from which it stays above 90% of its rise
from its first logged point to its final value."""
COINCIDE = 0.2
"""Two moments of training "coincide" when they are at most 20% of the training episodes
apart (the paper: both at about 2M episodes)."""
BASELINES = ("nom", "ipp", "spp")
ABLATION = "paper-frame-timing"
"""The ablation of somlab/reproduce.py's ``ABLATIONS``: SOM and NOM on Coin with
``game_options.frame=absolute`` and ``game_options.coin_reward_timing=end``."""
PAPER_SETTING = "the paper's absolute frame and Coin reward paid at the end"
DEFAULT_SETTING = "somlab's defaults (egocentric frame, incremental Coin reward)"

# ----------------------------------------------------------------------------- quantities


@dataclass
class Derived:
    """A quantity computed from measured ones. ``value`` (from the inputs' means, or from the
    pooled evaluation episodes) is what checks use; ``per_seed`` holds the same quantity
    computed seed by seed where the inputs pair by seed (one run per seed), for the std."""

    value: float
    seeds: list[int]
    """The seeds of the inputs (all of them)."""
    episodes: list[int]
    """The inputs' last logged episode counts (traces: the training budget of the runs)."""
    per_seed: dict[int, float] = field(default_factory=dict)
    detail: dict[str, Any] = field(default_factory=dict)
    """Extra numbers for report.json (counts of evaluation episodes, run ids, ...)."""
    note: str = ""
    """Shown beside the value in REPORT.md."""

    @property
    def mean(self) -> float:
        return self.value

    @property
    def std(self) -> float:
        good = [v for v in self.per_seed.values() if math.isfinite(v)]
        return float(np.std(good, ddof=1)) if len(good) > 1 else math.nan

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean": self.value,
            "std": self.std,
            "n_seeds": len(self.seeds),
            "seeds": list(self.seeds),
            "per_seed": {str(s): v for s, v in self.per_seed.items()},
            "episodes": [min(self.episodes), max(self.episodes)] if self.episodes else [],
            **self.detail,
        }


def derive(fn: Callable[..., float], *inputs: Final) -> Derived:
    """``fn`` of the inputs' means; per seed where every input has one run per seed."""
    value = fn(*(x.mean for x in inputs))
    by_seed = [dict(zip(x.seeds, x.values.tolist(), strict=True)) for x in inputs]
    per_seed: dict[int, float] = {}
    if all(len(d) == len(x.seeds) for d, x in zip(by_seed, inputs, strict=True)):
        common = set.intersection(*(set(d) for d in by_seed))
        per_seed = {s: fn(*(d[s] for d in by_seed)) for s in sorted(common)}
    seeds = sorted(set().union(*(x.seeds for x in inputs)))
    episodes = [e for x in inputs for e in x.episodes]
    return Derived(value, seeds, episodes, per_seed)


def rel_diff(a: float, b: float) -> float:
    """|a − b| relative to the larger magnitude (0 when both are 0)."""
    scale = max(abs(a), abs(b))
    return abs(a - b) / scale if scale else 0.0


def rel_margin(a: float, b: float) -> float:
    """(a − b) relative to the larger magnitude (0 when both are 0): the signed
    :func:`rel_diff`, comparable across games whatever their units."""
    scale = max(abs(a), abs(b))
    return (a - b) / scale if scale else 0.0


def gain(lo: float, hi: float) -> float:
    """The relative gain from ``lo`` to ``hi``: (hi − lo) / |lo| (nan when lo is 0)."""
    return (hi - lo) / abs(lo) if lo else math.nan


def in_range(x: float, lo: float, hi: float) -> bool:
    return lo - RANGE_SLACK <= x <= hi + RANGE_SLACK


def _finite(*xs: float) -> bool:
    return all(isinstance(x, int | float) and math.isfinite(x) for x in xs)


FINAL_TEXT = (
    f"final = the mean of each run's last {FINAL_FRACTION:.0%} of logged points (at least "
    "one), then the mean over seeds"
)


# ----------------------------------------------------------------------------- claims


@dataclass
class Claim:
    id: str
    claim: str
    """The paper's statement (SPEC §6)."""
    measurement: str
    """What is measured and how the check is made."""
    quote: str = ""
    """The paper's sentence, verbatim (paper.tex), with where it stands."""
    values: dict[str, Any] = field(default_factory=dict)
    """Quantities by name: :class:`Final` or :class:`Derived`."""
    paper: dict[str, str] = field(default_factory=dict)
    """The paper's value of each quantity (its words where it gives no number)."""
    units: dict[str, str] = field(default_factory=dict)
    """How a quantity is shown: "" (a number), "%" (a fraction as a percentage), "+%" (a
    relative change), "ep" (episodes)."""
    checks: dict[str, bool] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    """Lines under the claim (what the ablation says about it)."""
    ablation: Claim | None = None
    """The same claim measured on the ablation's runs (only where some check could be)."""
    table: list[dict[str, Any]] = field(default_factory=list)
    """The ablation's SOM-vs-NOM rows at equal episodes (one claim carries them)."""

    def add(self, name: str, value: Final | Derived, paper: str, unit: str = "") -> None:
        self.values[name] = value
        self.paper[name] = paper
        self.units[name] = unit

    @property
    def verdict(self) -> str:
        return verdict(self.checks, self.missing)

    def to_dict(self) -> dict[str, Any]:
        out = {
            "id": self.id,
            "claim": self.claim,
            "quote": self.quote,
            "measurement": self.measurement,
            "values": _jsonable(self.values),
            "paper": dict(self.paper),
            "checks": {name: bool(ok) for name, ok in self.checks.items()},
            "missing": list(self.missing),
            "notes": list(self.notes),
            "verdict": self.verdict,
        }
        if self.ablation is not None:
            a = self.ablation
            out["ablation"] = {
                "name": ABLATION,
                "values": _jsonable(a.values),
                "checks": {name: bool(ok) for name, ok in a.checks.items()},
                "missing": list(a.missing),
            }
        if self.table:
            out["ablation_table"] = _jsonable(self.table)
        return out


def _main_steps() -> str:
    return ", ".join(f"{GAME_TITLE[g]} {n}" for g, n in MAIN_NUM_STEPS.items())


def verdict(checks: dict[str, bool], missing: list[str]) -> str:
    if not all(checks.values()):
        return "does not hold"
    if missing or not checks:
        return f"no data (missing: {'; '.join(missing) or 'everything'})"
    return "holds"


def _jsonable(value: Any) -> Any:
    if isinstance(value, Final | Derived):
        return _jsonable(value.to_dict())
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if hasattr(value, "item"):  # numpy scalars
        return _jsonable(value.item())
    return value


# ----------------------------------------------------------------------------- measuring

PRETRAIN_KEYS = ("pretrain/recipe/win", "pretrain/recipe/win_opponent")
PRED_KEY = "pred/action_acc"
ACC_KEY = "som/inference_acc"
T_INF_KEY = "som/t_inf_mean"  # per logged point: the mean t_inf of the inferred episodes


class PerGame(dict):
    """``{game: value}`` read on first use (a claim group reads only the games it needs)."""

    def __init__(self, load: Callable[[str], Any]) -> None:
        super().__init__()
        self._load = load

    def __missing__(self, game: str) -> Any:
        self[game] = self._load(game)
        return self[game]


HISTORY_KEYS = {
    "coin": ["train/reward", "coin/self", "coin/other", "coin/neither", PRED_KEY],
    "recipe": ["recipe/win", "recipe/win_opponent", *PRETRAIN_KEYS],
    "door": ["door/success"],
}
RUN_COLUMNS = ["run_id", "model", "opponent", "seed", "num_steps", "episodes", "frozen"]


class Measurements:
    """Everything the claims need, read once from the run source (each game on first use):
    the main runs, or (``ablation``) the Coin runs tagged ``somlab.ablation`` = ``ablation``
    (no eval traces, no sweep; the ablation trains Coin only)."""

    def __init__(self, ablation: str | None = None) -> None:
        self.ablation = ablation
        self.runs: dict[str, pd.DataFrame] = PerGame(self._runs)
        self.cache: dict[str, dict[tuple[str, str], RunCurve]] = PerGame(
            lambda game: histories(
                self.runs[game], [*HISTORY_KEYS[game], ACC_KEY, T_INF_KEY, RATE_KEY]
            )
        )
        if ablation is None:
            self.traces = PerGame(eval_traces)
            self.sweeps = PerGame(inference_steps.sweep)
        else:  # the protocol neither evaluates nor sweeps the ablation's runs
            self.traces = PerGame(lambda g: (pd.DataFrame(), [f"{g}: ablation: no eval traces"]))
            self.sweeps = PerGame(lambda g: ({}, [f"{g}: ablation: no sweep"]))

    def _runs(self, game: str) -> pd.DataFrame:
        if self.ablation is not None and game != "coin":
            return pd.DataFrame(columns=RUN_COLUMNS)
        return train_runs(game, ablation=self.ablation)

    def final(
        self, game: str, model: str, key: str, of: Callable[[np.ndarray], float] = final_value
    ) -> tuple[Final | None, list[str]]:
        """Final ``key`` of ``model`` playing itself (or the value ``of`` its points), or
        the reason it is missing."""
        rows = runs_of(self.runs[game], model)
        if rows.empty:
            return None, [missing_model(game, model)]
        found = finals(curves_of(rows, key, self.cache[game]), of)
        if found is None:
            return None, [missing_metric(game, f"model {model}", key)]
        return found, []

    def pair(self, a: str, b: str) -> tuple[Final | None, Final | None, list[str]]:
        """Recipe: final win fractions of player a and player b in pairing a–b."""
        wins_a, wins_b = pair_curves(self.runs["recipe"], a, b, self.cache["recipe"])
        if not wins_a:
            return None, None, [missing_pair(a, b)]
        return finals(wins_a), finals(wins_b), []


def _finals_of(
    m: Measurements,
    game: str,
    models: tuple[str, ...],
    key: str,
    of: Callable[[np.ndarray], float] = final_value,
) -> tuple[dict[str, Final], list[str]]:
    out, missing = {}, []
    for model in models:
        found, lacking = m.final(game, model, key, of)
        missing += lacking
        if found is not None:
            out[model] = found
    return out, missing


SOM_BEATS_BASELINES = {
    "coin": (
        "coin-som-beats-baselines",
        "Coin: SOM earns clearly more reward than NOM, IPP and SPP.",
        "§4.2 (Coin Game): “Our model clearly outperforms all the baselines on this task.”",
        ("reward", ""),
        ABOUT_EQUAL,
    ),
    "door": (
        "door-som-beats-baselines",
        "Door: SOM beats NOM, IPP and SPP.",
        "§4.4 (Door Game): “While our model is still able to outperform the three "
        "baselines”; Figure 4: “On average, SOM performs better than all the baselines.”",
        ("success", "%"),
        0.0,
    ),
}
"""The games where the paper says SOM beats the baselines: the claim's id, the paper's
statement and sentence, the name and unit of the score in the report, and the margin SOM
needs (relative to the larger score): on Coin the paper says "clearly" (the report's
"clearly more", :data:`ABOUT_EQUAL`); on Door it says only that SOM outperforms them."""


def _som_beats_baselines(m: Measurements, game: str) -> Claim:
    """The claim that SOM beats NOM, IPP and SPP on ``game`` (:data:`SOM_BEATS_BASELINES`):
    each model's final score (:data:`analysis.runs.SCORE_KEY`), and a check per baseline
    that SOM's mean is above it, by the game's margin where the paper says "clearly"."""
    claim_id, statement, quote, (name, unit), margin = SOM_BEATS_BASELINES[game]
    key = SCORE_KEY[game]
    scores, lacking = _finals_of(m, game, ("som", *BASELINES), key)
    how = (
        f"check (SOM − baseline) / the larger >= {margin:.0%} (“clearly”) for each baseline"
        if margin
        else "check SOM's mean > each baseline's mean"
    )
    c = Claim(
        claim_id,
        statement,
        f"Final {key} ({FINAL_TEXT}) of each model; {how}.",
        quote=quote,
        missing=lacking,
    )
    for k, v in scores.items():
        c.add(f"{name}/{k}", v, "highest of the four" if k == "som" else "< SOM", unit)
    if "som" in scores:
        for b in BASELINES:
            if b not in scores:
                continue
            if margin:
                over = derive(rel_margin, scores["som"], scores[b])
                c.add(f"margin over {b}", over, f"≥ {margin:.0%} (“clearly”)", "%")
                c.checks[f"SOM clearly > {LABEL[b]}"] = over.value >= margin
            else:
                c.checks[f"SOM > {LABEL[b]}"] = scores["som"].mean > scores[b].mean
    return c


# ----------------------------------------------------------------------------- Coin


def coin_claims(m: Measurements) -> list[Claim]:
    claims = [_som_beats_baselines(m, "coin")]

    reward, lacking = _finals_of(m, "coin", MODELS, "train/reward")
    c = Claim(
        "coin-tog-upper-bound",
        "Coin: TOG (told the other's true goal) is the upper bound.",
        f"Final train/reward ({FINAL_TEXT}); check TOG's mean >= the mean of each of SOM, "
        "NOM, IPP, SPP.",
        quote="§4.2: “We also show the empirical upper bound on the reward using the model "
        "which takes as input the true color assigned to the other agent.”",
        missing=lacking,
    )
    for k, v in reward.items():
        c.add(f"reward/{k}", v, "upper bound" if k == "tog" else "<= TOG")
    if "tog" in reward:
        for k in ("som", *BASELINES):
            if k in reward:
                c.checks[f"TOG >= {LABEL[k]}"] = reward["tog"].mean >= reward[k].mean
    claims.append(c)

    counts: dict[str, dict[str, Final]] = {}
    count_missing: dict[str, list[str]] = {}
    for model in MODELS:
        counts[model], count_missing[model] = {}, []
        for kind in ("self", "other", "neither"):
            found, miss = m.final("coin", model, f"coin/{kind}")
            count_missing[model] += [x for x in miss if x not in count_missing[model]]
            if found is not None:
                counts[model][kind] = found
    coins = "coins per agent and episode"

    c = Claim(
        "coin-tog-strategy",
        "Coin: TOG collects as many Other as Self coins, and few Neither.",
        f"Final coin/self, coin/other, coin/neither of TOG ({coins}; {FINAL_TEXT}); check "
        f"|Other − Self| < {ABOUT_EQUAL:.0%} of the larger, and Neither <= {FEW:.0%} of Self.",
        quote="Figure 2 caption: “The TOG model learns to collect just as many Self as Other "
        "coins”; the optimal strategy has “no Neither coins”.",
    )
    paper = {"self": "= Other", "other": "= Self", "neither": "none (optimal)"}
    t = _add_counts(c, "tog", counts["tog"], count_missing["tog"], paper)
    if t is not None:
        _about_as_many(c, "tog", t, ("other", "self"), "0 (“just as many”)", "Other ≈ Self")
        c.checks["few Neither"] = t["neither"].mean <= FEW * t["self"].mean
    claims.append(c)

    c = Claim(
        "coin-som-other-neither",
        "Coin: SOM collects clearly more Other than Neither coins, though not as many Other as "
        "Self.",
        f"Final coin/self, coin/other, coin/neither of SOM ({coins}; {FINAL_TEXT}); margins "
        f"relative to the larger; check Other − Neither >= {ABOUT_EQUAL:.0%} of Other, and "
        f"Self − Other >= {ABOUT_EQUAL:.0%} of Self (“not as many”: the negation of TOG's "
        "“as many”).",
        quote="§4.2: “SOM also learns to collect significantly more Other than Neither coins "
        "(although not as many as Self coins)”.",
    )
    paper = {"self": "> Other", "other": "> Neither, < Self", "neither": "< Other"}
    s = _add_counts(c, "som", counts["som"], count_missing["som"], paper)
    if s is not None:
        more = "Other clearly > Neither"
        _clearly_more(c, "som", s, ("other", "neither"), "“significantly more”", more)
        _clearly_more(c, "som", s, ("self", "other"), "> 0 (“not as many”)", "Other clearly < Self")
    claims.append(c)

    c = Claim(
        "coin-baselines-other-neither",
        "Coin: NOM, IPP and SPP collect clearly more Self than Other coins, and about as many "
        "Other as Neither.",
        f"Final coin/self, coin/other, coin/neither of each baseline ({coins}; {FINAL_TEXT}); "
        f"check, for each, Self − Other >= {ABOUT_EQUAL:.0%} of Self and |Other − Neither| < "
        f"{ABOUT_EQUAL:.0%} of the larger.",
        quote="§4.2: “the agents trained with the three baseline models collect significantly "
        "more Self coins, and as many Other as Neither coins on average.”",
    )
    paper = {"self": "> Other", "other": "= Neither", "neither": "= Other"}
    for b in BASELINES:
        x = _add_counts(c, b, counts[b], count_missing[b], paper)
        if x is not None:
            more, same = f"{LABEL[b]}: Self clearly > Other", f"{LABEL[b]}: Other ≈ Neither"
            _clearly_more(c, b, x, ("self", "other"), "“significantly more”", more)
            _about_as_many(c, b, x, ("other", "neither"), "0 (“as many”)", same)
    claims.append(c)

    acc, lacking = _finals_of(m, "coin", ("ipp", "spp"), PRED_KEY)
    c = Claim(
        "coin-prediction-accuracy",
        "Coin: IPP and SPP predict the other's actions with an accuracy of about 50%.",
        f"Final {PRED_KEY} (the fraction of the other's actions that the model's action "
        f"predictor gets right; {FINAL_TEXT}) of IPP and SPP on Coin; check each in "
        f"[{0.50 - RANGE_SLACK:.0%}, {0.50 + RANGE_SLACK:.0%}].",
        quote="§4.2: “Even if IPP and SPP are able to predict the actions of the other player "
        "with an accuracy of about 50%, they do not learn to distinguish between the coins”.",
        missing=lacking,
    )
    for model, v in acc.items():
        c.add(f"{model}/action prediction accuracy", v, "about 50%", "%")
        c.checks[f"{LABEL[model]} ≈ 50%"] = in_range(v.mean, 0.50, 0.50)
    claims.append(c)
    claims.append(_coin_timing_claim(m))
    return claims


def _add_counts(
    c: Claim, model: str, counts: dict[str, Final], missing: list[str], paper: dict[str, str]
) -> dict[str, Final] | None:
    """Adds ``model``'s final Self, Other and Neither coins to ``c`` (``paper``: the paper's
    word on each) and what of them is ``missing``; returns them when all three were
    measured, else None (nothing to check)."""
    c.missing += missing
    for kind, v in counts.items():
        c.add(f"{model}/{kind}", v, paper[kind])
    return counts if len(counts) == 3 else None


def _about_as_many(
    c: Claim, model: str, counts: dict[str, Final], kinds: tuple[str, str], paper: str, check: str
) -> None:
    """Adds ``model``'s |x − y| relative to the larger for the coins ``kinds`` = (x, y) and
    checks that x and y are "about as many" (:data:`ABOUT_EQUAL`)."""
    x, y = kinds
    diff = derive(rel_diff, counts[x], counts[y])
    c.add(f"{model}/|{x.title()} − {y.title()}| / larger", diff, paper, "%")
    c.checks[check] = diff.value < ABOUT_EQUAL


def _clearly_more(
    c: Claim, model: str, counts: dict[str, Final], kinds: tuple[str, str], paper: str, check: str
) -> None:
    """Adds ``model``'s (x − y) relative to the larger for the coins ``kinds`` = (x, y) and
    checks that x is "clearly more" than y (:data:`ABOUT_EQUAL`)."""
    x, y = kinds
    margin = derive(rel_margin, counts[x], counts[y])
    c.add(f"{model}/({x.title()} − {y.title()}) / larger", margin, paper, "%")
    c.checks[check] = margin.value >= ABOUT_EQUAL


def first_settled(steps: np.ndarray, ok: np.ndarray) -> float | None:
    """The first episode of ``steps`` from which ``ok`` holds at every later point (None
    when it fails at the last)."""
    ok = np.asarray(ok, dtype=bool)
    if ok.size == 0 or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return float(steps[bad[-1] + 1 if bad.size else 0])


def level_episode(steps: np.ndarray, values: np.ndarray, final: float) -> float | None:
    """Where a curve reaches its level (:data:`LEVEL_FRACTION` of its rise to ``final``)."""
    if values.size == 0:
        return None
    threshold = values[0] + LEVEL_FRACTION * (final - values[0])
    return first_settled(steps, values >= threshold)


def _separation_curve(other: RunCurve, neither: RunCurve) -> RunCurve:
    """Per logged point (1 − ABOUT_EQUAL) · Other − Neither: > 0 where Other is clearly
    more than Neither (the check of ``coin-som-other-neither``)."""
    common, io, ineither = np.intersect1d(other.steps, neither.steps, return_indices=True)
    values = (1 - ABOUT_EQUAL) * other.values[io] - neither.values[ineither]
    return RunCurve(other.run_id, other.seed, common, values)


def _episode_found(
    found: float | None, seeds: list[int], episodes: list[int], per_seed: dict[int, float | None]
) -> Derived:
    """An episode found on the mean curve over seeds (nan when it was not found), ± from the
    same episode found on each seed's own curve (where it was)."""
    return Derived(
        math.nan if found is None else found,
        seeds,
        episodes,
        {s: v for s, v in per_seed.items() if v is not None},
    )


def _coin_timing_claim(m: Measurements) -> Claim:
    c = Claim(
        "coin-accuracy-with-separation",
        "Coin: SOM's inference accuracy reaches its level (about 75%) at about the time SOM "
        "starts to collect clearly more Other than Neither coins (both ≈ 2M episodes).",
        f"SOM's curves on Coin, mean over seeds (Figures 2 and 5). Level episode: the first "
        f"logged episode from which the mean {ACC_KEY} stays above {LEVEL_FRACTION:.0%} of "
        "its rise from the first point to its final value. Separation episode: the first "
        f"from which the mean coin/other stays more than coin/neither by >= {ABOUT_EQUAL:.0%} "
        "of Other. Check that SOM separates, and that the two episodes are at most "
        f"{COINCIDE:.0%} of the training episodes apart. ± from the same episodes found on "
        "each seed's own curves.",
        quote="§4.5: “the SOM agent starts distinguishing Other from Neither coins after "
        "approximately 2M training epochs, which coincides with the time when the mean "
        "accuracy of the inferred goal converges to ∼75%.”",
    )
    rows = runs_of(m.runs["coin"], "som")
    if rows.empty:
        c.missing.append(missing_model("coin", "som"))
        return c
    cache = m.cache["coin"]
    acc = curves_of(rows, ACC_KEY, cache)
    others = {x.run_id: x for x in curves_of(rows, "coin/other", cache)}
    neithers = {x.run_id: x for x in curves_of(rows, "coin/neither", cache)}
    sep = [_separation_curve(o, neithers[r]) for r, o in others.items() if r in neithers]
    for curves, key in ((acc, ACC_KEY), (sep, "coin/other and coin/neither")):
        if not curves:
            c.missing.append(missing_metric("coin", "model som", key))
    if not acc or not sep:
        return c
    acc_final = finals(acc)
    c.add("som/inference accuracy (final)", acc_final, "∼75%", "%")
    acc_band, sep_band = band(acc), band(sep)
    t_level = level_episode(acc_band.grid, acc_band.mean, acc_final.mean)
    t_sep = first_settled(sep_band.grid, sep_band.mean > 0)
    length = float(max(acc_band.grid[-1], sep_band.grid[-1]))
    seeds = sorted({x.seed for x in acc} | {x.seed for x in sep})
    episodes = [x.last_step for x in acc]
    per_level = {x.seed: level_episode(x.steps, x.values, x.final) for x in acc}
    per_sep = {x.seed: first_settled(x.steps, x.values > 0) for x in sep}
    level = _episode_found(t_level, seeds, episodes, per_level)
    c.add("som/episode accuracy levels", level, "≈ 2M", "ep")
    separates = _episode_found(t_sep, seeds, episodes, per_sep)
    if t_sep is None:
        separates.note = "never (not at the last logged point)"
    c.add("som/episode Other separates from Neither", separates, "≈ 2M", "ep")
    c.checks["SOM separates Other from Neither"] = t_sep is not None
    if t_level is not None and t_sep is not None:
        per = {
            s: abs(per_level[s] - per_sep[s]) / length
            for s in per_level
            if per_level.get(s) is not None and per_sep.get(s) is not None
        }
        apart = Derived(
            abs(t_level - t_sep) / length,
            seeds,
            episodes,
            per,
            detail={"training_episodes": length},
        )
        c.add("som/|level − separation| / training episodes", apart, "≈ 0 (“coincides”)", "%")
        c.checks["the two coincide"] = apart.value <= COINCIDE
    return c


# ----------------------------------------------------------------------------- Recipe


WIN_TEXT = (
    "final win fraction (recipe/win for the player in slot 0, recipe/win_opponent for "
    f"slot 1; runs of both slot orders pooled; {FINAL_TEXT})"
)


def recipe_claims(m: Measurements) -> list[Claim]:
    claims = [_pretrain_claim(m)]
    c = Claim(
        "recipe-som-wins",
        "Recipe: SOM wins about 75–80% of games against NOM, IPP and SPP.",
        f"SOM's {WIN_TEXT} in the pairings SOM–NOM, SOM–IPP, SOM–SPP; check each in "
        f"[{0.75 - RANGE_SLACK:.0%}, {0.80 + RANGE_SLACK:.0%}].",
        quote="§4.3 (Recipe Game): “SOM significantly outperfroms [sic] NOM, IPP, and SPP, winning "
        "∼75-80% of the time”.",
    )
    d = Claim(
        "recipe-baselines-win-little",
        "Recipe: NOM, IPP and SPP win only about 15–20% of games against SOM.",
        f"The baseline's {WIN_TEXT} in the pairings SOM–NOM, SOM–IPP, SOM–SPP; check each in "
        f"[{0.15 - RANGE_SLACK:.0%}, {0.20 + RANGE_SLACK:.0%}].",
        quote="§4.3: “while the baselines can only win ∼15-20% of the games.”",
    )
    for b in BASELINES:
        som, other, miss = m.pair("som", b)
        c.missing += miss
        d.missing += miss
        if som is not None:
            c.add(f"som-vs-{b}/som", som, "∼75–80%", "%")
            d.add(f"som-vs-{b}/{b}", other, "∼15–20%", "%")
            c.checks[f"SOM vs {LABEL[b]} in range"] = in_range(som.mean, 0.75, 0.80)
            d.checks[f"{LABEL[b]} vs SOM in range"] = in_range(other.mean, 0.15, 0.20)
    claims += [c, d]

    ties = _difference_claim(
        m,
        ("nom", "spp"),
        ("recipe-spp-ties-nom", "Recipe: SPP ties NOM.", "§4.3: “SPP ties against NOM”."),
        (f"|SPP − NOM| <= {TIE:.0%}", "|SPP − NOM| <= tie", lambda diff: abs(diff) <= TIE),
        ("= SPP", "= NOM", "0 (a tie)"),
    )
    beats = _difference_claim(
        m,
        ("som", "tog"),
        (
            "recipe-tog-beats-som",
            "Recipe: TOG beats SOM clearly.",
            "§4.3: “TOG outperforms SOM by a large margin.”",
        ),
        (
            f"TOG − SOM >= {CLEAR_MARGIN:.0%}",
            "TOG − SOM >= clear margin",
            lambda diff: diff >= CLEAR_MARGIN,
        ),
        ("< TOG", "> SOM", "“a large margin”"),
    )
    claims += [ties, beats]

    c = Claim(
        "recipe-same-type",
        "Recipe: same-type pairs win about 40–50% of games.",
        "For each model playing itself, the win fraction of one player (per logged point the "
        f"mean of both slots' win fractions; {FINAL_TEXT}); check each in "
        f"[{0.40 - RANGE_SLACK:.0%}, {0.50 + RANGE_SLACK:.0%}].",
        quote="§4.3: “We also played the same types of agents against each other and they all "
        "win ∼40-50% of the games.”",
    )
    for model in MODELS:
        win, _, miss = m.pair(model, model)
        c.missing += miss
        if win is not None:
            c.add(f"{model}-vs-{model}", win, "∼40–50%", "%")
            c.checks[f"{LABEL[model]}–{LABEL[model]} in range"] = in_range(win.mean, 0.40, 0.50)
    claims.append(c)
    return claims


def _difference_claim(
    m: Measurements,
    pair: tuple[str, str],
    claim: tuple[str, str, str],
    check: tuple[str, str, Callable[[float], bool]],
    paper: tuple[str, str, str],
) -> Claim:
    """Recipe: a claim on pairing a–b (``pair``) checked on b's final win fraction minus a's.
    ``claim``: its id, the paper's statement and quote; ``check``: the bound as the
    measurement states it, the check's name and the test of the difference; ``paper``: the
    paper's words on a's and b's win fraction and on the difference."""
    a, b = pair
    claim_id, statement, quote = claim
    bound, check_name, holds = check
    first, second, miss = m.pair(a, b)
    c = Claim(
        claim_id,
        statement,
        f"Each player's {WIN_TEXT} in {LABEL[a]}–{LABEL[b]}; check {bound} (absolute).",
        quote=quote,
        missing=miss,
    )
    if first is not None:
        c.add(f"{a}-vs-{b}/{a}", first, paper[0], "%")
        c.add(f"{a}-vs-{b}/{b}", second, paper[1], "%")
        diff = derive(lambda x, y: y - x, first, second)
        c.add("difference", diff, paper[2], "%")
        c.checks[check_name] = holds(diff.value)
    return c


def _pretrain_claim(m: Measurements) -> Claim:
    c = Claim(
        "recipe-pretrain-crafting",
        "Recipe: every model crafts its recipe about 90% of the time in pre-training (the "
        "game without overlapping recipes).",
        "For each model playing itself, the final crafting fraction of pre-training "
        f"({' and '.join(PRETRAIN_KEYS)}, per logged point the mean of both slots; "
        f"{FINAL_TEXT}). SOM pre-trains as NOM (it starts from a pre-trained NOM network). "
        f"Check each ≥ {0.90 - RANGE_SLACK:.0%}: the paper's point is that every model "
        "learns the simpler task, so crafting more often than ∼90% does not contradict it.",
        quote="§4.3: “All of the models learn to craft their assigned recipes ∼90% of the time "
        "on this simpler task.”",
    )
    runs, cache = m.runs["recipe"], m.cache["recipe"]
    a, b = PRETRAIN_KEYS
    for model in MODELS:
        rows = runs_of(runs, model)
        if rows.empty:
            c.missing.append(missing_pair(model, model))
            continue
        both = [
            mean_of_curves(cache[(r, a)], cache[(r, b)])
            for r in rows["run_id"]
            if (r, a) in cache and (r, b) in cache
        ]
        found = finals(both)
        if found is None:
            c.missing.append(missing_metric("recipe", f"pair {model}-vs-{model}", a))
            continue
        c.add(f"{model}-vs-{model}/pre-training crafting", found, "∼90%", "%")
        c.checks[f"{LABEL[model]} ≥ {0.90 - RANGE_SLACK:.0%}"] = found.mean >= 0.90 - RANGE_SLACK
    return c


# ----------------------------------------------------------------------------- Door


def door_claims(m: Measurements) -> list[Claim]:
    return [_som_beats_baselines(m, "door"), _door_margin_claim(m)]


def _door_margin_claim(m: Measurements) -> Claim:
    d = Claim(
        "door-smaller-margin",
        "Door: SOM's margin over IPP and SPP is smaller than its margins in Coin and Recipe, "
        "and over SPP it is only slight.",
        "Margin of SOM over a baseline = (SOM − baseline) / the larger of the two (comparable "
        "across games), on final scores "
        f"({FINAL_TEXT}): Coin train/reward of each model playing itself, Recipe the win "
        "fractions of SOM and of the baseline in their pairing, Door door/success. Check, for "
        "IPP and SPP, Door's margin < Coin's and < Recipe's; and on Door 0 < margin over SPP < "
        f"{ABOUT_EQUAL:.0%} (“slightly”).",
        quote="§4.4: “the gap between the performance of our model and that of IPP or SPP "
        "(…) is smaller than in the previous tasks.” §4.5: “This explains in part why the "
        "SOM agent only slightly outperforms the SPP baseline.”",
    )
    success, lacking = _finals_of(m, "door", ("som", "ipp", "spp"), "door/success")
    reward, coin_missing = _finals_of(m, "coin", ("som", "ipp", "spp"), "train/reward")
    d.missing += lacking + coin_missing
    scores: dict[str, dict[str, tuple[Final, Final]]] = {"coin": {}, "recipe": {}, "door": {}}
    for b in ("ipp", "spp"):
        if "som" in reward and b in reward:
            scores["coin"][b] = (reward["som"], reward[b])
        som, other, miss = m.pair("som", b)
        d.missing += miss
        if som is not None:
            scores["recipe"][b] = (som, other)
        if "som" in success and b in success:
            scores["door"][b] = (success["som"], success[b])
    margins: dict[str, dict[str, Derived]] = {g: {} for g in GAMES}
    paper = {"coin": "larger than Door's", "recipe": "larger than Door's", "door": "smaller"}
    for game in GAMES:
        for b, (som, other) in scores[game].items():
            margins[game][b] = derive(rel_margin, som, other)
            text = paper[game] + (" and slight" if game == "door" and b == "spp" else "")
            d.add(f"{game}/margin over {b}", margins[game][b], text, "%")
    for b in ("ipp", "spp"):
        door = margins["door"].get(b)
        if door is None:
            continue
        for game in ("coin", "recipe"):
            if b in margins[game]:
                d.checks[f"margin over {LABEL[b]}: Door < {GAME_TITLE[game]}"] = (
                    door.value < margins[game][b].value
                )
    if "spp" in margins["door"]:
        d.checks["Door: SOM beats SPP only slightly"] = (
            0 < margins["door"]["spp"].value < ABOUT_EQUAL
        )
    return d


# ----------------------------------------------------------------------------- inference


def _trace_fraction(
    rows: pd.DataFrame, runs: pd.DataFrame, of: Callable[[pd.DataFrame], tuple[int, int]]
) -> Derived:
    """A fraction ``hits / total`` over the pooled trace rows, and per seed; ``of(rows)``
    returns ``(hits, total)``."""
    hits, total = of(rows)
    per_seed = {}
    for seed, sub in rows.groupby("seed"):
        h, t = of(sub)
        if t:
            per_seed[int(seed)] = h / t
    sources = runs[runs["run_id"].isin(rows["source_run"].unique())]
    return Derived(
        hits / total if total else math.nan,
        sorted(int(s) for s in rows["seed"].unique()),
        [int(e) for e in sources["episodes"]],
        per_seed,
        detail={
            "hits": int(hits),
            "total": int(total),
            "eval_runs": sorted(rows["eval_run"].unique().tolist()),
        },
        note=f"{hits} of {total}",
    )


def _within_5(rows: pd.DataFrame) -> tuple[int, int]:
    t = rows.loc[rows["inferred"].astype(bool), "t_inf"].to_numpy(dtype=int)
    return int((t <= inference_cdf.WITHIN).sum()), int(t.size)


def _inferred(rows: pd.DataFrame) -> tuple[int, int]:
    return int(rows["inferred"].astype(bool).sum()), int(len(rows))


def inference_claims(m: Measurements) -> list[Claim]:
    acc: dict[str, Final] = {}
    curves: dict[str, list[RunCurve]] = {}
    missing: list[str] = []
    for game in GAMES:
        groups = som_runs(m.runs[game], game)
        if not groups:
            missing.append(missing_model(game, "som"))
        for label, rows in groups.items():
            found = curves_of(rows, ACC_KEY, m.cache[game])
            if not found:
                missing.append(missing_metric(game, label, ACC_KEY))
            else:
                acc[f"{game}/{label}"] = finals(found)
                curves[f"{game}/{label}"] = found
    a = Claim(
        "inference-accuracy-range",
        "SOM's inference accuracy converges to about 60–80% in all games.",
        f"Final {ACC_KEY} ({FINAL_TEXT}) of SOM's runs, per game (Recipe: per "
        f"pairing SOM plays in); check each in [{0.60 - RANGE_SLACK:.0%}, "
        f"{0.80 + RANGE_SLACK:.0%}].",
        quote="§4.5: “In all the games, the SOM agent learns to infer the other player's goal "
        "with a mean accuracy ranging from ∼60−80%.”",
        missing=list(missing),
    )
    for name, found in acc.items():
        a.add(name, found, "∼60–80%", "%")
        a.checks[f"{name} in range"] = in_range(found.mean, 0.60, 0.80)
    b = Claim(
        "inference-accuracy-coin",
        "On Coin SOM's inference accuracy converges to about 75%.",
        f"Final {ACC_KEY} of SOM on Coin ({FINAL_TEXT}); check in "
        f"[{0.75 - RANGE_SLACK:.0%}, {0.75 + RANGE_SLACK:.0%}].",
        quote="§4.5: “the mean accuracy of the inferred goal converges to ∼75%.”",
        missing=[x for x in missing if x.startswith("coin:")],
    )
    if "coin/SOM" in acc:
        b.add("coin/SOM", acc["coin/SOM"], "∼75%", "%")
        b.checks["Coin ≈ 75%"] = in_range(acc["coin/SOM"].mean, 0.75, 0.75)
    return [a, b, _spread_claim(curves, missing), *_trace_claims(m)]


def _spread_claim(curves: dict[str, list[RunCurve]], missing: list[str]) -> Claim:
    c = Claim(
        "inference-door-spread",
        "SOM's inference accuracy varies most over seeds on Door.",
        f"Spread of a game's {ACC_KEY} curves (Figure 5's band): the sample std over seeds at "
        "each episode of the common grid, averaged over the grid; per game, and on Recipe per "
        "pairing SOM plays in; only series of at least 2 seeds. Check Door's spread > every "
        "other series'.",
        quote="§4.5: “The Door Game (right) presents higher variance since the agents learn "
        "to use and infer the other's goal at different stages during training.”",
        missing=list(missing),
    )
    spread: dict[str, Derived] = {}
    for name, found in curves.items():
        if len(found) < 2:
            c.notes.append(f"{name} left out: 1 seed (a spread needs 2).")
            continue
        b = band(found)
        spread[name] = Derived(
            float(b.std.mean()),
            list(b.seeds),
            [x.last_step for x in found],
            detail={"grid_points": int(b.grid.size)},
            note="itself a std over seeds",
        )
        c.add(
            f"{name}/spread",
            spread[name],
            "largest" if name.startswith("door/") else "< Door's",
            "%",
        )
    for game in GAMES:
        if any(name.startswith(f"{game}/") for name in curves) and not any(
            name.startswith(f"{game}/") for name in spread
        ):
            c.missing.append(f"{game}: SOM's {ACC_KEY} has 1 seed per series (a spread needs 2)")
    door = spread.get("door/SOM")
    if door is not None:
        for name, s in spread.items():
            if not name.startswith("door/"):
                c.checks[f"Door > {name}"] = door.value > s.value
    return c


def _trace_claims(m: Measurements) -> list[Claim]:
    trace_missing: dict[str, list[str]] = {}
    within: dict[str, Derived] = {}
    inferred: dict[str, Derived] = {}
    for game in GAMES:
        rows, lacking = m.traces[game]
        trace_missing[game] = list(lacking)
        if rows.empty:
            continue
        inferred[game] = _trace_fraction(rows, m.runs[game], _inferred)
        if not inferred[game].detail["hits"]:
            trace_missing[game].append(f"{game}: the SOM eval traces hold no inferred episode")
            continue
        within[game] = _trace_fraction(rows, m.runs[game], _within_5)
    source = (
        "From the eval_trace.json tables of evaluation runs of SOM's finished training runs "
        "(the SOM slots' episodes, all evaluations of a run pooled; per seed for the ±)"
    )
    trace_text = (
        f"{source}: over the episodes whose goal was inferred (inferred = true), the fraction "
        f"with t_inf <= {inference_cdf.WITHIN} (t_inf = game step, 1-based, both agents' "
        "turns counted)"
    )
    f = Claim(
        "inference-inferred-fraction",
        "The other's goal is inferred in roughly 70–80% of the evaluation episodes.",
        f"{source}: the fraction of episodes whose goal was inferred (the estimate is right "
        "at the end and stays right from some step on); check each game in "
        f"[{0.70 - RANGE_SLACK:.0%}, {0.80 + RANGE_SLACK:.0%}].",
        quote="Figure 6 caption: “The distribution is computed over the subset of runs in "
        "which the goal is correctly inferred before the end of the game (∼70−80% of all "
        "runs).”",
        missing=[x for g in GAMES for x in trace_missing[g] if "no inferred episode" not in x],
    )
    for game, v in inferred.items():
        f.add(f"{game}/inferred", v, "∼70–80%", "%")
        f.checks[f"{game} in range"] = in_range(v.value, 0.70, 0.80)
    c = Claim(
        "inference-within-5",
        "In Coin and Recipe, 80% of correct inferences happen within the first five steps.",
        f"{trace_text}; check >= {WITHIN_5_TARGET - RANGE_SLACK:.0%} in Coin and in Recipe.",
        quote="§4.5: “In the Coin (blue) and Recipe (red) games, 80% of the times the agent "
        "correctly infers the goal of the other, it does so in the first five steps.”",
        missing=trace_missing["coin"] + trace_missing["recipe"],
    )
    for game in ("coin", "recipe"):
        if game in within:
            c.add(f"{game}/within_5", within[game], "80%", "%")
            c.checks[f"{game} within 5 steps"] = within[game].value >= WITHIN_5_TARGET - RANGE_SLACK
    d = Claim(
        "inference-door-slower",
        "Door needs more steps to infer the other's goal than Coin and Recipe.",
        f"{trace_text}; check Door's fraction < Coin's and < Recipe's.",
        quote="§4.5: “The distribution for the Door (green) game indicates that the agent "
        "needs more steps on average to correctly infer the goal.”",
        missing=[x for g in GAMES for x in trace_missing[g]],
    )
    for game, v in within.items():
        d.add(f"{game}/within_5", v, "80%" if game != "door" else "< Coin's and Recipe's", "%")
    if "door" in within:
        for game in ("coin", "recipe"):
            if game in within:
                d.checks[f"door slower than {game}"] = within["door"].value < within[game].value
    return [f, c, d]


# ----------------------------------------------------------------------------- inference steps


def _sweep_text() -> str:
    return (
        "Runs of the sweep (tag somlab.sweep=ninf): SOM's final score (Coin train/reward, "
        f"Recipe SOM's win fraction, Door door/success; {FINAL_TEXT}) and final {ACC_KEY} at "
        "each inference.num_steps"
    )


def _series(m: Measurements) -> list[tuple[str, str, dict[int, tuple[Any, Any]]]]:
    """``(game, prefix, {num_steps: (score, accuracy)})`` of every sweep series."""
    out = []
    for game in GAMES:
        data, _ = m.sweeps[game]
        for label, points in data.items():
            out.append((game, game if game != "recipe" else f"{game}/{label}", points))
    return out


def ninf_claims(m: Measurements) -> list[Claim]:
    c = Claim(
        "ninf-threshold",
        "More inference steps help up to a threshold: on Coin 1→5 steps gains 6.9% reward, "
        "10→20 less than 0.45%.",
        f"{_sweep_text()}; relative gain a→b = (score_b − score_a) / |score_a| of the means "
        f"(± from seeds at both points). Check on Coin: gain 1→5 in "
        f"[{PAPER_GAIN_1_5 - GAIN_SLACK:.1%}, {PAPER_GAIN_1_5 + GAIN_SLACK:.1%}] and gain "
        f"10→20 < {PAPER_GAIN_10_20:.2%}. Recipe and Door gains are reported, not checked.",
        quote="§4.5: “increasing the number of inference steps from 10 to 20 only translates "
        "into less than 0.45% performance gain, while increasing it from 1 to 5 translates "
        "into a performance gain of 6.9% on the Coin game”.",
        missing=list(m.sweeps["coin"][1]),
    )
    paper_gain = {(1, 5): "+6.9%", (10, 20): "< 0.45%"}
    for game, prefix, points in _series(m):
        for n, (score, _) in points.items():
            if score is not None and game == "coin":  # the others: in ninf-score-rises
                c.add(f"{prefix}/score/{n}", score, "see the gains")
        gains = {}
        for lo, hi in ((1, 5), (10, 20)):
            a, b = points.get(lo, (None,))[0], points.get(hi, (None,))[0]
            if a is not None and b is not None:
                gains[(lo, hi)] = derive(gain, a, b)
                paper = paper_gain[(lo, hi)] if game == "coin" else "— (given for Coin)"
                c.add(f"{prefix}/gain/{lo}-{hi}", gains[(lo, hi)], paper, "+%")
        if game == "coin":
            early, late = gains.get((1, 5)), gains.get((10, 20))
            if early is not None:
                c.checks["Coin: gain 1→5 ≈ 6.9%"] = (
                    _finite(early.value) and abs(early.value - PAPER_GAIN_1_5) <= GAIN_SLACK
                )
            if late is not None:
                c.checks["Coin: gain 10→20 < 0.45%"] = (
                    _finite(late.value) and late.value < PAPER_GAIN_10_20
                )
    return [c, *(_rises_claim(m, index) for index in (0, 1))]


def _rises_claim(m: Measurements, index: int) -> Claim:
    """Score (index 0) or inference accuracy (index 1) vs the number of inference steps."""
    what = ("score", "accuracy")[index]
    c = Claim(
        f"ninf-{what}-rises",
        (
            "SOM's score generally increases with the number of inference steps (all games).",
            "SOM's inference accuracy rises with the number of inference steps (all games).",
        )[index],
        f"{_sweep_text()}; per game (Recipe per pairing), check that the mean at the most "
        "steps > the mean at the fewest, and that at least half of the steps between "
        "consecutive numbers of steps go up (“generally”).",
        quote=(
            "§4.5: “As expected, the agent's reward (blue) generally increases with the number "
            "of inference steps”.",
            "§4.5: “the agent's reward (blue) generally increases with the number of inference "
            "steps, as does the fraction of episodes in which the goal is correctly inferred.”",
        )[index],
    )
    for game in GAMES:
        c.missing += m.sweeps[game][1]
    for game, prefix, points in _series(m):
        series = {n: p[index] for n, p in sorted(points.items()) if p[index] is not None}
        unit = "%" if index == 1 or game != "coin" else ""
        for n, v in series.items():
            c.add(f"{prefix}/{what}/{n}", v, "rises with the steps", unit)
        if len(series) < 2:
            continue
        means = [v.mean for v in series.values()]
        ups = sum(b > a for a, b in zip(means, means[1:], strict=False))
        c.checks[f"{prefix}: most steps > fewest"] = means[-1] > means[0]
        c.checks[f"{prefix}: mostly rising"] = 2 * ups >= len(means) - 1
    return c


# ----------------------------------------------------------------------------- training time


def time_claims(m: Measurements) -> list[Claim]:
    c = Claim(
        "som-slower",
        "SOM takes longer to train than the baselines (its inference costs compute).",
        "Each run's training episodes per second: the median over its log intervals of the "
        "episodes over the wall-clock seconds between two points (from perf/wall_s; an "
        "interval across a continuation from a checkpoint left out), so that a pause of the "
        "queue does not count; then the mean over seeds, of each model playing itself, per "
        "game; check SOM's rate < each baseline's. Runs that trained side by side share the "
        "CPUs, so rates are comparable only roughly.",
        quote="§5: “One limitation of SOM is that it requires a longer training time than the "
        "other baselines, since we back-propagate through the network at each step.”",
    )
    for game in GAMES:
        rates, lacking = _finals_of(m, game, ("som", *BASELINES), RATE_KEY, median_value)
        c.missing += lacking
        for model, v in rates.items():
            c.add(
                f"{game}/{model}/episodes per s",
                v,
                "slowest" if model == "som" else "faster than SOM",
            )
        if "som" in rates:
            for b in BASELINES:
                if b in rates:
                    c.checks[f"{GAME_TITLE[game]}: SOM slower than {LABEL[b]}"] = (
                        rates["som"].mean < rates[b].mean
                    )
    failed = [name for name, ok in c.checks.items() if not ok]
    if failed and all(name.endswith(f"than {LABEL['spp']}") for name in failed):
        c.notes.append(
            f"Only the checks against {LABEL['spp']} fail: SOM is slower than every other "
            f"baseline wherever measured. somlab's {LABEL['spp']} steps a second recurrent "
            "network on each of the agent's own turns and feeds its hidden state to the "
            "policy as a goal input (docs/DECISIONS.md, Models); on this CPU that costs more "
            "than SOM's inference. The verdict against it is one of somlab's implementation; "
            "the paper gives no training times."
        )
    return [c]


CLAIMS: tuple[Callable[[Measurements], list[Claim]], ...] = (
    coin_claims,
    recipe_claims,
    door_claims,
    inference_claims,
    ninf_claims,
    time_claims,
)


# ----------------------------------------------------------------------------- the ablation


def final_upto(curve: RunCurve, episodes: float) -> float:
    """The final value (:func:`final_value`) of a curve cut at ``episodes``."""
    return final_value(curve.values[curve.steps <= episodes])


def som_vs_nom(m: Measurements, setting: str) -> tuple[list[dict[str, Any]], list[str]]:
    """Coin: SOM's and NOM's reward on each seed both trained, at the episodes both
    reached (each run's final value up to that count)."""
    runs, cache = m.runs["coin"], m.cache["coin"]
    som = {x.seed: x for x in curves_of(runs_of(runs, "som"), "train/reward", cache)}
    nom = {x.seed: x for x in curves_of(runs_of(runs, "nom"), "train/reward", cache)}
    rows = []
    for seed in sorted(set(som) & set(nom)):
        episodes = min(som[seed].last_step, nom[seed].last_step)
        s, n = final_upto(som[seed], episodes), final_upto(nom[seed], episodes)
        rows.append(
            {
                "setting": setting,
                "seed": seed,
                "episodes": episodes,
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


def _wins(rows: list[dict[str, Any]], setting: str) -> str:
    mine = [r for r in rows if r["setting"] == setting]
    if not mine:
        return "no seed with both"
    wins = sum(r["som_minus_nom"] > 0 for r in mine)
    diffs = [r["som_minus_nom"] for r in mine]
    std = f" ± {np.std(diffs, ddof=1):.3f}" if len(diffs) > 1 else ""
    return f"SOM > NOM on {wins} of {len(mine)} seeds (SOM − NOM {np.mean(diffs):+.3f}{std})"


def attach_ablation(claims: list[Claim], m: Measurements, ablation: Measurements) -> None:
    """Measures every claim again on the ablation's runs and writes, under each claim with a
    check that could be made there, how that check fares with the paper's setting. The
    SOM-vs-NOM rows at equal episodes go to ``coin-som-beats-baselines``."""
    again = {c.id: c for group in CLAIMS for c in group(ablation)}
    for c in claims:
        a = again.get(c.id)
        if a is None or not a.checks:
            continue
        c.ablation = a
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
    rows, _ = som_vs_nom(m, "defaults")
    paper_rows, _ = som_vs_nom(ablation, "paper")
    target.table = rows + paper_rows
    if paper_rows:
        target.notes.append(
            "At equal episodes on each seed (section Ablation): with the defaults "
            f"{_wins(target.table, 'defaults')}; with {PAPER_SETTING} "
            f"{_wins(target.table, 'paper')}."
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


def measure_claims() -> list[Claim]:
    """Every SPEC §6 claim, measured from the current run source (with the ablation's notes)."""
    with snapshot():  # one read of each query (draw_all's snapshot, if any, is reused)
        m = Measurements()
        claims = [claim for group in CLAIMS for claim in group(m)]
        attach_ablation(claims, m, Measurements(ablation=ABLATION))
    return claims


# ----------------------------------------------------------------------------- writing


def _fmt(x: float, unit: str = "") -> str:
    """A number as REPORT.md shows it (see :attr:`Claim.units`)."""
    if not isinstance(x, int | float) or not math.isfinite(x):
        return "n/a"
    if unit == "%":
        return f"{100 * x:.1f}%"
    if unit == "+%":
        return f"{100 * x:+.2f}%"
    if unit == "ep":
        return f"{x:,.0f}"
    return f"{x:,.1f}" if abs(x) >= 100 else f"{x:.3f}"


def _measured(value: Final | Derived, unit: str) -> str:
    std = value.std if len(value.seeds) > 1 else math.nan
    spread = _fmt(std, "%" if unit == "+%" else unit) if math.isfinite(std) else "—"
    if unit in ("%", "+%") and math.isfinite(std):
        spread = spread.rstrip("%") + " pts"
    text = f"{_fmt(value.mean, unit)} ± {spread}"
    note = getattr(value, "note", "")
    return f"{text} ({note})" if note else text


def _seeds(value: Final | Derived) -> str:
    seeds = list(value.seeds)
    return f"{len(seeds)} ({', '.join(str(s) for s in seeds)})" if seeds else "0"


def _episodes(value: Final | Derived) -> str:
    if not value.episodes:
        return "—"
    lo, hi = min(value.episodes), max(value.episodes)
    return f"{lo:,}" if lo == hi else f"{lo:,}–{hi:,}"


def _value_rows(c: Claim) -> list[str]:
    rows = [
        "| quantity | paper | measured (mean ± std over seeds) | seeds | episodes |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, value in c.values.items():
        unit = c.units.get(name, "")
        cells = (name, c.paper.get(name, "—"), _measured(value, unit))
        name, paper, measured = (cell.replace("|", "\\|") for cell in cells)
        rows.append(f"| {name} | {paper} | {measured} | {_seeds(value)} | {_episodes(value)} |")
    return rows


def _summary_row(c: Claim) -> str:
    """One claim in the summary: its verdict, and each quantity's paper and measured values
    (``<br>`` between them); the range of seed counts and of episodes over the quantities."""
    values = "<br>".join(
        f"{name}: *{c.paper.get(name, '—')}* → {_measured(value, c.units.get(name, ''))}"
        for name, value in c.values.items()
    )
    counts = sorted({len(v.seeds) for v in c.values.values()})
    seeds = "—" if not counts else "–".join(str(n) for n in dict.fromkeys((counts[0], counts[-1])))
    episodes = [e for v in c.values.values() for e in v.episodes]
    span = "—"
    if episodes:
        lo, hi = min(episodes), max(episodes)
        span = f"{lo:,}" if lo == hi else f"{lo:,}–{hi:,}"
    cells = [c.claim, c.verdict, values or "—", seeds, span]
    return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"


def _ablation_section(claims: list[Claim]) -> list[str]:
    table = next((c.table for c in claims if c.table), [])
    lines = [
        "## Ablation: Coin with the paper's frame and reward timing",
        "",
        f"SOM and NOM trained on Coin with {PAPER_SETTING} (tag `somlab.ablation` = "
        f"`{ABLATION}`), beside the main runs, which use {DEFAULT_SETTING}. Each row: one seed, "
        "both models' train/reward at the episodes both reached (each run's final value, "
        f"the mean of its last {FINAL_FRACTION:.0%} of logged points, up to that count).",
        "",
    ]
    if not any(r["setting"] == "paper" for r in table):
        lines += [
            f"No finished Coin runs of SOM and NOM tagged `somlab.ablation` = "
            f"`{ABLATION}` on a common seed.",
            "",
        ]
    if table:
        lines += [
            "| setting | seed | episodes | SOM reward | NOM reward | SOM − NOM |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        names = {"defaults": DEFAULT_SETTING, "paper": PAPER_SETTING}
        for r in table:
            lines.append(
                f"| {names[r['setting']]} | {r['seed']} | {r['episodes']:,} | "
                f"{_fmt(r['som'])} | {_fmt(r['nom'])} | {r['som_minus_nom']:+.3f} |"
            )
        lines += [
            "",
            f"- defaults: {_wins(table, 'defaults')}",
            f"- paper's setting: {_wins(table, 'paper')}",
            "",
        ]
    return lines


def _exact_section(rows: list[dict[str, Any]]) -> list[str]:
    lines = [
        "## SOM-exact against SOM on Coin (not the paper's)",
        "",
        'SOM-exact (`inference.method = "exact"`, docs/DECISIONS.md) keeps the posterior '
        "over the other's goal under the agent's own network, where SOM takes gradient steps "
        "on its estimate; the policy and the learning are SOM's. It shows how far SOM's "
        "inference is from the best its own network allows. Each row: one seed, both runs "
        "at the episodes both reached (final values up to that count) in training: reward, "
        "inference accuracy, t_inf (the mean over the inferred episodes) and episodes/s, the "
        "training rate (the median over its log intervals up to that count); then the "
        "fraction inferred and t_inf of each run's evaluation traces, "
        "played at its final checkpoint (t_inf over the episode-slots inferred; '—' where "
        "the two runs' budgets differ or a run has no evaluation yet).",
        "",
    ]
    if not rows:
        return [*lines, "No seed with finished Coin runs of both SOM and SOM-exact.", ""]
    lines += [
        "| seed | episodes | reward SOM | reward exact | accuracy SOM | accuracy exact "
        "| t_inf SOM | t_inf exact | episodes/s SOM | episodes/s exact "
        "| eval inferred SOM | eval inferred exact | eval t_inf SOM | eval t_inf exact |",
        "| --- " * 14 + "|",
    ]

    def cell(x: float | None, unit: str = "") -> str:
        return "—" if x is None else _fmt(x, unit)

    for r in rows:
        cells = [str(r["seed"]), f"{r['episodes']:,}"]
        for label, unit in (
            ("reward", ""),
            ("accuracy", "%"),
            ("t_inf_train", ""),
            ("episodes_per_s", ""),
            ("inferred", "%"),
            ("t_inf", ""),
        ):
            cells += [cell(r[f"{label}_sgd"], unit), cell(r[f"{label}_exact"], unit)]
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def _title(name: str) -> str:
    try:
        return importlib.import_module(f"analysis.{name}").TITLE
    except (ImportError, AttributeError):
        return name


def _claim_lines(c: Claim) -> list[str]:
    lines = [f"### `{c.id}`: {c.verdict}", "", f"**Paper.** {c.claim}", ""]
    if c.quote:
        lines += [f"> {c.quote}", ""]
    lines += [f"**Measured.** {c.measurement}", ""]
    if c.values:
        lines += [*_value_rows(c), ""]
    if c.checks:
        lines += [f"- {'✓' if ok else '✗'} {name}" for name, ok in c.checks.items()]
        lines.append("")
    if c.missing:
        lines += ["Missing: " + "; ".join(c.missing), ""]
    if c.ablation is not None:
        a = c.ablation
        lines += [f"**With {PAPER_SETTING}** (ablation `{ABLATION}`):", ""]
        if a.values:
            lines += [*_value_rows(a), ""]
        lines += [f"- {'✓' if ok else '✗'} {name}" for name, ok in a.checks.items()]
        lines.append("")
    if c.notes:
        lines += ["**Notes.**", "", *(f"- {note}" for note in c.notes), ""]
    return lines


def write_report(
    out_dir: Path | str, results: dict[str, DrawResult], claims: list[Claim] | None = None
) -> Path:
    """Writes ``REPORT.md`` and ``report.json`` into ``out_dir``; returns the REPORT.md path.

    ``results`` maps figure names to what their ``draw`` returned; ``claims`` defaults to
    :func:`measure_claims` (read from the current run source)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with snapshot():  # one read of the store for the claims and the table
        claims = measure_claims() if claims is None else claims
        exact_rows = exact_vs_sgd(Measurements())
    lines = [
        "# somlab: the paper's claims beside the measurements",
        "",
        "Generated by `analysis.draw_all` from the logged runs: an MLflow store, or an export "
        "of one (`somlab export`, `somlab figures --runs`) (SPEC §6 claims, §5 figures).",
        "",
        f"Drawn on {datetime.now(UTC):%Y-%m-%d}.",
        "",
        "## Summary",
        "",
        "Each quantity as *paper* → measured (mean ± std over seeds; how, in the next "
        "section); the claims' sections below give each quantity's seeds and episodes, and "
        "its checks.",
        "",
        "| claim | verdict | paper → measured | seeds | episodes |",
        "| --- | --- | --- | --- | --- |",
    ]
    lines += [_summary_row(c) for c in claims]
    lines += [
        "",
        "## How it is measured",
        "",
        "- Runs: FINISHED training runs of each game's experiment, Optuna trials (tag "
        "`somlab.study`) and ablation runs (tag `somlab.ablation`) excluded. Figure 7 and the "
        "inference-steps claims use the runs tagged `somlab.sweep` = `ninf`; everything else "
        "uses the other runs plus the sweep's "
        f"points at the game's default number of steps ({_main_steps()}; the main SOM runs). "
        "Of several runs with the same "
        "model(s), seed and inference steps, the latest started is used. Evaluation traces: "
        "every FINISHED eval run of those SOM training runs, pooled.",
        f"- {FINAL_TEXT[0].upper() + FINAL_TEXT[1:]}; ± is the sample standard deviation "
        "(ddof = 1) over seeds ('—' for one seed). Episodes are the runs' last logged episode "
        "counts (for evaluation traces: the training budget of the evaluated runs).",
        "- Derived quantities (differences, margins, gains, episode counts, fractions of "
        "evaluation episodes): the value is computed from the inputs' means (or the pooled "
        "evaluation episodes) and is what the checks use; ± is the std of the same quantity "
        "computed seed by seed, where the inputs pair by seed. Percent-point spreads are 'pts'.",
        "- Curves: each seed interpolated onto a common episode grid over the range all seeds "
        "cover; mean ± std band over seeds. Yardsticks: the mean over a scripted player's runs "
        "of each run's mean over all its logged points.",
        f"- Tolerances: 'about as many' = within {ABOUT_EQUAL:.0%} of the larger, 'clearly "
        f"more' / 'not as many' = by at least that, 'slightly' = by less; 'few' = at most "
        f"{FEW:.0%} of Self; stated values and ranges widened by {RANGE_SLACK * 100:.0f} "
        f"points; 'tie' = within {TIE * 100:.0f} points; 'clearly' (win fractions) = by "
        f"{CLEAR_MARGIN * 100:.0f} points; the 6.9% gain within {GAIN_SLACK * 100:.0f} points; "
        f"'reaches its level' = stays above {LEVEL_FRACTION:.0%} of its rise; 'coincides' = "
        f"within {COINCIDE:.0%} of the training episodes.",
        "- Verdicts: 'does not hold' if any check that could be made fails; 'no data' if the "
        "checks made pass but runs are missing; 'holds' otherwise. Coin claims are measured "
        f"again with {PAPER_SETTING} (section Ablation); notes under a claim say how its "
        "checks fare there.",
        "",
        *_ablation_section(claims),
        *_exact_section(exact_rows),
        "## Claims",
        "",
    ]
    for c in claims:
        lines += _claim_lines(c)
    lines += ["## Figures", ""]
    for name, result in results.items():
        lines += [f"### {_title(name)}", ""]
        pngs = [p for p in result_paths(result) if p.suffix == ".png"]
        for png in pngs:
            lines += [f"![{name}]({png.name})", ""]
        if not pngs:
            lines += ["Not drawn.", ""]
        if result_missing(result):
            lines += ["Lacks: " + "; ".join(result_missing(result)), ""]
    path = out / "REPORT.md"
    path.write_text("\n".join(lines))
    data = {
        "definitions": {
            "final_fraction": FINAL_FRACTION,
            "final": FINAL_TEXT,
            "std": "sample standard deviation over seeds (ddof=1; null for one seed)",
            "derived": "value from the inputs' means; std of the per-seed values",
            "about_equal": ABOUT_EQUAL,
            "few": FEW,
            "range_slack": RANGE_SLACK,
            "tie": TIE,
            "clear_margin": CLEAR_MARGIN,
            "within_5_target": WITHIN_5_TARGET,
            "paper_gain_1_5": PAPER_GAIN_1_5,
            "paper_gain_10_20": PAPER_GAIN_10_20,
            "gain_slack": GAIN_SLACK,
            "level_fraction": LEVEL_FRACTION,
            "coincide": COINCIDE,
            "ablation": ABLATION,
            "ninf_steps": list(NINF_STEPS),
            "score_keys": SCORE_KEY,
        },
        "claims": [c.to_dict() for c in claims],
        "exact_vs_sgd": exact_rows,
        "figures": {
            name: {
                "paths": [p.name for p in result_paths(r)],
                "missing": result_missing(r),
            }
            for name, r in results.items()
        },
    }
    (out / "report.json").write_text(json.dumps(data, indent=2, allow_nan=False))
    return path
