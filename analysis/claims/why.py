"""The most likely cause of each claim that does not hold, and the experiment that shows it
(issue #29): one line under the claim in REPORT.md. A claim that is *not reached* has the
budget for its cause, with the curves that still move; the causes below are for claims
decided against the paper, each resting on a measurement this repository can rerun; on
Recipe and Door the scripted bounds' runs (:mod:`analysis.claims.bounds`) give its numbers.
:func:`attach_mechanism` adds, under each claim whose checks fail, what the evaluation
traces show of its mechanism (:mod:`analysis.claims.traces`)."""

from __future__ import annotations

from analysis.claims.base import GAMES, Claim
from analysis.claims.bounds import Bounds, door_sentence, recipe_sentence
from analysis.claims.traces import MECHANISM_OF, Mechanisms
from analysis.plotting import GAME_TITLE

BUDGET = "the budget"
STRUCTURE = "the game's structure"
DEVIATION = "a deviation from the paper"
SPREAD = "the seeds' spread"
PARTNER = "the other's trained policy"

COIN_LEFT = (
    STRUCTURE,
    "the other agent collects its own goal's coins, which are this agent's Other coins, so "
    "fewer Other than Neither coins are left to find. Of the Other and Neither coins on the "
    "board when a baseline collects one, 42.4–43.3% are Other, and its collections are "
    "43.0–47.1% Other; at each collecting move it takes Other as often as the coins next "
    "to it offer (within 0.01). SOM takes 67.1–74.0% Other from the same 41.4–42.2% left, "
    "and 2–3 points more than the coins next to it offer. The baselines do not tell the "
    "two colours apart, and a collector blind to them gathers fewer Other coins "
    "(experiments/coin_baselines.py on the shipped networks of NOM seeds 0–2, IPP and SPP "
    "seed 0 and SOM seeds 0–2 at 3M episodes, 2,048 evaluation episodes each; "
    "docs/DECISIONS.md, 'Why two Coin baseline claims do not hold').",
)
COIN_PREDICTABLE = (
    PARTNER,
    "the other's trained Coin policy is nearly deterministic: its largest action "
    "probability averages 0.910 (IPP seed 0's partner) and 0.924 (SPP seed 0's), the "
    "accuracy of a predictor that knew that policy; IPP and SPP predict 60.7% and 61.6%, "
    "two thirds of that. The paper's ~50% rests on how deterministic its partners were, "
    "which it does not report (experiments/coin_baselines.py, 2,048 evaluation episodes "
    "each at 3M; docs/DECISIONS.md, 'Why two Coin baseline claims do not hold').",
)

RECIPE_RACE = (
    STRUCTURE,
    "the recipes decide the race: the agent that needs one copy of the shared type wins as "
    "soon as it picks either copy, and the trained one-copy agents win 0.92–0.95 whatever "
    "their model (docs/DECISIONS.md, 'Recipe and Door learn'). Knowing the other's recipe "
    "cannot turn a two-copy race against an opponent that takes its copy first; and the "
    "trained SOM plays alike whatever recipe it is fed (fed the true one it wins at most 1.4 "
    "points more, fed a wrong one at most 2.2 less, on six networks: docs/DECISIONS.md, "
    "'What SOM's policy is fed').",
)
DOOR_BOARD = (
    STRUCTURE,
    "the board gives the other's goal away: a goer must stand in its door's row to enter, "
    "so a sitter can follow it without inferring anything.",
)
DOOR_OPEN = (
    "not measured yet",
    "the board does not give the other's goal away, so SOM's inference has room to help.",
)
DOOR_REST = (
    "On four trained Door SOM networks (seeds 2 to 5 at 400k episodes), the final estimate "
    "about a sitter is at chance on every seed (0.197–0.241 against 1/5) and about a goer "
    "0.248–0.572. Seed 2 plays alike whatever goal it is fed; seeds 3, 4 and 5 succeed less "
    "when fed the true goal than with their own estimate (by 11.4, 9.7 and 14.0 points): the "
    "policy reads the estimate as a signal of its own, not as the other's goal. "
    "docs/DECISIONS.md, 'What SOM's policy is fed'."
)
ACCURACY_CAUSES: dict[str, tuple[str, str]] = {
    "door": (
        STRUCTURE,
        "on Door the accuracy counts the estimates of both slots, and a switch-sitter moves "
        "on its belief about the goer's goal, not on its own goal, so there is little of its "
        "goal in its moves to read: SOM reads a goer's goal better than a sitter's (its "
        "accuracy by the other's role is in the mechanism line below; docs/DECISIONS.md, "
        "'What SOM's policy is fed', seeds 2 to 5), and the seeds spread from chance up",
    ),
}
"""Game → (cause, line) of an inference-accuracy claim that fails on that game."""
ACCURACY_CLAIMS = ("inference-accuracy-range", "inference-inferred-fraction")
CAUSES: dict[str, tuple[str, str]] = {
    "coin-baselines-other-neither": COIN_LEFT,
    "coin-prediction-accuracy": COIN_PREDICTABLE,
    "recipe-som-wins": RECIPE_RACE,
    "recipe-baselines-win-little": RECIPE_RACE,
    "recipe-tog-beats-som": RECIPE_RACE,
    "door-som-beats-baselines": DOOR_BOARD,
    "door-smaller-margin": DOOR_BOARD,
    "som-slower": (
        DEVIATION,
        "somlab's SPP steps a second recurrent network on each of the agent's turns and "
        "feeds its state to the policy (docs/DECISIONS.md, Models), which costs more on this "
        "CPU than SOM's inference; the paper gives no training times.",
    ),
}
"""Claim id → (cause, the line that says it, with the experiment that shows it)."""


def explain(claim: Claim, bounds: Bounds | None = None) -> None:
    """Sets ``claim.why`` where its verdict is not *holds*: the budget for a claim not
    reached (with the curves still moving), else its cause in :data:`CAUSES`, followed on
    Recipe and Door by what the scripted bounds' runs say (``bounds``, read from the runs;
    without it, the cause alone). On Door the bounds decide the cause: where the pair told
    nothing of the goal does not match greedy-both, the board does not give it away."""
    verdict = claim.verdict
    if verdict == "holds":
        claim.why = ""
    elif verdict.startswith("not reached"):
        moving = [k for k, mv in claim.movement().items() if mv.unsettles]
        claim.why = (
            f"{BUDGET}: {', '.join(moving) or 'a deciding curve'} still "
            f"{'moves' if len(moving) == 1 else 'move'} over the last 20% of training."
        )
    elif verdict.startswith("no data"):
        claim.why = ""  # no measurement to explain: the verdict names the missing runs
    elif verdict.startswith("not evidence (1 seed"):
        claim.why = f"{SPREAD}: one seed, so no interval over seeds."
    elif verdict.startswith("not evidence") and not claim.unsettled:
        thin = ", ".join(k for k in claim.checks if k in claim.thin and not claim.checks[k])
        claim.why = f"{SPREAD}: {thin or 'a check'} on one seed, so no interval over seeds."
    elif verdict.startswith("not evidence"):
        # each unsettled check with its interval, over the seeds it pairs (maybe fewer than
        # the claim's): "SOM > NOM: [-0.25, 0.39] over 4 seeds holds 0"
        held = "; ".join(f"{k}: {v}" for k, v in claim.unsettled.items())
        claim.why = f"{SPREAD}: {held}, so the seeds read both ways; more seeds decide it."
    elif claim.id in ACCURACY_CLAIMS and verdict == "does not hold":
        games = failing_games(claim)
        known = [g for g in games if g in ACCURACY_CAUSES]
        parts = [ACCURACY_CAUSES[g][1] for g in known]
        parts += [f"on {GAME_TITLE[g]}, not measured yet" for g in games if g not in known]
        if known:
            text = "; ".join(parts)
            claim.why = f"{ACCURACY_CAUSES[known[0]][0]}: {text[0].upper()}{text[1:]}."
        else:
            claim.why = "not measured yet."
    elif claim.id in CAUSES:
        cause, text = CAUSES[claim.id]
        if bounds is not None and claim.id.startswith("door-"):
            if bounds.door_match() is False:
                cause, text = DOOR_OPEN
            text = f"{text} {door_sentence(bounds)} {DOOR_REST}"
        elif bounds is not None and claim.id.startswith("recipe-"):
            text = f"{text} {recipe_sentence(bounds)}"
        elif claim.id.startswith("door-"):
            text = f"{text} {DOOR_REST}"
        claim.why = f"{cause}: {text}"
    elif verdict == "does not hold":
        claim.why = "not measured yet."


def failing_games(claim: Claim, unsettled: bool = False) -> list[str]:
    """The games of a claim's failing checks (with ``unsettled``, and of its passing checks
    whose seeds read both ways), in the order of :data:`GAMES` (a check's name starts with
    its game: "door/SOM in range")."""
    failing = [
        name
        for name, ok in claim.checks.items()
        if not ok or (unsettled and name in claim.unsettled)
    ]
    return [g for g in GAMES if any(name.startswith(g) for name in failing)]


def attach_mechanism(claim: Claim, mechanisms: Mechanisms) -> None:
    """Sets ``claim.mechanism`` (and its values) where some check of a claim whose mechanism
    the traces show (:data:`~analysis.claims.traces.MECHANISM_OF`) fails, or passes on
    seeds that read both ways (:attr:`~analysis.claims.base.Claim.unsettled`); for a claim
    on every game, the line of each game whose check fails or is unsettled."""
    of = MECHANISM_OF.get(claim.id)
    claim.mechanism, claim.mechanism_values = "", {}
    if of is None or not claim.checks or (all(claim.checks.values()) and not claim.unsettled):
        return
    if isinstance(of, str):
        claim.mechanism, claim.mechanism_values = mechanisms.of(of)
        return
    games = [g for g in failing_games(claim, unsettled=True) if g in of]
    lines = {g: mechanisms.of(g) for g in games}
    claim.mechanism = " ".join(f"{GAME_TITLE[g]}: {line}" for g, (line, _) in lines.items())
    claim.mechanism_values = {g: values for g, (_, values) in lines.items()}
