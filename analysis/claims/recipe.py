"""The Recipe claims (SPEC §6): pre-training, SOM's wins, ties and same-type pairs."""

from __future__ import annotations

import math

from analysis.claims.base import (
    BASELINES,
    CLEAR_MARGIN,
    FINAL_TEXT,
    PRETRAIN_KEYS,
    RANGE_SLACK,
    TIE,
    Claim,
    Measurements,
    derive,
)
from analysis.runs import (
    LABEL,
    MODELS,
    missing_metric,
    missing_pair,
    runs_of,
)
from analysis.stats import (
    finals,
    mean_of_curves,
)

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
            c.within(f"SOM vs {LABEL[b]} in range", som, 0.75, 0.80)
            d.within(f"{LABEL[b]} vs SOM in range", other, 0.15, 0.20)
    claims += [c, d]

    ties = _difference_claim(
        m,
        ("nom", "spp"),
        ("recipe-spp-ties-nom", "Recipe: SPP ties NOM.", "§4.3: “SPP ties against NOM”."),
        (f"|SPP − NOM| <= {TIE:.0%}", "|SPP − NOM| <= tie", (-TIE, TIE)),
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
            (CLEAR_MARGIN, math.inf),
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
            c.within(f"{LABEL[model]}–{LABEL[model]} in range", win, 0.40, 0.50)
    claims.append(c)
    return claims


def _difference_claim(
    m: Measurements,
    pair: tuple[str, str],
    claim: tuple[str, str, str],
    check: tuple[str, str, tuple[float, float]],
    paper: tuple[str, str, str],
) -> Claim:
    """Recipe: a claim on pairing a–b (``pair``) checked on b's final win fraction minus a's.
    ``claim``: its id, the paper's statement and quote; ``check``: the bound as the
    measurement states it, the check's name and the range the difference must lie in (ends
    included); ``paper``: the
    paper's words on a's and b's win fraction and on the difference."""
    a, b = pair
    claim_id, statement, quote = claim
    bound, check_name, (lo, hi) = check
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
        c.check(check_name, lo <= diff.value <= hi, (diff,), lo=lo, hi=hi)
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
        least = 0.90 - RANGE_SLACK
        c.check(f"{LABEL[model]} ≥ {least:.0%}", found.mean >= least, (found,), lo=least)
    return c
