"""analysis.mechanism on hand-made evaluation traces (the columns somlab.evaluate writes)."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from analysis.mechanism import (
    coin_estimate_names,
    door_accuracy_by_role,
    door_role_table,
    recipe_role_table,
)


def door_trace() -> pd.DataFrame:
    """Three episodes of a SOM pool: (observer inferred?, the partner's role) per slot."""
    rows = []
    episodes = [  # per episode: slot 0's (role, inferred), slot 1's (role, inferred), outcome
        (("goer", False), ("sitter", True), "success"),
        (("sitter", True), ("goer", True), "success"),
        (("neither", True), ("goer", False), "failure"),
    ]
    for e, (zero, one, outcome) in enumerate(episodes):
        for s, (role, inferred) in enumerate((zero, one)):
            rows.append(
                {
                    "episode": e,
                    "slot": s,
                    "model": "som",
                    "role": role,
                    "goer_step": 5 + e if role == "goer" else -1,
                    "sitter_step": 7 if role == "sitter" else -1,
                    "inferred": inferred,
                    "outcome": outcome,
                }
            )
    return pd.DataFrame(rows)


def test_door_accuracy_is_split_by_the_others_role():
    table = door_accuracy_by_role(door_trace())
    # about a goer: ep 0 slot 1 (True), ep 1 slot 0 (True), ep 2 slot 0 (True); about a
    # sitter: ep 0 slot 0 (False), ep 1 slot 1 (True); about neither: ep 2 slot 1 (False)
    assert list(table.index) == ["goer", "sitter", "neither"]
    assert table["episodes"].tolist() == [3, 2, 1]
    assert table["accuracy"].tolist() == [1.0, 0.5, 0.0]
    # without SOM rows or roles: an empty frame
    assert door_accuracy_by_role(door_trace().drop(columns="inferred")).empty
    assert door_accuracy_by_role(door_trace().drop(columns="role")).empty


def test_door_role_table():
    table = door_role_table(door_trace())
    som = table.loc["som"]
    assert som["goer"] == pytest.approx(3 / 6) and som["sitter"] == pytest.approx(2 / 6)
    assert som["neither"] == pytest.approx(1 / 6)
    assert som["goer_step"] == 6  # 5, 6, 7
    assert som["sitter_step"] == 7 and som["success"] == pytest.approx(4 / 6)


def test_coin_estimate_names():
    trace = pd.DataFrame(
        [
            {"slot": 0, "goal": 0, "other_goal": 1, "inferred": True, "estimates": [0, 2, 1]},
            {"slot": 1, "goal": 1, "other_goal": 0, "inferred": False, "estimates": [0, 1]},
            {"slot": 0, "goal": 2, "other_goal": 0, "inferred": False, "estimates": []},
        ]
    )
    names = coin_estimate_names(trace)
    assert names["final_other"] == 0.5 and names["final_own"] == 0.5
    assert names["final_neither"] == 0.0
    # all five estimates: 0 (own), 2 (neither), 1 (other), 0 (other), 1 (own)
    assert names["all_own"] == pytest.approx(2 / 5) and names["all_neither"] == pytest.approx(1 / 5)
    assert math.isnan(coin_estimate_names(trace.iloc[2:])["final_own"])
    spp = pd.DataFrame([{"slot": 0, "model": "spp", "goal": 0, "other_goal": 1}])
    assert all(math.isnan(v) for v in coin_estimate_names(spp).values())  # no SOM: no error


def test_recipe_role_table():
    rows = [
        ("som", "single", "crafted", "shared"),
        ("som", "single", "crafted", "needed"),
        ("som", "doubled", "not crafted", "shared"),
        ("nom", "single", "crafted", "shared"),
        ("nom", "doubled", "not crafted", "none"),
    ]
    trace = pd.DataFrame(
        [
            {"model": m, "role": r, "outcome": o, "first_pick": f, "shared_first": f == "shared"}
            for m, r, o, f in rows
        ]
    )
    table = recipe_role_table(trace)
    assert list(table.index) == [
        ("nom", "single"),
        ("nom", "doubled"),
        ("som", "single"),
        ("som", "doubled"),
    ]
    assert table.loc[("som", "single"), "win"] == 1.0
    assert table.loc[("som", "single"), "shared_first"] == 0.5
    assert table.loc[("som", "single"), "first_needed"] == 0.5
    assert table.loc[("som", "doubled"), "win"] == 0.0
    assert table.loc[("nom", "doubled"), "first_none"] == 1.0
    assert table.loc[("som", "single"), "rows"] == 2
    assert recipe_role_table(trace.drop(columns="role")).empty
