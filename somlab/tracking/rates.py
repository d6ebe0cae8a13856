"""A training run's speed, read from its logged points: episodes per second per interval.

The trainer logs each log interval's own rate (:data:`INTERVAL_RATE_KEY`) and the seconds
of its sitting (:data:`WALL_KEY`); these pure functions of a run's metric history turn them
into a rate that neither a pause nor a continuation from a checkpoint moves. The
reproduction's ETA (:func:`training_rate`) and the report's per-episode cost
(:func:`interval_rate_curve`) read a run's rate from here. No MLflow call.
"""

from __future__ import annotations

WALL_KEY = "perf/wall_s"
"""Seconds since the training phase started in its process, at each logged point (so it
starts again from 0 when a run is continued from a checkpoint). Its namesake
``perf/episodes_per_s`` is the mean rate over those seconds, so a pause of the process
(SIGSTOP, a suspended machine) drags every later point of the sitting down."""
INTERVAL_RATE_KEY = "perf/interval_episodes_per_s"
"""Each log interval's own episodes per second, as the trainer logs it; for a run without
it, :func:`interval_rates` derives it from :data:`WALL_KEY`."""


def interval_rates(steps, wall_s) -> list[tuple[float, float]]:
    """``(episode count, episodes per second)`` of each log interval of a training run
    that did not log :data:`INTERVAL_RATE_KEY`, from its :data:`WALL_KEY` points (one per
    step, ascending): an interval in which the wall-clock grew, and the first point's own
    from 0. An interval across a continuation from a checkpoint is left out where the
    wall-clock starts again below where it was; one whose new wall-clock has already passed
    the old (a sitting shorter than the next one's first interval) reads too fast, and one
    across a pause too slow, which is why :func:`training_rate` takes the median."""
    pairs = list(zip(steps, wall_s, strict=True))
    out = [(pairs[0][0], pairs[0][0] / pairs[0][1])] if pairs and pairs[0][1] > 0 else []
    for (s0, w0), (s1, w1) in zip(pairs, pairs[1:], strict=False):
        if s1 > s0 and w1 > w0:
            out.append((s1, (s1 - s0) / (w1 - w0)))
    return out


def interval_rate_curve(history) -> list[tuple[float, float]]:
    """``(episode count, episodes per second)`` of each log interval of a training run, from
    its metric history (a frame with columns key, step and value, in logged order): its
    :data:`INTERVAL_RATE_KEY` points where it logged them, else :func:`interval_rates` of its
    :data:`WALL_KEY` points. One point per episode count (a step logged again after a
    continuation from a checkpoint: the later point counts), ascending. Both the ETA
    (:func:`training_rate`) and the report's per-episode cost read a run's rate from here."""

    def last(key):
        rows = history[history.key == key].drop_duplicates("step", keep="last")
        return rows.sort_values("step", kind="stable")

    rates = last(INTERVAL_RATE_KEY)
    if len(rates):
        return list(zip(rates.step.astype(float), rates.value.astype(float), strict=True))
    wall = last(WALL_KEY)
    return interval_rates(list(wall.step), list(wall.value))


def training_rate(history) -> float | None:
    """A training run's episodes per second: the median over its
    :func:`interval_rate_curve`, so that neither a pause nor a continuation moves it. None
    when it logged neither key."""
    import statistics

    found = [rate for _, rate in interval_rate_curve(history)]
    return statistics.median(found) if found else None
