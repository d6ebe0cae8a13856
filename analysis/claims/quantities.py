"""The quantities a claim is checked on: :class:`Derived` (a comparison computed seed by
seed from measured :class:`~analysis.stats.Final` values, :func:`derive`) with the numbers it
is made of (:func:`rel_margin`, :func:`rel_diff`, :func:`minus`, :func:`gain`), and the
:class:`Bounds` a check records, which tell a still-moving curve that could flip the check
from one moving away from every flip (:func:`absolute_change` is the step it is moved by)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from analysis.stats import Final, final_value, interval


@dataclass
class Derived:
    """A quantity computed from measured ones. ``value`` is what checks use: the mean of
    ``per_seed`` where the inputs pair by seed, so that it is the centre of
    :attr:`interval`; else the quantity of the inputs' means, or of the pooled evaluation
    episodes. ``per_seed`` holds the quantity computed seed by seed where the inputs pair by
    seed (one run per seed), for the std and the interval."""

    value: float
    seeds: list[int]
    """The seeds of the inputs (all of them). A Derived has no curves of its own: the claim
    that shows it judges movement on its inputs (:attr:`Claim.deciding`)."""
    episodes: list[int]
    """The inputs' last logged episode counts (traces: the training budget of the runs)."""
    per_seed: dict[int, float] = field(default_factory=dict)
    detail: dict[str, Any] = field(default_factory=dict)
    """Extra numbers for report.json (counts of evaluation episodes, run ids, ...)."""
    note: str = ""
    """Shown beside the value in REPORT.md."""
    fn: Callable[..., float] | None = None
    inputs: tuple[Final, ...] = ()
    """What :func:`derive` computed it with (``fn`` of the ``inputs``): how it would move with
    them (:meth:`moved`). Empty for a quantity computed otherwise."""

    def moved(self, which: Final, by: float) -> float:
        """:attr:`value` if ``which``'s mean moved by ``by``: ``fn`` of the inputs' means,
        before and after, added to :attr:`value` (``which`` not among the inputs: the value)."""
        if self.fn is None or not any(x is which for x in self.inputs):
            return self.value
        before = self.fn(*(x.mean for x in self.inputs))
        after = self.fn(*(x.mean + by if x is which else x.mean for x in self.inputs))
        return self.value + after - before

    @property
    def mean(self) -> float:
        return self.value

    @property
    def std(self) -> float:
        good = [v for v in self.per_seed.values() if math.isfinite(v)]
        return float(np.std(good, ddof=1)) if len(good) > 1 else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        """The t interval over seeds of the per-seed values (for a comparison, the paired
        differences); (nan, nan) with fewer than two seeds paired."""
        return interval(list(self.per_seed.values()))

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean": self.value,
            "std": self.std,
            "interval": list(self.interval),
            "n_seeds": len(self.seeds),
            "seeds": list(self.seeds),
            "per_seed": {str(s): v for s, v in self.per_seed.items()},
            "episodes": [min(self.episodes), max(self.episodes)] if self.episodes else [],
            **self.detail,
        }


def derive(fn: Callable[..., float], *inputs: Final) -> Derived:
    """``fn`` per seed where every input has one run per seed, and the value the mean over
    the seeds that all inputs have (a comparison's value is then the centre of its paired
    interval, and a seed that one side lacks weighs on neither); ``fn`` of the inputs'
    means where they do not pair (two runs of one seed, as a Recipe pairing's slot orders).
    Paired by seed at equal episodes: where the inputs carry their curves, each seed's
    inputs are read up to the episodes that all of that seed's runs reached
    (:func:`~analysis.stats.final_value` of each curve cut there)."""
    value = fn(*(x.mean for x in inputs))
    by_seed = [dict(zip(x.seeds, x.values.tolist(), strict=True)) for x in inputs]
    per_seed: dict[int, float] = {}
    if all(len(d) == len(x.seeds) for d, x in zip(by_seed, inputs, strict=True)):
        common = set.intersection(*(set(d) for d in by_seed))
        if all(len(x.curves) == len(x.seeds) for x in inputs):
            curves = [dict(zip(x.seeds, x.curves, strict=True)) for x in inputs]
            for s in common:
                upto = min(c[s].last_step for c in curves)
                by_seed = [
                    {**d, s: final_value(c[s].values[c[s].steps <= upto])}
                    for d, c in zip(by_seed, curves, strict=True)
                ]
        per_seed = {s: fn(*(d[s] for d in by_seed)) for s in sorted(common)}
        good = [v for v in per_seed.values() if math.isfinite(v)]
        if good:
            value = float(np.mean(good))
    # the seeds its interval is over: the paired ones where there are, else every input's
    seeds = sorted(per_seed) if per_seed else sorted(set().union(*(x.seeds for x in inputs)))
    episodes = [e for x in inputs for e in x.episodes]
    return Derived(value, seeds, episodes, per_seed, fn=fn, inputs=inputs)


def rel_diff(a: float, b: float) -> float:
    """|a − b| relative to the larger magnitude (0 when both are 0)."""
    scale = max(abs(a), abs(b))
    return abs(a - b) / scale if scale else 0.0


def rel_margin(a: float, b: float) -> float:
    """(a − b) relative to the larger magnitude (0 when both are 0): the signed
    :func:`rel_diff`, comparable across games whatever their units."""
    scale = max(abs(a), abs(b))
    return (a - b) / scale if scale else 0.0


def minus(a: float, b: float) -> float:
    """a − b: the number of a check "a >= b" (its :class:`Bounds` from 0)."""
    return a - b


def gain(lo: float, hi: float) -> float:
    """The relative gain from ``lo`` to ``hi``: (hi − lo) / |lo| (nan when lo is 0)."""
    return (hi - lo) / abs(lo) if lo else math.nan


def finite(*xs: float) -> bool:
    return all(isinstance(x, int | float) and math.isfinite(x) for x in xs)


@dataclass
class Bounds:
    """Where a check's quantity must lie for it to hold: ``of`` the means of ``values``
    between ``lo`` and ``hi`` (an infinite end: no bound that side; the check itself says
    whether an end counts). The claim reads it to tell a still-moving curve that could flip
    the check from one moving away from every flip (:meth:`Claim.movement`)."""

    values: tuple[Final | Derived, ...]
    of: Callable[..., float]
    """Moves one way with each input (a difference, a ratio, a relative margin; not an
    absolute difference, which turns at 0: record that as the signed one between ±E)."""
    lo: float = -math.inf
    hi: float = math.inf

    @property
    def opaque(self) -> bool:
        """A value computed otherwise than by :func:`derive` from measured quantities (no
        ``fn``, or a derived input): how it moves with the curves cannot be told."""
        return any(
            isinstance(v, Derived)
            and (v.fn is None or any(isinstance(x, Derived) for x in v.inputs))
            for v in self.values
        )

    def uses(self, which: Final) -> bool:
        """Whether ``which`` is one of the values, or an input of one."""
        return any(
            v is which or (isinstance(v, Derived) and any(x is which for x in v.inputs))
            for v in self.values
        )

    def number(self, which: Final | None = None, by: float = 0.0) -> float:
        """``of`` the values' means, with ``which``'s mean moved by ``by``."""
        means = [
            v.moved(which, by) if isinstance(v, Derived) else v.mean + (by if v is which else 0.0)
            for v in self.values
        ]
        return self.of(*means)

    def toward_flip(self, holds: bool, which: Final, by: float) -> bool:
        """Whether moving ``which`` by ``by`` brings the number toward an end that would
        flip the check: a check that holds, toward a finite end; one that fails, back toward
        the range."""
        now, step = self.number(), self.number(which, by) - self.number()
        if not (math.isfinite(now) and math.isfinite(step)) or step == 0:
            return not math.isfinite(step)
        if holds:
            return math.isfinite(self.lo) if step < 0 else math.isfinite(self.hi)
        if self.lo < now < self.hi:  # fails on its seeds, inside at the means: any movement
            return True
        below = not math.isfinite(self.hi) or (math.isfinite(self.lo) and now <= self.lo)
        return step > 0 if below else step < 0


def same(x: float) -> float:
    return x


def absolute_change(value: Final) -> float:
    """The mean over seeds of each run's change over its last 20%, in the quantity's own
    units (:func:`~analysis.stats.end_change` times the run's final value's magnitude)."""
    changes = [
        ch * abs(c.final)
        for ch, c in zip(value.end_changes(), value.curves, strict=True)
        if math.isfinite(ch)
    ]
    return float(np.mean(changes)) if changes else math.nan
