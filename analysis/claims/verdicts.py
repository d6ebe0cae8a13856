"""The verdict rules: how a claim's checks, the movement of its deciding curves and the
seeds they rest on become *holds*, *does not hold*, *not reached at N episodes*, *not
evidence* or *no data* (issue #28). They read only the numbers that
:class:`~analysis.claims.base.Claim` gathers, so they can be tested on hand-made checks."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from analysis.stats import CONFIDENCE, Final, interval

STILL_MOVING = 0.05
"""A curve that decides a claim "still moves" when, over the last 20% of its training, its
fitted change exceeds 5% of its final value (:func:`analysis.stats.end_change`), as the mean
over seeds whose t interval (:data:`analysis.stats.CONFIDENCE`) leaves out 0: the claim is
then "not reached" at its budget, whatever its checks say so far, unless the curve moves
away from every flip of the checks it decides (:attr:`Movement.away`). (On one seed: the
change alone.) 5% is a third of :data:`~analysis.claims.base.ABOUT_EQUAL`: a curve moving less
would need more than the rest of a doubled budget to turn an "about as many" into a
"clearly more"."""
MIN_SEEDS = 2
"""A claim whose deciding quantities all rest on fewer seeds is "not evidence": no interval
over seeds can be given."""


@dataclass
class Movement:
    """How much one deciding quantity still moved at the end of its runs: each seed's
    :func:`~analysis.stats.end_change`, their mean and its t interval."""

    changes: list[float]
    mean: float
    interval: tuple[float, float]
    away: bool = False
    """Moving, but away from every flip of the checks it decides: further training in the
    same direction keeps their outcome (:meth:`~analysis.claims.base.Claim.movement` judges
    it from the checks' :class:`~analysis.claims.base.Bounds`)."""

    @classmethod
    def of(cls, value: Final) -> Movement:
        changes = value.end_changes()
        good = [c for c in changes if math.isfinite(c)]
        mean = float(np.mean(good)) if good else math.nan
        return cls(changes, mean, interval(good))

    @property
    def moving(self) -> bool:
        """Still moving (:data:`STILL_MOVING`): the mean change beyond the tolerance and,
        over two seeds or more, its interval clear of 0. A curve too short to fit (fewer
        than 3 points in its last 20%, and its last 3 reaching back before half its
        episodes: :func:`~analysis.stats.end_slope`) counts as moving: it cannot show that
        it is level."""
        if not math.isfinite(self.mean):
            return True
        if abs(self.mean) <= STILL_MOVING:
            return False
        lo, hi = self.interval
        return not (math.isfinite(lo) and lo <= 0 <= hi)

    @property
    def unsettles(self) -> bool:
        """Keeps a claim from being decided: :attr:`moving`, and not :attr:`away` from every
        flip it could cause."""
        return self.moving and not self.away

    @property
    def seeds(self) -> int:
        return len(self.changes)

    def to_dict(self) -> dict[str, Any]:
        return {
            "per_seed": list(self.changes),
            "mean": self.mean,
            "interval": list(self.interval),
            "moving": self.moving,
            "away": self.away,
        }


def verdict(
    checks: dict[str, bool],
    missing: list[str],
    movement: dict[str, Movement] | None = None,
    budget: str = "",
    seeds: int = MIN_SEEDS,
    unsettled: dict[str, str] | None = None,
    thin: set[str] | None = None,
) -> str:
    """*holds*, *does not hold*, *not reached at N episodes* or *not evidence*, from the
    checks and the movement of the deciding curves:

    - no check could be made: "no data (missing: ...)";
    - a deciding curve still moves (:attr:`Movement.moving`) and not only away from the
      checks' flips (:attr:`Movement.unsettles`): "not reached at N episodes", with how the
      checks fare so far;
    - every deciding quantity rests on fewer than :data:`MIN_SEEDS` seeds: "not evidence";
    - a check's interval over seeds holds its threshold (``unsettled``,
      :meth:`~analysis.claims.base.Claim.compare`) and no other check fails clear of its
      own: "not evidence" too, naming the check, since its seeds read both ways; so is a
      claim whose only failing checks rest on one seed (``thin``);
    - a check fails: "does not hold"; runs missing: "no data"; else "holds"."""
    movement = movement or {}
    if not checks:
        return f"no data (missing: {'; '.join(missing) or 'everything'})"
    so_far = "holds so far" if all(checks.values()) else "fails so far"
    if any(mv.unsettles for mv in movement.values()):
        return f"not reached at {budget} episodes ({so_far})"
    if seeds < MIN_SEEDS:
        return f"not evidence (1 seed; {so_far})"
    undecided = set(thin or ()) | set(unsettled or {})
    settled_fail = [k for k, ok in checks.items() if not ok and k not in undecided]
    if not settled_fail and not all(checks.values()) and not unsettled:
        name = next(k for k, ok in checks.items() if not ok)  # it fails on one seed alone
        return f"not evidence ({seeds} seeds: {name} on 1 seed; {so_far})"
    if unsettled and not settled_fail:  # a check that fails clear of its threshold decides
        failing = [k for k in unsettled if not checks.get(k, True)]
        name = (failing or list(unsettled))[0]  # a failing check first: it decides "so far"
        text = unsettled[name]
        more = f" and {len(unsettled) - 1} more" if len(unsettled) > 1 else ""
        return (
            f"not evidence ({seeds} seeds: {name}, its {CONFIDENCE:.0%} interval {text}"
            f"{more}; {so_far})"
        )
    if not all(checks.values()):
        return "does not hold"
    if missing:
        return f"no data (missing: {'; '.join(missing)})"
    return "holds"
