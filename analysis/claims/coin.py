"""The Coin claims (SPEC §6): SOM against the baselines, TOG as the upper bound, the coin
strategies, the prediction accuracy and when SOM's accuracy levels."""

from __future__ import annotations

import math

import numpy as np

from analysis.claims.base import (
    ABOUT_EQUAL,
    ACC_KEY,
    BASELINES,
    COINCIDE,
    FEW,
    FINAL_TEXT,
    LEVEL_FRACTION,
    PRED_KEY,
    RANGE_SLACK,
    Bounds,
    Claim,
    Derived,
    Measurements,
    derive,
    finals_of,
    minus,
    rel_diff,
    rel_margin,
    som_beats_baselines,
)
from analysis.runs import (
    LABEL,
    MODELS,
    curves_of,
    missing_metric,
    missing_model,
    runs_of,
)
from analysis.stats import (
    Final,
    RunCurve,
    band,
    finals,
)

# ----------------------------------------------------------------------------- Coin


def coin_claims(m: Measurements) -> list[Claim]:
    claims = [som_beats_baselines(m, "coin")]

    reward, lacking = finals_of(m, "coin", MODELS, "train/reward")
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
                c.check(
                    f"TOG >= {LABEL[k]}",
                    reward["tog"].mean >= reward[k].mean,
                    (reward["tog"], reward[k]),
                    minus,
                    lo=0.0,
                )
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
        c.check(
            "few Neither",
            t["neither"].mean <= FEW * t["self"].mean,
            (t["neither"], t["self"]),
            lambda neither, own: neither - FEW * own,
            hi=0.0,
        )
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

    acc, lacking = finals_of(m, "coin", ("ipp", "spp"), PRED_KEY)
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
        c.within(f"{LABEL[model]} ≈ 50%", v, 0.50, 0.50)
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
    c.compare(check, diff, ABOUT_EQUAL, above=False)
    # |x − y| does not move one way with x (it falls to 0 as x nears y, then rises again):
    # the check's bounds are on the signed margin, inside ±15%, where any movement counts
    c.bounds[check] = Bounds((counts[x], counts[y]), rel_margin, -ABOUT_EQUAL, ABOUT_EQUAL)


def _clearly_more(
    c: Claim, model: str, counts: dict[str, Final], kinds: tuple[str, str], paper: str, check: str
) -> None:
    """Adds ``model``'s (x − y) relative to the larger for the coins ``kinds`` = (x, y) and
    checks that x is "clearly more" than y (:data:`ABOUT_EQUAL`)."""
    x, y = kinds
    margin = derive(rel_margin, counts[x], counts[y])
    c.add(f"{model}/({x.title()} − {y.title()}) / larger", margin, paper, "%")
    c.compare(check, margin, ABOUT_EQUAL)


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
