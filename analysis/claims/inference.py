"""The inference claims (SPEC §6): SOM's accuracy in training, its spread over seeds, and when
the goal is inferred in the evaluation traces."""

from __future__ import annotations

import math
from collections.abc import Callable

import pandas as pd

from analysis import inference_cdf
from analysis.claims.base import (
    ACC_KEY,
    FINAL_TEXT,
    RANGE_SLACK,
    WITHIN_5_TARGET,
    Claim,
    Derived,
    Measurements,
    minus,
)
from analysis.runs import (
    GAMES,
    curves_of,
    missing_metric,
    missing_model,
    som_runs,
)
from analysis.stats import (
    Final,
    RunCurve,
    band,
    finals,
)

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
        a.within(f"{name} in range", found, 0.60, 0.80)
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
        b.within("Coin ≈ 75%", acc["coin/SOM"], 0.75, 0.75)
    deciding = {f"{k} inference accuracy in training": v for k, v in acc.items()}
    spread = _spread_claim(curves, missing)
    traces = _trace_claims(m)
    for c in (spread, *traces):  # their values are no curves: SOM's accuracy in training
        games = {name.split("/")[0] for name in c.values} or set(GAMES)
        c.deciding = {k: v for k, v in deciding.items() if k.split("/")[0] in games}
    return [a, b, spread, *traces]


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
                c.check(f"Door > {name}", door.value > s.value, (door, s), minus, lo=0.0)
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
        f.within(f"{game} in range", v, 0.70, 0.80)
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
            least = WITHIN_5_TARGET - RANGE_SLACK
            share = within[game]
            c.check(f"{game} within 5 steps", share.value >= least, (share,), lo=least)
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
                d.check(
                    f"door slower than {game}",
                    within["door"].value < within[game].value,
                    (within["door"], within[game]),
                    minus,
                    hi=0.0,
                )
    return [f, c, d]
