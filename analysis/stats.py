"""The numbers the figures and claims take from runs' curves: final values and bands over seeds.

Pure functions of logged histories (:class:`RunCurve`); they read no run and draw nothing.

- **Curves over seeds** (:func:`band`): every seed's curve is linearly interpolated onto one
  episode grid (the union of the logged episode counts, thinned to at most
  :data:`MAX_GRID_POINTS`) restricted to the range every seed covers, so a curve ends at the
  shortest seed's last logged point; the band is the mean ± the sample standard deviation
  (ddof = 1; 0 for a single seed).
- **Final value** of a run (:func:`final_value`): the mean of its last :data:`FINAL_FRACTION`
  (10%) of logged points of that metric (at least one point); over seeds (:func:`finals`), the
  mean and sample std of the finals. A rate is the median of all its points instead
  (:func:`median_value`).
- **Still moving** (:func:`end_change`): a run's fitted change over the last
  :data:`SLOPE_FRACTION` (20%) of its training episodes, relative to its final value; over
  seeds, the mean with a t interval (:func:`interval`).
- **Intervals over seeds** (:func:`interval`): Student's t interval of the mean, at
  :data:`CONFIDENCE`. With the 2–5 seeds a reproduction has, a bootstrap over seeds has 3–126
  distinct resamples and understates the spread; the t interval on the per-seed values (for
  a comparison, the paired per-seed differences) is the usual small-sample choice.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

FINAL_FRACTION = 0.1
MAX_GRID_POINTS = 400
SLOPE_FRACTION = 0.2
"""The share of a run's training episodes at its end over which :func:`end_slope` fits."""
SLOPE_POINTS = 3
"""The fewest points :func:`end_slope` fits a line to. Where the last :data:`SLOPE_FRACTION`
holds fewer (a run logged every 10,240 episodes for 50,176 has 2 there), it fits the last
this many points instead, if they lie in the second half of the run (:data:`SLOPE_REACH`)."""
SLOPE_REACH = 0.5
"""The earliest share of a run's episodes that :func:`end_slope`'s widened window may reach
back to: the fit stays on the end of training, never the whole curve."""
SLOPE_PER = 100_000
"""Slopes are per this many episodes."""
CONFIDENCE = 0.90
"""The two-sided confidence of every interval over seeds."""


@dataclass
class RunCurve:
    """One run's logged history of one quantity (steps = episode counts, ascending)."""

    run_id: str
    seed: int
    steps: np.ndarray
    values: np.ndarray

    @property
    def last_step(self) -> int:
        return int(self.steps[-1])

    @property
    def final(self) -> float:
        return final_value(self.values)


def up_to(curves: Sequence[RunCurve], step: int) -> list[RunCurve]:
    """``curves`` read as if each had stopped at ``step`` episodes: the points logged at
    ``step`` or before (a curve with none is left out). Runs of one comparison that trained
    to different budgets are compared at the shortest one this way."""
    out = []
    for c in curves:
        keep = c.steps <= step
        if keep.any():
            out.append(RunCurve(c.run_id, c.seed, c.steps[keep], c.values[keep]))
    return out


def final_value(values: Sequence[float] | np.ndarray) -> float:
    """The mean of the last :data:`FINAL_FRACTION` of ``values`` (at least one point)."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return math.nan
    k = max(1, math.ceil(FINAL_FRACTION * values.size))
    return float(values[-k:].mean())


def end_slope(curve: RunCurve, fraction: float = SLOPE_FRACTION) -> float:
    """The least-squares slope of ``curve`` over the last ``fraction`` of its episodes (the
    points logged at episode counts of at least ``(1 - fraction) * last``), per
    :data:`SLOPE_PER` episodes: how fast the run still moved when it stopped. Where that
    span holds fewer than :data:`SLOPE_POINTS` points, over the last :data:`SLOPE_POINTS`
    points if they lie in the last :data:`SLOPE_REACH` of the episodes; else NaN."""
    last = curve.steps[-1]
    keep = curve.steps >= (1 - fraction) * last
    if keep.sum() < SLOPE_POINTS:
        if curve.steps.size < SLOPE_POINTS:
            return math.nan
        if curve.steps[-SLOPE_POINTS] < (1 - SLOPE_REACH) * last:
            return math.nan
        keep = np.arange(curve.steps.size) >= curve.steps.size - SLOPE_POINTS
    x = curve.steps[keep].astype(float)
    return float(np.polyfit(x, curve.values[keep].astype(float), 1)[0] * SLOPE_PER)


def end_change(curve: RunCurve, fraction: float = SLOPE_FRACTION) -> float:
    """How much ``curve`` still moved at its end: its fitted change over the last ``fraction``
    of its episodes (:func:`end_slope` times that span), relative to the magnitude of its
    final value (:func:`final_value`). +0.10 = it rose by 10% of its final value over its
    last 20% of training. NaN where the slope cannot be fitted or the final value is 0."""
    slope = end_slope(curve, fraction)
    final = abs(curve.final)
    if not math.isfinite(slope) or not final:
        return math.nan
    return slope * fraction * curve.steps[-1] / SLOPE_PER / final


def interval(values: Sequence[float], confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Student's t interval of the mean of ``values`` (one per seed) at ``confidence``; NaNs
    are left out, and (nan, nan) with fewer than two values."""
    from scipy import stats as sps

    good = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if good.size < 2:
        return math.nan, math.nan
    half = sps.t.ppf(0.5 + confidence / 2, good.size - 1) * good.std(ddof=1) / math.sqrt(good.size)
    return float(good.mean() - half), float(good.mean() + half)


def levels_at(curve: RunCurve, tolerance: float, fraction: float = SLOPE_FRACTION) -> int:
    """The first logged episode count from which a moving mean of ``curve`` (over a window
    of ``fraction / 2`` of its points) stays within ``tolerance`` of its final value
    (:func:`final_value`) to the end: where it levelled off, as far as its budget shows."""
    values = np.asarray(curve.values, dtype=float)
    window = max(1, int(round(fraction / 2 * values.size)))
    smooth = np.convolve(values, np.ones(window) / window, mode="full")[: values.size]
    smooth[: window - 1] = np.cumsum(values[: window - 1]) / np.arange(1, window)
    off = np.abs(smooth - final_value(values)) > tolerance
    if not off.any():
        return int(curve.steps[0])
    last_off = int(np.nonzero(off)[0][-1])
    return int(curve.steps[min(last_off + 1, values.size - 1)])


def mean_of_curves(a: RunCurve, b: RunCurve) -> RunCurve:
    """The pointwise mean of two quantities of one run (at the episode counts both logged)."""
    common, ia, ib = np.intersect1d(a.steps, b.steps, return_indices=True)
    return RunCurve(a.run_id, a.seed, common, (a.values[ia] + b.values[ib]) / 2)


@dataclass
class Band:
    """Curves of several seeds on one episode grid: mean and sample std over seeds."""

    grid: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    seeds: list[int]


def band(curves: Sequence[RunCurve]) -> Band:
    """Aligns ``curves`` (one per seed) on a common episode grid; see the module docstring."""
    if not curves:
        raise ValueError("band() needs at least one curve")
    lo = max(c.steps[0] for c in curves)
    hi = min(c.steps[-1] for c in curves)
    grid = np.unique(np.concatenate([c.steps for c in curves]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    if grid.size == 0:  # the seeds share no episode range: fall back to the shortest
        shortest = min(curves, key=lambda c: c.steps[-1])
        grid = shortest.steps
    if grid.size > MAX_GRID_POINTS:
        grid = grid[np.linspace(0, grid.size - 1, MAX_GRID_POINTS).round().astype(int)]
    stacked = np.stack([np.interp(grid, c.steps, c.values) for c in curves])
    std = stacked.std(axis=0, ddof=1) if len(curves) > 1 else np.zeros(grid.size)
    return Band(grid, stacked.mean(axis=0), std, [c.seed for c in curves])


@dataclass
class Final:
    """The final values of one quantity, one per run (= per seed; see :func:`final_value`)."""

    values: np.ndarray
    seeds: list[int]
    run_ids: list[str]
    episodes: list[int]
    """Last logged episode count of each run (its training budget as reached)."""
    curves: list[RunCurve] = field(default_factory=list)
    """The runs' curves the values come from (seed order), where they are curves."""

    @property
    def mean(self) -> float:
        return float(self.values.mean())

    @property
    def std(self) -> float:
        return float(self.values.std(ddof=1)) if self.values.size > 1 else 0.0

    @property
    def interval(self) -> tuple[float, float]:
        """The t interval of the mean over seeds (:func:`interval`)."""
        return interval(self.values.tolist())

    def end_changes(self) -> list[float]:
        """Each run's :func:`end_change` (empty where the values come from no curves)."""
        return [end_change(c) for c in self.curves]

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean,
            "std": self.std,
            "interval": list(self.interval),
            "end_change": self.end_changes(),
            "n_seeds": int(self.values.size),
            "seeds": self.seeds,
            "per_run": [float(v) for v in self.values],
            "episodes": [min(self.episodes), max(self.episodes)],
            "run_ids": self.run_ids,
        }


def median_value(values: Sequence[float] | np.ndarray) -> float:
    """The median of all of ``values``: a run's rate, which moves with what else the machine
    ran, not with learning (NaN when there are none)."""
    values = np.asarray(values, dtype=float)
    return float(np.median(values)) if values.size else math.nan


def finals(
    curves: Sequence[RunCurve], of: Callable[[np.ndarray], float] = final_value
) -> Final | None:
    """The value ``of`` each curve's values (:func:`final_value` unless told), one per run;
    None when there is none."""
    if not curves:
        return None
    ordered = sorted(curves, key=lambda c: c.seed)
    return Final(
        np.array([of(c.values) for c in ordered], dtype=float),
        [c.seed for c in ordered],
        [c.run_id for c in ordered],
        [c.last_step for c in ordered],
        list(ordered),
    )
