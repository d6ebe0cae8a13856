"""Optuna studies: each module declares a search space and an objective as config overrides.

A study module defines ``MODEL`` and ``space(trial)``, which returns the trial's overrides
(``{"inference.lr": 0.05, ...}``). It may set what differs from the defaults of
:data:`somlab.study.STUDY_DEFAULTS`: ``GAME`` (coin), ``OPPONENT``, ``EPISODES`` (the budget
of one trial, 20,000), ``METRIC`` (the logged metric to optimise, last value:
``train/reward``), ``DIRECTION`` (maximize) and ``base_overrides`` (applied to every trial:
a log every 2,000 episodes). A module with a ``GRID``
(``{parameter: [values]}``) runs its grid points instead of sampling (TPE otherwise). Run one
with ``somlab study NAME --trials N``.
"""

NAMES = ("inference", "ninf", "a2c")
