"""What the evaluation traces say about each claim's mechanism (issue #29): pure functions of
one evaluation run's ``eval_trace.json`` table (:func:`analysis.source.RunSource.eval_trace`),
no I/O. The columns they read are written by :mod:`somlab.evaluate` (its docstring says what
each holds).

- :func:`door_accuracy_by_role`: Door, the accuracy of SOM's final estimate about the other
  by the role the other took (a goer, a sitter, neither);
- :func:`door_role_table`: Door, per model, how often a slot goes or sits, and when;
- :func:`coin_estimate_names`: Coin, which colour SOM's estimates name: the other's (right),
  the observer's own (impossible: Coin deals two distinct colours), or the third;
- :func:`recipe_role_table`: Recipe, per model and role (one or two copies of the shared
  type needed), the win rate and what the slot picked first.

A table with no rows for a question gives an empty frame (or NaN), never an error.
"""

from __future__ import annotations

import math

import pandas as pd

DOOR_ROLES = ("goer", "sitter", "neither")
RECIPE_ROLES = ("single", "doubled", "same", "none")
FIRST_PICKS = ("shared", "needed", "unneeded", "none")


def _som_rows(trace: pd.DataFrame) -> pd.DataFrame:
    """The rows of SOM observers (those with an ``inferred`` value)."""
    if "inferred" not in trace:
        return trace.iloc[0:0]
    return trace[trace["inferred"].notna()]


def _other_slot(trace: pd.DataFrame, columns: list[str]) -> pd.DataFrame:
    """Each row's episode partner's ``columns``, aligned with ``trace``'s rows."""
    partner = trace[["episode", "slot", *columns]].copy()
    partner["slot"] = 1 - partner["slot"]
    keyed = trace[["episode", "slot"]].merge(partner, on=["episode", "slot"], how="left")
    return keyed[columns].set_axis(trace.index)


def door_accuracy_by_role(trace: pd.DataFrame) -> pd.DataFrame:
    """Door: per role the *other* took (``DOOR_ROLES``), the SOM observers' rows
    (``episodes``) and the fraction whose final estimate named the other's goal
    (``accuracy``, SPEC §4's inference accuracy). Index: the roles seen, in that order."""
    som = _som_rows(trace)
    if som.empty or "role" not in trace:
        return pd.DataFrame(columns=["episodes", "accuracy"])
    other_role = _other_slot(trace, ["role"]).loc[som.index, "role"]
    grouped = som["inferred"].astype(bool).groupby(other_role)
    table = pd.DataFrame({"episodes": grouped.size(), "accuracy": grouped.mean()})
    return table.reindex([r for r in DOOR_ROLES if r in table.index])


def door_role_table(trace: pd.DataFrame) -> pd.DataFrame:
    """Door: per model, the slots' share of each role (``goer``, ``sitter``, ``neither``),
    the median step a goer (sitter) took its role at, and the success rate of its episodes."""
    if trace.empty or "role" not in trace:
        return pd.DataFrame()
    out = {}
    for model, rows in trace.groupby("model"):
        entry = {role: float((rows["role"] == role).mean()) for role in DOOR_ROLES}
        goers, sitters = rows[rows["role"] == "goer"], rows[rows["role"] == "sitter"]
        entry["goer_step"] = float(goers["goer_step"].median()) if len(goers) else math.nan
        entry["sitter_step"] = float(sitters["sitter_step"].median()) if len(sitters) else math.nan
        entry["success"] = float((rows["outcome"] == "success").mean())
        entry["rows"] = len(rows)
        out[model] = entry
    return pd.DataFrame(out).T


def coin_estimate_names(trace: pd.DataFrame) -> dict[str, float]:
    """Coin: over the SOM observers' final estimates (``final_*``) and over all their
    estimates (``all_*``), the fraction naming the other's colour (``other``, correct), the
    observer's own colour (``own``) and the third colour (``neither``). A goal is a colour,
    so an estimate equal to the row's ``goal`` names the observer's own."""
    names = ("other", "own", "neither")
    som = _som_rows(trace)
    finals: list[str] = []
    every: list[str] = []
    if som.empty:  # no SOM observer (another model's trace): no estimates, no columns for them
        som = pd.DataFrame(columns=["goal", "other_goal", "estimates"])
    for goal, other, estimates in zip(
        som["goal"], som["other_goal"], som["estimates"], strict=True
    ):
        kinds = ["other" if e == other else "own" if e == goal else "neither" for e in estimates]
        every.extend(kinds)
        if kinds:
            finals.append(kinds[-1])
    out: dict[str, float] = {}
    for prefix, kinds in (("final", finals), ("all", every)):
        for name in names:
            out[f"{prefix}_{name}"] = kinds.count(name) / len(kinds) if kinds else math.nan
    return out


def recipe_role_table(trace: pd.DataFrame) -> pd.DataFrame:
    """Recipe: per model and role (``RECIPE_ROLES`` seen), the rows, the win rate (crafted),
    the fraction whose first pick was a copy of the shared type, and the share of each kind
    of first pick (``first_shared``, ``first_needed``, ``first_unneeded``, ``first_none``).
    Index: (model, role)."""
    if trace.empty or "role" not in trace:
        return pd.DataFrame()
    out = {}
    for (model, role), rows in trace.groupby(["model", "role"]):
        entry = {
            "rows": len(rows),
            "win": float((rows["outcome"] == "crafted").mean()),
            "shared_first": float(rows["shared_first"].astype(bool).mean()),
        }
        for kind in FIRST_PICKS:
            entry[f"first_{kind}"] = float((rows["first_pick"] == kind).mean())
        out[(model, role)] = entry
    table = pd.DataFrame(out).T
    order = {r: i for i, r in enumerate(RECIPE_ROLES)}
    keys = sorted(table.index, key=lambda k: (k[0], order.get(k[1], len(order))))
    return table.loc[keys].rename_axis(["model", "role"])
