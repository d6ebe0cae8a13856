"""The inference-steps claims (SPEC §6, Figure 7): the gains from more steps, on the sweep's
runs."""

from __future__ import annotations

from typing import Any

from analysis.claims.base import (
    ACC_KEY,
    FINAL_TEXT,
    GAIN_SLACK,
    PAPER_GAIN_1_5,
    PAPER_GAIN_10_20,
    Claim,
    Measurements,
    derive,
    finite,
    gain,
)
from analysis.runs import (
    GAMES,
)

# ----------------------------------------------------------------------------- inference steps


def _sweep_text() -> str:
    return (
        "Runs of the sweep (tag somlab.sweep=ninf): SOM's final score (Coin train/reward, "
        f"Recipe SOM's win fraction, Door door/success; {FINAL_TEXT}) and final {ACC_KEY} at "
        "each inference.num_steps, every run read up to the episodes of the series' shortest "
        "(the main runs, at the game's default steps, may train longer than the sweep's)"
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
                    finite(early.value) and abs(early.value - PAPER_GAIN_1_5) <= GAIN_SLACK
                )
            if late is not None:
                c.checks["Coin: gain 10→20 < 0.45%"] = (
                    finite(late.value) and late.value < PAPER_GAIN_10_20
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
