"""The training-time claim (SPEC §6): SOM trains slower than the baselines."""

from __future__ import annotations

from analysis.claims.base import BASELINES, Claim, Measurements, finals_of
from analysis.plotting import GAME_TITLE
from analysis.runs import (
    GAMES,
    LABEL,
    RATE_KEY,
)
from analysis.stats import (
    median_value,
)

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
        judged=False,  # rates, not learning curves
    )
    for game in GAMES:
        rates, lacking = finals_of(m, game, ("som", *BASELINES), RATE_KEY, median_value)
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
