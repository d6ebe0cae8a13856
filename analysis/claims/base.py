"""What every claim is made of: the tolerances that turn the paper's words into checks, the
quantities (:mod:`analysis.claims.quantities`), the :class:`Claim` (its verdict follows the rules of
:mod:`analysis.claims.verdicts`), and the :class:`Measurements` the claim groups read
(analysis/claims/ has one module per group)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from analysis import inference_steps
from analysis.claims.quantities import (  # noqa: F401 (the claim groups import them from here)
    Bounds,
    Derived,
    absolute_change,
    derive,
    finite,
    gain,
    minus,
    rel_diff,
    rel_margin,
    same,
)
from analysis.claims.verdicts import Movement, verdict
from analysis.plotting import GAME_TITLE
from analysis.runs import (
    GAMES,
    LABEL,
    MAIN_NUM_STEPS,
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
    train_runs,
)
from analysis.stats import (
    FINAL_FRACTION,
    Final,
    RunCurve,
    final_value,
    finals,
)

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
"""The ablation of ``somlab.reproduce.ABLATIONS``: SOM and NOM on Coin with
``game_options.frame=absolute`` and ``game_options.coin_reward_timing=end``."""
PAPER_BUDGET = {
    "coin": "~2–3M (SOM parts Other from Neither at ~2M)",
    "recipe": "not stated (100k untrained, then training)",
    "door": "~10–20M",
}
"""The episodes the paper's text implies for each game's figures (SPEC §5); it states none."""
PAPER_SETTING = "the paper's absolute frame and Coin reward paid at the end"
DEFAULT_SETTING = "somlab's defaults (egocentric frame, incremental Coin reward)"


def in_range(x: float, lo: float, hi: float) -> bool:
    return lo - RANGE_SLACK <= x <= hi + RANGE_SLACK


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
    unsettled: dict[str, str] = field(default_factory=dict)
    """Checks whose quantity's interval over seeds holds their threshold, so that the seeds
    read both ways (:meth:`compare`): the interval, for the verdict."""
    thin: set[str] = field(default_factory=set)
    """Checks whose quantity rests on fewer than two seeds (no interval): they cannot decide
    a claim that other seeds' checks leave open."""
    bounds: dict[str, Bounds] = field(default_factory=dict)
    """Each check's :class:`Bounds`, where it was made by :meth:`check` (:meth:`compare` and
    :meth:`within` too): a claim whose checks all have them can tell a curve moving away from
    every flip (:meth:`movement`)."""
    missing: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    """Lines under the claim (what the ablation says about it)."""
    ablation: Claim | None = None
    """The same claim measured on the ablation's runs (only where some check could be)."""
    table: list[dict[str, Any]] = field(default_factory=list)
    """The ablation's SOM-vs-NOM rows at equal episodes (one claim carries them)."""
    deciding: dict[str, Final] = field(default_factory=dict)
    """Learning curves that decide the claim without being among its values (SOM's inference
    accuracy in training, for a claim on its evaluation traces)."""
    judged: bool = True
    """False where the claim's values are no learning curves (training rates): no movement
    is judged."""
    why: str = ""
    """Where the claim does not hold: its most likely cause, and the experiment that shows it."""
    mechanism: str = ""
    """Where its checks fail: what the evaluation traces show of its mechanism, one line of
    numbers (:mod:`analysis.claims.traces`), or "no data: ..." and why."""
    mechanism_values: dict[str, Any] = field(default_factory=dict)
    """The numbers of :attr:`mechanism`, for report.json."""

    def add(self, name: str, value: Final | Derived, paper: str, unit: str = "") -> None:
        self.values[name] = value
        self.paper[name] = paper
        self.units[name] = unit

    def check(
        self,
        check: str,
        holds: bool,
        values: tuple[Final | Derived, ...],
        of: Callable[..., float] = same,
        lo: float = -math.inf,
        hi: float = math.inf,
    ) -> None:
        """Records ``check``'s outcome ``holds``, made on ``of`` the means of ``values`` lying
        between ``lo`` and ``hi`` (its :class:`Bounds`)."""
        self.checks[check] = bool(holds)
        self.bounds[check] = Bounds(tuple(values), of, lo, hi)

    def compare(self, check: str, value: Derived, threshold: float, above: bool = True) -> None:
        """Checks ``value >= threshold`` (``above``) or ``value < threshold`` on its mean; where
        its t interval over seeds (:attr:`Derived.interval`) holds the threshold, the seeds
        do not decide it either way and the check is also :attr:`unsettled`."""
        if above:
            self.check(check, value.value >= threshold, (value,), lo=threshold)
        else:
            self.check(check, value.value < threshold, (value,), hi=threshold)
        self._settle(check, value, (threshold,))

    def within(self, check: str, value: Final | Derived, lo: float, hi: float) -> None:
        """Checks that ``value``'s mean lies in the paper's range [lo, hi] widened by
        :data:`RANGE_SLACK` (:func:`in_range`); where its t interval over seeds holds an end of
        that widened range, the seeds do not decide it either way and the check is also
        :attr:`unsettled`, as in :meth:`compare`."""
        widened = (lo - RANGE_SLACK, hi + RANGE_SLACK)
        self.check(check, in_range(value.mean, lo, hi), (value,), lo=widened[0], hi=widened[1])
        self._settle(check, value, widened)

    def _settle(self, check: str, value: Final | Derived, thresholds: tuple[float, ...]) -> None:
        """Marks ``check`` :attr:`thin` where ``value`` has no interval over seeds, else
        :attr:`unsettled` where its interval holds the first of ``thresholds`` it holds."""
        lo, hi = value.interval
        if not (math.isfinite(lo) and math.isfinite(hi)):
            self.thin.add(check)
            return
        held = [t for t in thresholds if lo < t < hi]
        if held:  # the interval's seeds: a comparison's paired ones, maybe fewer than the claim's
            over = f"over {len(value.seeds)} seeds "
            self.unsettled[check] = f"[{lo:.3g}, {hi:.3g}] {over}holds {held[0]:.3g}"

    def curves_deciding(self) -> dict[str, Final]:
        """The measured quantities whose curves decide the claim: its values that are
        learning curves, and :attr:`deciding`."""
        if not self.judged:
            return {}
        out = {k: v for k, v in self.values.items() if isinstance(v, Final) and v.curves}
        return {**out, **self.deciding}

    def movement(self) -> dict[str, Movement]:
        """Each deciding quantity's change over the last 20% of its training, over seeds;
        one still moving is :attr:`~Movement.away` where the bounds can tell
        (:meth:`_bounds_tell`), some check uses the quantity, and continuing its change
        (the mean over seeds of its change over the last 20%) brings none of the checks
        using it toward a flip."""
        out = {}
        for name, value in self.curves_deciding().items():
            mv = out[name] = Movement.of(value)
            if mv.moving and self._bounds_tell():
                using = [k for k, b in self.bounds.items() if b.uses(value)]
                by = absolute_change(value)
                mv.away = bool(using) and not any(
                    self.bounds[k].toward_flip(self.checks[k], value, by) for k in using
                )
        return out

    def _bounds_tell(self) -> bool:
        """Whether the checks' bounds can tell where a moving curve takes them: every check
        has bounds, none on an :attr:`~Bounds.opaque` value."""
        return set(self.checks) <= set(self.bounds) and not any(
            b.opaque for b in self.bounds.values()
        )

    @property
    def budget(self) -> int:
        """The episodes at which the claim is read: the fewest that a run of a still-moving
        deciding quantity reached, else that any deciding run reached (0 when none)."""
        deciding = self.curves_deciding()
        movement = self.movement()
        moving = [deciding[k] for k, mv in movement.items() if mv.unsettles]
        steps = [e for v in moving or deciding.values() for e in v.episodes]
        steps = steps or [e for v in self.values.values() for e in v.episodes]
        return min(steps, default=0)

    def budget_text(self) -> str:
        """The episodes the claim is read at, per game where its deciding runs span games
        (those of the still-moving quantities where some move): "Coin 700,416; Recipe
        100,352"."""
        deciding = self.curves_deciding()
        movement = self.movement()
        moving = {k: v for k, v in deciding.items() if movement[k].unsettles} or deciding
        per_game: dict[str, int] = {}
        for name, value in moving.items():
            game = name.split("/")[0] if name.split("/")[0] in GAMES else ""
            low = min(value.episodes, default=0)
            per_game[game] = min(per_game.get(game, low), low)
        if len(per_game) <= 1:
            return f"{self.budget:,}"
        return "; ".join(f"{GAME_TITLE[g]} {n:,}" for g, n in per_game.items() if g)

    @property
    def seeds(self) -> int:
        """The most seeds any deciding quantity rests on (any value, where none decides)."""
        quantities = list(self.curves_deciding().values()) or list(self.values.values())
        return max((len(v.seeds) for v in quantities), default=0)

    @property
    def verdict(self) -> str:
        return verdict(
            self.checks,
            self.missing,
            self.movement(),
            self.budget_text(),
            self.seeds,
            self.unsettled,
            self.thin,
        )

    def to_dict(self) -> dict[str, Any]:
        out = {
            "id": self.id,
            "claim": self.claim,
            "quote": self.quote,
            "measurement": self.measurement,
            "values": _jsonable(self.values),
            "paper": dict(self.paper),
            "checks": {name: bool(ok) for name, ok in self.checks.items()},
            "unsettled": dict(self.unsettled),
            "thin": sorted(self.thin),
            "missing": list(self.missing),
            "notes": list(self.notes),
            "movement": _jsonable({k: mv.to_dict() for k, mv in self.movement().items()}),
            "budget": self.budget,
            "verdict": self.verdict,
            "why": self.why,
            "mechanism": self.mechanism,
            "mechanism_values": _jsonable(self.mechanism_values),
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


def main_steps() -> str:
    return ", ".join(f"{GAME_TITLE[g]} {n}" for g, n in MAIN_NUM_STEPS.items())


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


def finals_of(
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


def som_beats_baselines(m: Measurements, game: str) -> Claim:
    """The claim that SOM beats NOM, IPP and SPP on ``game`` (:data:`SOM_BEATS_BASELINES`):
    each model's final score (:data:`analysis.runs.SCORE_KEY`), and a check per baseline
    that SOM's mean is above it, by the game's margin where the paper says "clearly"."""
    claim_id, statement, quote, (name, unit), margin = SOM_BEATS_BASELINES[game]
    key = SCORE_KEY[game]
    scores, lacking = finals_of(m, game, ("som", *BASELINES), key)
    how = (
        f"check (SOM − baseline) / the larger >= {margin:.0%} (“clearly”) for each baseline"
        if margin
        else "check (SOM − baseline) / the larger > 0 for each baseline"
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
            # paired by seed at equal episodes, with an interval over the seeds both have
            over = derive(rel_margin, scores["som"], scores[b])
            if margin:
                c.add(f"margin over {b}", over, f"≥ {margin:.0%} (“clearly”)", "%")
                c.compare(f"SOM clearly > {LABEL[b]}", over, margin)
            else:
                c.add(f"margin over {b}", over, "> 0", "%")
                c.compare(f"SOM > {LABEL[b]}", over, 0.0)
    return c
