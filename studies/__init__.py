"""Optuna studies: each module declares a search space and an objective as config overrides.

A study module defines ``GAME``, ``MODEL`` (and optionally ``OPPONENT``), ``EPISODES`` (the
default budget of one trial), ``METRIC`` (the logged metric to optimise, last value) and
``DIRECTION``, ``base_overrides`` (a dict applied to every trial) and ``space(trial)`` that
returns the trial's overrides (``{"inference.lr": 0.05, ...}``). A module with a ``GRID``
(``{parameter: [values]}``) runs its grid points instead of sampling (TPE otherwise). Run one
with ``somlab study NAME --trials N``.
"""

NAMES = ("inference", "ninf", "a2c")
