"""The report: each claim of SPEC §6 beside what the logged runs measure (``REPORT.md`` and
``report.json`` beside the figures).

Every claim is measured on *final* values (:func:`analysis.common.final_value`: the mean of a
run's last 10% of logged points of the metric; over seeds, the mean and the sample std),
except the inference-step claims, which use the evaluation traces. Each claim has named
checks; its verdict is

- "does not hold" when a check that could be made fails,
- "no data (missing: ...)" when every check made passes but some runs it needs are absent
  (or none could be made),
- "holds" when every check passes and nothing is missing.

The tolerances that turn the paper's words into checks are the constants below.
"""

from __future__ import annotations

import importlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from analysis import inference_cdf, inference_steps
from analysis.common import (
    FINAL_FRACTION,
    GAME_TITLE,
    GAMES,
    LABEL,
    MAIN_NUM_STEPS,
    MODELS,
    NINF_STEPS,
    SCORE_KEY,
    DrawResult,
    Final,
    curves_of,
    eval_traces,
    finals,
    histories,
    missing_metric,
    missing_model,
    missing_pair,
    pair_curves,
    result_missing,
    result_paths,
    runs_of,
    som_runs,
    train_runs,
)

ABOUT_EQUAL = 0.15
"""Two coin counts are "about as many" when they differ by less than 15% of the larger, and
one is "clearly more" when it exceeds the other by at least that much."""
FEW = 0.25
""""Few Neither coins": at most a quarter of the Self coins."""
RANGE_SLACK = 0.05
"""A stated range "about 75–80%" is checked as [75 − 5, 80 + 5]%."""
TIE = 0.05
"""Two win fractions "tie" when they differ by at most 5 points."""
CLEAR_MARGIN = 0.10
""""Beats clearly": wins by at least 10 points more."""
WITHIN_5_TARGET = 0.80
"""The paper: 80% of correct inferences within the first five steps (checked with the slack)."""
THRESHOLD_RATIO = 4.0
"""Inference steps help "up to a threshold": the 10→20 gain is at most 1/4 of the 1→5 gain
(the paper: 6.9% vs < 0.45%)."""
BASELINES = ("nom", "ipp", "spp")


# ----------------------------------------------------------------------------- claims


@dataclass
class Claim:
    id: str
    claim: str
    """The paper's statement (SPEC §6)."""
    measurement: str
    """What is measured and how the check is made."""
    values: dict[str, Any] = field(default_factory=dict)
    """Numbers: a series as :meth:`Final.to_dict` (mean, std, seeds, episodes, runs), or a
    plain number."""
    checks: dict[str, bool] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)

    @property
    def verdict(self) -> str:
        return verdict(self.checks, self.missing)

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "claim": self.claim,
            "measurement": self.measurement,
            "values": _jsonable(self.values),
            "checks": {name: bool(ok) for name, ok in self.checks.items()},
            "missing": list(self.missing),
            "verdict": self.verdict,
        }


def _main_steps() -> str:
    return ", ".join(f"{GAME_TITLE[g]} {n}" for g, n in MAIN_NUM_STEPS.items())


def verdict(checks: dict[str, bool], missing: list[str]) -> str:
    if not all(checks.values()):
        return "does not hold"
    if missing or not checks:
        return f"no data (missing: {'; '.join(missing) or 'everything'})"
    return "holds"


def _jsonable(value: Any) -> Any:
    if isinstance(value, Final):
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


def rel_diff(a: float, b: float) -> float:
    """|a − b| relative to the larger magnitude (0 when both are 0)."""
    scale = max(abs(a), abs(b))
    return abs(a - b) / scale if scale else 0.0


def in_range(x: float, lo: float, hi: float) -> bool:
    return lo - RANGE_SLACK <= x <= hi + RANGE_SLACK


FINAL_TEXT = (
    f"final = the mean of each run's last {FINAL_FRACTION:.0%} of logged points (at least "
    "one), then the mean over seeds"
)


class Measurements:
    """Everything the claims need, read once from MLflow."""

    def __init__(self) -> None:
        self.runs = {game: train_runs(game) for game in GAMES}
        keys = {
            "coin": ["train/reward", "coin/self", "coin/other", "coin/neither"],
            "recipe": ["recipe/win", "recipe/win_opponent"],
            "door": ["door/success"],
        }
        self.cache = {
            game: histories(self.runs[game], [*keys[game], "som/inference_acc"]) for game in GAMES
        }
        self.traces = {game: eval_traces(game) for game in GAMES}
        self.sweeps = {game: inference_steps.sweep(game) for game in GAMES}

    def final(self, game: str, model: str, key: str) -> tuple[Final | None, list[str]]:
        """Final ``key`` of ``model`` playing itself, or the reason it is missing."""
        rows = runs_of(self.runs[game], model)
        if rows.empty:
            return None, [missing_model(game, model)]
        found = finals(curves_of(rows, key, self.cache[game]))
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
    m: Measurements, game: str, models: tuple[str, ...], key: str
) -> tuple[dict[str, Final], list[str]]:
    out, missing = {}, []
    for model in models:
        found, lacking = m.final(game, model, key)
        missing += lacking
        if found is not None:
            out[model] = found
    return out, missing


def coin_claims(m: Measurements) -> list[Claim]:
    claims = []
    reward, lacking = _finals_of(m, "coin", ("som", *BASELINES), "train/reward")
    c = Claim(
        "coin-som-beats-baselines",
        "Coin: SOM earns more reward than NOM, IPP and SPP.",
        f"Final train/reward ({FINAL_TEXT}) of each model; check SOM's mean > each "
        "baseline's mean.",
        values={f"reward/{k}": v for k, v in reward.items()},
        missing=lacking,
    )
    if "som" in reward:
        for b in BASELINES:
            if b in reward:
                c.checks[f"SOM > {LABEL[b]}"] = reward["som"].mean > reward[b].mean
    claims.append(c)

    reward, lacking = _finals_of(m, "coin", MODELS, "train/reward")
    c = Claim(
        "coin-tog-upper-bound",
        "Coin: TOG (told the other's true goal) is the upper bound.",
        f"Final train/reward ({FINAL_TEXT}); check TOG's mean >= the mean of each of SOM, "
        "NOM, IPP, SPP.",
        values={f"reward/{k}": v for k, v in reward.items()},
        missing=lacking,
    )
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
    complete = {k for k, v in counts.items() if len(v) == 3}

    c = Claim(
        "coin-tog-strategy",
        "Coin: TOG collects as many Other as Self coins, and few Neither.",
        f"Final coin/self, coin/other, coin/neither of TOG (coins per agent and episode; "
        f"{FINAL_TEXT}); check |Other − Self| < {ABOUT_EQUAL:.0%} of the larger, and "
        f"Neither <= {FEW:.0%} of Self.",
        values={f"tog/{k}": v for k, v in counts["tog"].items()},
        missing=count_missing["tog"],
    )
    if "tog" in complete:
        t = {k: v.mean for k, v in counts["tog"].items()}
        c.values["tog/rel_diff_other_self"] = rel_diff(t["other"], t["self"])
        c.checks["Other ≈ Self"] = rel_diff(t["other"], t["self"]) < ABOUT_EQUAL
        c.checks["few Neither"] = t["neither"] <= FEW * t["self"]
    claims.append(c)

    c = Claim(
        "coin-som-other-neither",
        "Coin: SOM collects clearly more Other than Neither coins.",
        f"Final coin/other and coin/neither of SOM ({FINAL_TEXT}); check Other > Neither by "
        f"at least {ABOUT_EQUAL:.0%} of Other.",
        values={f"som/{k}": v for k, v in counts["som"].items()},
        missing=count_missing["som"],
    )
    if "som" in complete:
        s = {k: v.mean for k, v in counts["som"].items()}
        c.values["som/rel_diff_other_neither"] = rel_diff(s["other"], s["neither"])
        c.checks["Other clearly > Neither"] = (
            s["other"] > s["neither"] and rel_diff(s["other"], s["neither"]) >= ABOUT_EQUAL
        )
    claims.append(c)

    c = Claim(
        "coin-baselines-other-neither",
        "Coin: NOM, IPP and SPP collect about as many Other as Neither coins.",
        f"Final coin/other and coin/neither of each baseline ({FINAL_TEXT}); check "
        f"|Other − Neither| < {ABOUT_EQUAL:.0%} of the larger, for each.",
        missing=[x for b in BASELINES for x in count_missing[b]],
    )
    for b in BASELINES:
        for kind in ("other", "neither"):
            if kind in counts[b]:
                c.values[f"{b}/{kind}"] = counts[b][kind]
        if b in complete:
            o, n = counts[b]["other"].mean, counts[b]["neither"].mean
            c.values[f"{b}/rel_diff_other_neither"] = rel_diff(o, n)
            c.checks[f"{LABEL[b]}: Other ≈ Neither"] = rel_diff(o, n) < ABOUT_EQUAL
    claims.append(c)
    return claims


def recipe_claims(m: Measurements) -> list[Claim]:
    win_text = (
        "final win fraction (recipe/win for the player in slot 0, recipe/win_opponent for "
        f"slot 1; runs of both slot orders pooled; {FINAL_TEXT})"
    )
    claims = []
    c = Claim(
        "recipe-som-wins",
        "Recipe: SOM wins about 75–80% of games against NOM, IPP and SPP.",
        f"SOM's {win_text} in the pairings SOM–NOM, SOM–IPP, SOM–SPP; check each in "
        f"[{0.75 - RANGE_SLACK:.0%}, {0.80 + RANGE_SLACK:.0%}].",
    )
    for b in BASELINES:
        som, other, miss = m.pair("som", b)
        c.missing += miss
        if som is not None:
            c.values[f"som-vs-{b}/som"] = som
            c.values[f"som-vs-{b}/{b}"] = other
            c.checks[f"SOM vs {LABEL[b]} in range"] = in_range(som.mean, 0.75, 0.80)
    claims.append(c)

    nom, spp, miss = m.pair("nom", "spp")
    c = Claim(
        "recipe-spp-ties-nom",
        "Recipe: SPP ties NOM.",
        f"Each player's {win_text} in NOM–SPP; check |SPP − NOM| <= {TIE:.0%} (absolute).",
        missing=miss,
    )
    if nom is not None:
        c.values.update({"nom-vs-spp/nom": nom, "nom-vs-spp/spp": spp})
        c.values["difference"] = spp.mean - nom.mean
        c.checks["|SPP − NOM| <= tie"] = abs(spp.mean - nom.mean) <= TIE
    claims.append(c)

    som, tog, miss = m.pair("som", "tog")
    c = Claim(
        "recipe-tog-beats-som",
        "Recipe: TOG beats SOM clearly.",
        f"Each player's {win_text} in SOM–TOG; check TOG − SOM >= {CLEAR_MARGIN:.0%} (absolute).",
        missing=miss,
    )
    if som is not None:
        c.values.update({"som-vs-tog/som": som, "som-vs-tog/tog": tog})
        c.values["difference"] = tog.mean - som.mean
        c.checks["TOG − SOM >= clear margin"] = tog.mean - som.mean >= CLEAR_MARGIN
    claims.append(c)

    c = Claim(
        "recipe-same-type",
        "Recipe: same-type pairs win about 40–50% of games.",
        "For each model playing itself, the win fraction of one player (per logged point the "
        f"mean of both slots' win fractions; {FINAL_TEXT}); check each in "
        f"[{0.40 - RANGE_SLACK:.0%}, {0.50 + RANGE_SLACK:.0%}].",
    )
    for model in MODELS:
        win, _, miss = m.pair(model, model)
        c.missing += miss
        if win is not None:
            c.values[f"{model}-vs-{model}"] = win
            c.checks[f"{LABEL[model]}–{LABEL[model]} in range"] = in_range(win.mean, 0.40, 0.50)
    claims.append(c)
    return claims


def door_claims(m: Measurements) -> list[Claim]:
    success, lacking = _finals_of(m, "door", ("som", *BASELINES), "door/success")
    text = f"Final door/success ({FINAL_TEXT}) of each model"
    c = Claim(
        "door-som-beats-baselines",
        "Door: SOM beats NOM, IPP and SPP.",
        f"{text}; check SOM's mean > each baseline's mean.",
        values={f"success/{k}": v for k, v in success.items()},
        missing=list(lacking),
    )
    d = Claim(
        "door-smaller-margin",
        "Door: SOM's margin is smaller over IPP and SPP than over NOM.",
        f"{text}; margin = SOM − baseline; check margin(NOM) > margin(IPP) and > margin(SPP).",
        missing=list(lacking),
    )
    if "som" in success:
        for b in BASELINES:
            if b in success:
                c.checks[f"SOM > {LABEL[b]}"] = success["som"].mean > success[b].mean
                d.values[f"margin/{b}"] = success["som"].mean - success[b].mean
        if "nom" in success:
            for b in ("ipp", "spp"):
                if b in success:
                    d.checks[f"margin NOM > margin {LABEL[b]}"] = (
                        d.values["margin/nom"] > d.values[f"margin/{b}"]
                    )
    return [c, d]


def inference_claims(m: Measurements) -> list[Claim]:
    key = "som/inference_acc"
    acc: dict[str, Final] = {}
    missing: list[str] = []
    for game in GAMES:
        groups = som_runs(m.runs[game], game)
        if not groups:
            missing.append(missing_model(game, "som"))
        for label, rows in groups.items():
            found = finals(curves_of(rows, key, m.cache[game]))
            if found is None:
                missing.append(missing_metric(game, label, key))
            else:
                acc[f"{game}/{label}"] = found
    a = Claim(
        "inference-accuracy-range",
        "SOM's inference accuracy converges to about 60–80% in all games.",
        f"Final som/inference_acc ({FINAL_TEXT}) of SOM's runs, per game (Recipe: per "
        f"pairing SOM plays in); check each in [{0.60 - RANGE_SLACK:.0%}, "
        f"{0.80 + RANGE_SLACK:.0%}].",
        values=dict(acc),
        missing=list(missing),
    )
    for name, found in acc.items():
        a.checks[f"{name} in range"] = in_range(found.mean, 0.60, 0.80)
    b = Claim(
        "inference-accuracy-coin",
        "On Coin SOM's inference accuracy converges to about 75%.",
        f"Final som/inference_acc of SOM on Coin ({FINAL_TEXT}); check in "
        f"[{0.75 - RANGE_SLACK:.0%}, {0.75 + RANGE_SLACK:.0%}].",
        values={k: v for k, v in acc.items() if k.startswith("coin/")},
        missing=[x for x in missing if x.startswith("coin:")],
    )
    if "coin/SOM" in acc:
        b.checks["Coin ≈ 75%"] = in_range(acc["coin/SOM"].mean, 0.75, 0.75)

    summaries: dict[str, dict[str, Any]] = {}
    trace_missing: dict[str, list[str]] = {}
    for game in GAMES:
        rows, lacking = m.traces[game]
        trace_missing[game] = list(lacking)
        if not rows.empty:
            summaries[game] = inference_cdf.summary(rows)
            if not summaries[game]["inferred"]:
                trace_missing[game].append(f"{game}: the SOM eval traces hold no inferred episode")
                del summaries[game]
    trace_text = (
        "From the eval_trace.json tables of evaluation runs of SOM's finished training runs: "
        "over the SOM slots' episodes whose goal was inferred (inferred = true), the fraction "
        f"with t_inf <= {inference_cdf.WITHIN} (t_inf = game step, 1-based, both agents' "
        "turns counted)"
    )
    c = Claim(
        "inference-within-5",
        "In Coin and Recipe, 80% of correct inferences happen within the first five steps.",
        f"{trace_text}; check >= {WITHIN_5_TARGET - RANGE_SLACK:.0%} in Coin and in Recipe.",
        values={g: summaries[g] for g in ("coin", "recipe") if g in summaries},
        missing=trace_missing["coin"] + trace_missing["recipe"],
    )
    for game in ("coin", "recipe"):
        if game in summaries:
            c.checks[f"{game} within 5 steps"] = (
                summaries[game]["within_5"] >= WITHIN_5_TARGET - RANGE_SLACK
            )
    d = Claim(
        "inference-door-slower",
        "Door needs more steps to infer the other's goal than Coin and Recipe.",
        f"{trace_text}; check Door's fraction < Coin's and < Recipe's.",
        values=dict(summaries),
        missing=[x for g in GAMES for x in trace_missing[g]],
    )
    if "door" in summaries:
        for game in ("coin", "recipe"):
            if game in summaries:
                d.checks[f"door slower than {game}"] = (
                    summaries["door"]["within_5"] < summaries[game]["within_5"]
                )
    return [a, b, c, d]


def ninf_claims(m: Measurements) -> list[Claim]:
    c = Claim(
        "ninf-threshold",
        "More inference steps help up to a threshold: on Coin 1→5 steps gains 6.9% reward, "
        "10→20 less than 0.45%.",
        "Runs of the sweep (tag somlab.sweep=ninf): SOM's final score (Coin train/reward, "
        f"Recipe SOM's win fraction, Door door/success; {FINAL_TEXT}) at each "
        "inference.num_steps; relative gain a→b = (score_b − score_a) / |score_a|; check on "
        f"Coin: gain 1→5 > 0 and gain 10→20 <= gain 1→5 / {THRESHOLD_RATIO:g}. Recipe and "
        "Door gains are reported, not checked.",
    )
    for game in GAMES:
        data, lacking = m.sweeps[game]
        if game == "coin":
            c.missing += lacking
        for label, points in data.items():
            prefix = game if game != "recipe" else f"{game}/{label}"
            for n, (score, acc) in points.items():
                if score is not None:
                    c.values[f"{prefix}/score/{n}"] = score
                if acc is not None:
                    c.values[f"{prefix}/accuracy/{n}"] = acc
            means = {n: p[0].mean for n, p in points.items() if p[0] is not None}
            gains = {}
            for lo, hi in ((1, 5), (10, 20)):
                if lo in means and hi in means and means[lo] != 0:
                    gains[(lo, hi)] = (means[hi] - means[lo]) / abs(means[lo])
                    c.values[f"{prefix}/gain/{lo}-{hi}"] = gains[(lo, hi)]
            if game == "coin" and len(gains) == 2:
                early, late = gains[(1, 5)], gains[(10, 20)]
                c.checks["Coin: gain 1→5 > 0"] = early > 0
                c.checks["Coin: gain 10→20 <= gain 1→5 / ratio"] = late <= early / THRESHOLD_RATIO
    return [c]


CLAIMS: tuple[Callable[[Measurements], list[Claim]], ...] = (
    coin_claims,
    recipe_claims,
    door_claims,
    inference_claims,
    ninf_claims,
)


def measure_claims() -> list[Claim]:
    """Every SPEC §6 claim, measured from the runs in MLflow now."""
    m = Measurements()
    return [claim for group in CLAIMS for claim in group(m)]


# ----------------------------------------------------------------------------- writing


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return "n/a" if not math.isfinite(x) else f"{x:.3g}"
    return str(x)


def _value_rows(values: dict[str, Any]) -> list[str]:
    rows = ["| quantity | value | seeds | episodes (last logged) |", "| --- | --- | --- | --- |"]
    for name, value in values.items():
        if isinstance(value, Final):
            lo, hi = min(value.episodes), max(value.episodes)
            episodes = f"{lo:,}" if lo == hi else f"{lo:,}–{hi:,}"
            seeds = ", ".join(str(s) for s in value.seeds)
            n = value.values.size
            text = f"{value.mean:.3f} ± {value.std:.3f}" if n > 1 else f"{value.mean:.3f} (1 run)"
            rows.append(f"| {name} | {text} | {seeds} | {episodes} |")
        elif isinstance(value, dict):  # an eval-trace summary
            seeds = ", ".join(str(s) for s in value.get("seeds", []))
            text = (
                f"within 5 steps: {_fmt(value['within_5'])}; median t_inf "
                f"{_fmt(value['median_t_inf'])}; inferred {value['inferred']} of "
                f"{value['rows']} SOM episode-slots; eval runs: {len(value['eval_runs'])}"
            )
            rows.append(f"| {name} | {text} | {seeds} | — |")
        elif "gain" in name and isinstance(value, float):
            rows.append(f"| {name} | {value:+.2%} | | |")
        else:
            rows.append(f"| {name} | {_fmt(value)} | | |")
    return rows


def _title(name: str) -> str:
    try:
        return importlib.import_module(f"analysis.{name}").TITLE
    except (ImportError, AttributeError):
        return name


def write_report(
    out_dir: Path | str, results: dict[str, DrawResult], claims: list[Claim] | None = None
) -> Path:
    """Writes ``REPORT.md`` and ``report.json`` into ``out_dir``; returns the REPORT.md path.

    ``results`` maps figure names to what their ``draw`` returned; ``claims`` defaults to
    :func:`measure_claims` (read from MLflow now)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    claims = measure_claims() if claims is None else claims
    lines = [
        "# somlab: the paper's claims beside the measurements",
        "",
        "Generated by `analysis.draw_all` from the runs in MLflow (SPEC §6 claims, §5 figures).",
        "",
        "## How it is measured",
        "",
        "- Runs: FINISHED training runs of each game's experiment, Optuna trials (tag "
        "`somlab.study`) excluded. Figure 7 and the inference-steps claim use the runs tagged "
        "`somlab.sweep` = `ninf`; everything else uses the other runs plus the sweep's "
        f"points at the game's default number of steps ({_main_steps()}; the main SOM runs). "
        "Of several runs with the same "
        "model(s), seed and inference steps, the latest started is used. Evaluation traces: "
        "every FINISHED eval run of those SOM training runs, pooled.",
        f"- {FINAL_TEXT[0].upper() + FINAL_TEXT[1:]}; ± is the sample standard deviation "
        "(ddof = 1) over seeds. Episodes are the runs' last logged episode counts.",
        "- Curves: each seed interpolated onto a common episode grid over the range all seeds "
        "cover; mean ± std band over seeds. Yardsticks: the mean over a scripted player's runs "
        "of each run's mean over all its logged points.",
        f"- Tolerances: 'about as many' = within {ABOUT_EQUAL:.0%} of the larger; 'few' = at "
        f"most {FEW:.0%} of Self; stated ranges widened by {RANGE_SLACK * 100:.0f} points; "
        f"'tie' = within {TIE * 100:.0f} points; 'clearly' = by {CLEAR_MARGIN * 100:.0f} points; "
        f"threshold = later gain at most 1/{THRESHOLD_RATIO:g} of the early gain.",
        "- Verdicts: 'does not hold' if any check that could be made fails; 'no data' if the "
        "checks made pass but runs are missing; 'holds' otherwise.",
        "",
        "## Summary",
        "",
        "| claim | verdict |",
        "| --- | --- |",
    ]
    lines += [f"| {c.claim} | {c.verdict} |" for c in claims]
    lines += ["", "## Claims", ""]
    for c in claims:
        lines += [f"### `{c.id}`: {c.verdict}", "", f"**Paper.** {c.claim}", ""]
        lines += [f"**Measured.** {c.measurement}", ""]
        if c.values:
            lines += [*_value_rows(c.values), ""]
        if c.checks:
            lines += [f"- {'✓' if ok else '✗'} {name}" for name, ok in c.checks.items()]
            lines.append("")
        if c.missing:
            lines += ["Missing: " + "; ".join(c.missing), ""]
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
            "std": "sample standard deviation over seeds (ddof=1; 0 for one seed)",
            "about_equal": ABOUT_EQUAL,
            "few": FEW,
            "range_slack": RANGE_SLACK,
            "tie": TIE,
            "clear_margin": CLEAR_MARGIN,
            "within_5_target": WITHIN_5_TARGET,
            "threshold_ratio": THRESHOLD_RATIO,
            "ninf_steps": list(NINF_STEPS),
            "score_keys": SCORE_KEY,
        },
        "claims": [c.to_dict() for c in claims],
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
