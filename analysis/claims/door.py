"""The Door claims (SPEC §6): SOM against the baselines and its margins beside Coin's and
Recipe's."""

from __future__ import annotations

from analysis.claims.base import (
    ABOUT_EQUAL,
    FINAL_TEXT,
    Claim,
    Derived,
    Measurements,
    derive,
    finals_of,
    minus,
    rel_margin,
    som_beats_baselines,
)
from analysis.plotting import GAME_TITLE
from analysis.runs import (
    GAMES,
    LABEL,
)
from analysis.stats import (
    Final,
)

# ----------------------------------------------------------------------------- Door


def door_claims(m: Measurements) -> list[Claim]:
    return [som_beats_baselines(m, "door"), _door_margin_claim(m)]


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
    success, lacking = finals_of(m, "door", ("som", "ipp", "spp"), "door/success")
    reward, coin_missing = finals_of(m, "coin", ("som", "ipp", "spp"), "train/reward")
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
            d.deciding[f"{game}/som vs {b}/som"] = som
            d.deciding[f"{game}/som vs {b}/{b}"] = other
            text = paper[game] + (" and slight" if game == "door" and b == "spp" else "")
            d.add(f"{game}/margin over {b}", margins[game][b], text, "%")
    for b in ("ipp", "spp"):
        door = margins["door"].get(b)
        if door is None:
            continue
        for game in ("coin", "recipe"):
            if b in margins[game]:
                d.check(
                    f"margin over {LABEL[b]}: Door < {GAME_TITLE[game]}",
                    door.value < margins[game][b].value,
                    (door, margins[game][b]),
                    minus,
                    hi=0.0,
                )
    if "spp" in margins["door"]:
        slight = margins["door"]["spp"]
        d.check(
            "Door: SOM beats SPP only slightly",
            0 < slight.value < ABOUT_EQUAL,
            (slight,),
            lo=0.0,
            hi=ABOUT_EQUAL,
        )
    return d
