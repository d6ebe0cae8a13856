"""The most likely cause of each claim that does not hold, and the experiment that shows it
(issue #29): one line under the claim in REPORT.md. A claim that is *not reached* has the
budget for its cause, with the curves that still move; the causes below are for claims
decided against the paper, each resting on a measurement this repository can rerun."""

from __future__ import annotations

from analysis.claims.base import Claim

BUDGET = "the budget"
STRUCTURE = "the game's structure"
DEVIATION = "a deviation from the paper"
SPREAD = "the seeds' spread"

RECIPE_RACE = (
    STRUCTURE,
    "the recipes decide the race: the agent that needs one copy of the shared type wins as "
    "soon as it picks either copy, and the trained one-copy agents win 0.92–0.95 whatever "
    "their model. Knowing the other's recipe cannot turn a two-copy race against an "
    "opponent that takes its copy first: a scripted oracle told the other's recipe wins "
    "0.498 against single-first (which takes the scarce item first), 0.618 against "
    "greedy-own and 1.000 only against doubled-first, which leaves it (docs/DECISIONS.md, "
    "'Recipe and Door learn' and 'What knowing the other's goal is worth (scripted)'; "
    "`experiments/yardsticks.py`).",
)
DOOR_BOARD = (
    STRUCTURE,
    "the board gives the other's goal away: a scripted pair told nothing of it (roles by "
    "position, the sitter following the goer's row) succeeds in 0.999 of the episodes, as "
    "greedy-both, told the goal, does (0.997), so inferring it can add next to nothing "
    "(`experiments/yardsticks.py`; docs/DECISIONS.md). Why SOM ends below NOM, and its two "
    "seeds far apart, is not measured yet: `experiments/estimate_ablation.py` on the "
    "trained Door SOM runs tells whether its policy uses its estimate.",
)
CAUSES: dict[str, tuple[str, str]] = {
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


def explain(claim: Claim) -> None:
    """Sets ``claim.why`` where its verdict is not *holds*: the budget for a claim not
    reached (with the curves still moving), else its cause in :data:`CAUSES`."""
    verdict = claim.verdict
    if verdict == "holds":
        claim.why = ""
    elif verdict.startswith("not reached"):
        moving = [k for k, mv in claim.movement().items() if mv.moving]
        claim.why = (
            f"{BUDGET}: {', '.join(moving) or 'a deciding curve'} still "
            f"{'moves' if len(moving) == 1 else 'move'} over the last 20% of training."
        )
    elif verdict.startswith("not evidence"):
        claim.why = f"{SPREAD}: one seed, so no interval over seeds."
    elif claim.id in CAUSES:
        cause, text = CAUSES[claim.id]
        claim.why = f"{cause}: {text}"
    elif verdict == "does not hold":
        claim.why = "not measured yet."
