"""The scripted bounds (issue #29 item 2) and the traces' mechanism lines (item 1) as the
report reads them, from an in-memory run source shaped as :mod:`analysis.source` answers:
the Recipe table and what knowing the other's recipe is worth, whether the Door board gives
the goal away, the lines on the figures, and a line of numbers (or "no data") under each
failed claim whose mechanism the traces show."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from analysis import door_success, recipe_win
from analysis.claims.base import Claim
from analysis.claims.bounds import read_bounds
from analysis.claims.traces import Mechanisms, mechanism_line
from analysis.claims.why import DOOR_OPEN, attach_mechanism, explain
from analysis.plotting import Missing, bound_lines, result_paths
from analysis.report import write_report
from analysis.runs import snapshot
from analysis.source import use_source
from analysis.stats import RunCurve, finals
from somlab.config import BOUND_PAIRS

STEPS = (100, 200, 300)
TAGS = {"protocol": "somlab.protocol", "source_run": "somlab.source_run"}


class FakeSource:
    """Runs as :class:`analysis.source.RunSource` answers for them."""

    def __init__(self) -> None:
        self.runs: dict[tuple[str, str], list[dict]] = {}
        self.metrics: list[dict] = []
        self.traces: dict[str, pd.DataFrame] = {}
        self._n = 0

    @property
    def key(self) -> str:
        return f"fake:{id(self)}"

    def add_run(self, game, model, opponent="", metrics=None, run_type="train", **tags) -> str:
        self._n += 1
        run_id = f"r{self._n}"
        row = {
            "run_id": run_id,
            "status": "FINISHED",
            "start_time": pd.Timestamp(self._n, unit="s", tz="UTC"),
            "params.model": model,
            "params.opponent": opponent,
            "params.seed": "0",
            "params.episodes": str(STEPS[-1]),
            "tags.somlab.type": run_type,
            **{f"tags.{TAGS[k]}": v for k, v in tags.items()},
        }
        self.runs.setdefault((game, run_type), []).append(row)
        for key, value in (metrics or {}).items():
            for step in STEPS:
                self.metrics.append({"run_id": run_id, "key": key, "step": step, "value": value})
        return run_id

    def finished_runs(self, game: str, run_type: str) -> pd.DataFrame:
        return pd.DataFrame(self.runs.get((game, run_type), []))

    def metric_history(self, run_ids, keys) -> pd.DataFrame:
        rows = [m for m in self.metrics if m["run_id"] in run_ids and m["key"] in keys]
        return pd.DataFrame(rows, columns=["run_id", "key", "step", "value"])

    def eval_trace(self, run_id: str) -> pd.DataFrame | None:
        table = self.traces.get(run_id)
        return None if table is None else table.copy()


RECIPE_WINS = {  # (slot 0, slot 1): (win of slot 0, win of slot 1), as DECISIONS measures
    ("greedy-own", "greedy-own"): (0.49, 0.51),
    ("oracle", "greedy-own"): (0.62, 0.38),
    ("oracle", "single-first"): (0.50, 0.50),
    ("oracle", "doubled-first"): (1.0, 0.0),
    ("greedy-own", "single-first"): (0.42, 0.58),  # slot order reversed from BOUND_PAIRS
    ("doubled-first", "greedy-own"): (0.18, 0.82),
    ("single-first", "doubled-first"): (0.88, 0.12),
    ("single-first", "single-first"): (0.5, 0.5),
    ("doubled-first", "doubled-first"): (0.5, 0.5),
}


def with_bounds(source: FakeSource, by_position: float = 0.999) -> None:
    for (a, b), (win_a, win_b) in RECIPE_WINS.items():
        metrics = {"recipe/win": win_a, "recipe/win_opponent": win_b}
        source.add_run("recipe", a, "" if a == b else b, metrics, protocol="bound")
    source.add_run("door", "greedy-both", "", {"door/success": 0.997})
    source.add_run("door", "by-position", "", {"door/success": by_position})


def test_the_bounds_say_what_knowing_the_others_goal_is_worth():
    source = FakeSource()
    with_bounds(source)
    with use_source(source), snapshot():
        bounds = read_bounds()
    assert bounds.missing == []
    assert bounds.recipe[("oracle", "greedy-own")] == pytest.approx(0.62)
    assert bounds.recipe[("greedy-own", "single-first")] == pytest.approx(0.42)
    assert bounds.recipe[("single-first", "greedy-own")] == pytest.approx(0.58)  # reversed
    assert bounds.recipe[("doubled-first", "single-first")] == pytest.approx(0.12)
    assert bounds.recipe[("greedy-own", "greedy-own")] == pytest.approx(0.50)  # both slots
    worth = bounds.recipe_worth()
    assert worth["greedy-own"]["best_uninformed"] == "single-first"
    assert worth["greedy-own"]["worth"] == pytest.approx(0.62 - 0.58)
    assert worth["single-first"]["worth"] == pytest.approx(0.0)
    assert worth["doubled-first"]["worth"] == pytest.approx(1.0 - 0.88)
    assert bounds.door_match() is True
    data = bounds.to_dict()
    assert data["door_board_gives_goal_away"] is True
    assert data["recipe_win"]["oracle"]["doubled-first"] == pytest.approx(1.0)
    json.dumps(data, allow_nan=False)


def test_without_bound_runs_the_bounds_say_what_is_missing():
    source = FakeSource()
    with use_source(source), snapshot():
        bounds = read_bounds()
        assert bound_lines("recipe") == {} and bound_lines("door") == {}
    assert bounds.recipe_worth() == {} and bounds.door_match() is None
    assert len(bounds.missing) == 2 + sum(len(p) for p in BOUND_PAIRS.values())
    assert "door: no finished runs of scripted pair by-position (bound)" in bounds.missing


def failed_claim(claim_id: str) -> Claim:
    """A claim whose check fails on level curves of three seeds: it does not hold."""
    steps = np.arange(10_000, 510_000, 10_000)
    level = [RunCurve(f"r{s}", s, steps, np.full(len(steps), 0.5)) for s in range(3)]
    claim = Claim(claim_id, "a claim", "measured", checks={"a check": False})
    claim.add("m", finals(level), "—")
    assert claim.verdict == "does not hold"
    return claim


def test_the_why_lines_read_the_bounds_and_door_follows_the_board():
    source = FakeSource()
    with_bounds(source)
    with use_source(source), snapshot():
        bounds = read_bounds()
    recipe = failed_claim("recipe-som-wins")
    door = failed_claim("door-som-beats-baselines")
    for claim in (recipe, door):
        explain(claim, bounds)
    assert "wins 0.620 against greedy-own, 0.500 against single-first, 1.000 against" in recipe.why
    assert "worth +0.040, +0.000, +0.120" in recipe.why
    assert door.why.startswith("the game's structure: the board gives the other's goal away")
    assert "succeeds in 0.999 of the episodes, greedy-both, told it, in 0.997" in door.why
    # a pair told nothing that falls short of greedy-both: the board does not give it away
    far = FakeSource()
    with_bounds(far, by_position=0.5)
    with use_source(far), snapshot():
        explain(door, read_bounds())
    assert door.why.startswith(f"{DOOR_OPEN[0]}: {DOOR_OPEN[1]}")
    assert "49.7 points apart" in door.why


def test_the_bounds_are_lines_on_the_recipe_and_door_figures(tmp_path):
    source = FakeSource()
    with_bounds(source)
    with use_source(source), snapshot():
        assert bound_lines("recipe") == pytest.approx(
            {
                "oracle vs greedy-own": 0.62,
                "oracle vs single-first": 0.50,
                "oracle vs doubled-first": 1.0,
            }
        )
        assert bound_lines("door") == pytest.approx({"by-position": 0.999})
        door = door_success.draw(tmp_path)
        recipe = recipe_win.draw(tmp_path)
    # no learned runs: the door figure draws its yardsticks and bound, and says what it lacks
    assert isinstance(door, Missing) and result_paths(door)
    assert not any("by-position" in item for item in door.items)
    assert isinstance(recipe, Missing) and not result_paths(recipe)  # no pairing to draw


def trace_rows(game: str) -> list[dict]:
    """Two episodes of a SOM evaluation with the mechanism columns of somlab.evaluate."""
    if game == "coin":
        return [  # slot 0 ends on the other's colour, slot 1 on its own
            {"episode": 0, "slot": 0, "model": "som", "goal": 0, "other_goal": 1,
             "estimates": [0, 1], "inferred": True},
            {"episode": 0, "slot": 1, "model": "som", "goal": 1, "other_goal": 0,
             "estimates": [2, 1], "inferred": False},
        ]  # fmt: skip
    if game == "recipe":
        return [
            {"episode": e, "slot": s, "model": m, "role": role, "outcome": outcome,
             "first_pick": first, "shared_first": first == "shared",
             "inferred": True if m == "som" else None}
            for e, rows in enumerate(
                [
                    (("som", "single", "crafted", "shared"), ("nom", "doubled", "none", "needed")),
                    (("som", "doubled", "none", "needed"), ("nom", "single", "crafted", "shared")),
                ]
            )
            for s, (m, role, outcome, first) in enumerate(rows)
        ]  # fmt: skip
    return [
        {"episode": 0, "slot": 0, "model": "som", "role": "goer", "goer_step": 4,
         "sitter_step": -1, "inferred": False, "outcome": "success"},
        {"episode": 0, "slot": 1, "model": "som", "role": "sitter", "goer_step": -1,
         "sitter_step": 6, "inferred": True, "outcome": "success"},
    ]  # fmt: skip


def with_traces(source: FakeSource, drop: tuple[str, ...] = ()) -> None:
    for game in ("coin", "recipe", "door"):
        opponent = "nom" if game == "recipe" else ""
        train = source.add_run(game, "som", opponent, {})
        for _ in range(2):  # two evaluations of one run: their episodes must not merge
            run = source.add_run(game, "som", opponent, run_type="eval", source_run=train)
            source.traces[run] = pd.DataFrame(trace_rows(game)).drop(
                columns=[c for c in drop if c in trace_rows(game)[0]]
            )


def test_a_failed_claim_gets_a_line_of_numbers_from_the_traces():
    source = FakeSource()
    with_traces(source)
    with use_source(source), snapshot():
        coin, coin_values = mechanism_line("coin")
        recipe, recipe_values = mechanism_line("recipe")
        door, door_values = mechanism_line("door")
        mechanisms = Mechanisms()
        held = Claim("recipe-som-wins", "a claim", "measured", checks={"ok": True})
        attach_mechanism(held, mechanisms)
        failed = failed_claim("recipe-som-wins")
        attach_mechanism(failed, mechanisms)
        other = failed_claim("som-slower")
        attach_mechanism(other, mechanisms)
    assert coin == (
        "SOM's final estimate names the other's colour in 50.0%, its own colour (impossible: "
        "Coin deals two different colours) in 50.0% and the third in 0.0% of 4 episode-slots; "
        "over all its 8 estimates 25.0% / 50.0% / 25.0%."
    )
    assert coin_values["eval_runs"] == 2 and coin_values["final_own"] == 0.5
    assert recipe.startswith("Win rate by role (the slot needs one copy of the shared type")
    assert "SOM 100.0% / 0.0%, first pick shared 100.0% / 0.0% (n 2 / 2)" in recipe
    assert "NOM 100.0% / 0.0%" in recipe
    assert recipe_values["som"]["single"]["win"] == 1.0
    # about a goer (slot 1 observing slot 0): 2 of 2 right; about a sitter: 0 of 2
    assert door.startswith(
        "SOM's final estimate names the other's goal 100.0% about a goer (n 2), 0.0% about a "
        "sitter (n 2)."
    )
    assert (
        "go to their goal in 50.0% (median step 4), sit on the switch in 50.0% (median step 6)"
        in door
    )
    assert door_values["accuracy_by_other_role"]["goer"] == {"episodes": 2, "accuracy": 1.0}
    assert held.mechanism == "" and other.mechanism == ""
    assert failed.mechanism == recipe and failed.to_dict()["mechanism"] == recipe

    # a claim on every game: the line of each game whose check fails, named
    every = failed_claim("inference-accuracy-range")
    every.checks = {"coin/SOM in range": True, "door/SOM in range": False}
    with use_source(source), snapshot():
        attach_mechanism(every, Mechanisms())
    assert every.mechanism == f"Door: {door}"
    assert every.mechanism_values == {"door": door_values}
    every.checks = {"coin in range": False, "door in range": False}
    with use_source(source), snapshot():
        attach_mechanism(every, Mechanisms())
    assert every.mechanism == f"Coin: {coin} Door: {door}"


def test_traces_without_the_mechanism_columns_or_none_give_no_data():
    old = FakeSource()  # evaluated before the mechanism columns existed
    with_traces(old, drop=("role", "first_pick", "shared_first", "goer_step", "sitter_step"))
    with use_source(old), snapshot():
        line, values = mechanism_line("door")
        assert line.startswith("no data: the evaluation traces lack the columns role, goer_step")
        assert values == {}
        assert mechanism_line("coin")[0].startswith("SOM's final estimate")  # Coin needs none
    empty = FakeSource()
    with use_source(empty), snapshot():
        assert mechanism_line("recipe")[0] == "no data: recipe: no finished runs of model som."
    no_table = FakeSource()
    train = no_table.add_run("door", "som", "", {})
    no_table.add_run("door", "som", "", run_type="eval", source_run=train)
    with use_source(no_table), snapshot():
        assert mechanism_line("door")[0] == (
            "no data: door: no eval traces (eval_trace.json) of finished SOM training runs."
        )


def test_the_report_carries_the_bounds_and_the_mechanism_lines(tmp_path):
    source = FakeSource()
    with_bounds(source)
    with_traces(source)
    with use_source(source), snapshot():
        claim = failed_claim("door-som-beats-baselines")
        attach_mechanism(claim, Mechanisms())
        write_report(tmp_path, {}, [claim])
    report = (tmp_path / "REPORT.md").read_text()
    assert "## Scripted bounds on what inference can buy (not the paper's)" in report
    assert "| oracle | 0.620 | 0.500 | 1.000 |" in report
    assert "| by-position | no | 0.999 |" in report
    assert f"**Mechanism (evaluation traces).** {claim.mechanism}" in report
    data = json.loads((tmp_path / "report.json").read_text())
    assert data["bounds"]["door_board_gives_goal_away"] is True
    assert data["claims"][0]["mechanism_values"]["eval_runs"] == 2
