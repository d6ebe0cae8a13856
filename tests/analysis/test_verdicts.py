"""The verdict layer on hand-made curves: a claim whose deciding curves still move is "not
reached at N episodes", one resting on a single seed is "not evidence", and comparisons are
paired by seed at equal episodes with a t interval over seeds (analysis/claims/base.py,
analysis/stats.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from analysis.claims.base import Claim, derive, rel_margin
from analysis.claims.verdicts import STILL_MOVING, Movement, verdict
from analysis.stats import RunCurve, end_change, end_slope, finals, interval

STEPS = np.arange(1, 51) * 10_000  # 50 points to 500k episodes


def curve(seed: int, slope_per_100k: float, level: float = 10.0, steps=STEPS) -> RunCurve:
    """A straight line ending at ``level``."""
    values = level + slope_per_100k * (steps - steps[-1]) / 100_000
    return RunCurve(f"r{seed}", seed, steps, values.astype(float))


def test_end_slope_and_change_fit_the_last_fifth_of_the_episodes():
    c = curve(0, 2.0)
    assert end_slope(c) == pytest.approx(2.0)
    # 2 per 100k over the last 100k (20% of 500k) is 2.0, against the final value (the mean
    # of the last 10% of points: 9.2, 9.4, 9.6, 9.8, 10.0)
    assert c.final == pytest.approx(9.6)
    assert end_change(c) == pytest.approx(2.0 / 9.6)
    bent = RunCurve("b", 0, STEPS, np.where(STEPS < 400_000, STEPS / 40_000, 10.0))
    assert end_slope(bent) == pytest.approx(0.0, abs=1e-9)  # level over its last 20%
    few = RunCurve("f", 0, np.array([100, 200, 300]), np.array([1.0, 2.0, 3.0]))
    assert math.isnan(end_slope(few)) and math.isnan(end_change(few))


def test_the_interval_is_students_t_over_seeds():
    lo, hi = interval([1.0, 2.0, 3.0])
    half = sps.t.ppf(0.95, 2) * 1.0 / math.sqrt(3)
    assert (lo, hi) == pytest.approx((2 - half, 2 + half))
    assert all(math.isnan(x) for x in interval([1.0]))
    assert interval([1.0, math.nan, 3.0]) == pytest.approx(interval([1.0, 3.0]))


def claim_of(*curves_by_model: list[RunCurve], passes: bool = True) -> Claim:
    c = Claim("x", "A claim.", "How.", checks={"check": passes})
    for i, cs in enumerate(curves_by_model):
        c.add(f"m{i}", finals(cs), "—")
    return c


def test_a_claim_whose_curve_still_climbs_on_every_seed_is_not_reached():
    rising = [curve(s, 1.0 + 0.1 * s) for s in range(3)]  # +10-12% over the last 20%
    level = [curve(s, 0.01 * (s - 1)) for s in range(3)]
    c = claim_of(rising, level, passes=False)
    assert c.movement()["m0"].moving and not c.movement()["m1"].moving
    assert c.verdict == "not reached at 500,000 episodes (fails so far)"
    assert claim_of(level, level, passes=False).verdict == "does not hold"
    assert claim_of(level, level).verdict == "holds"
    assert claim_of(rising, level).verdict == "not reached at 500,000 episodes (holds so far)"


def test_a_change_below_the_tolerance_or_inconsistent_over_seeds_is_level():
    small = [curve(s, STILL_MOVING * 10 * 0.8) for s in range(3)]  # 4% of the final: level
    assert not Movement.of(finals(small)).moving
    # one seed rises fast, the other falls: the mean change's interval holds 0
    mixed = [curve(0, 4.0), curve(1, -3.0)]
    mv = Movement.of(finals(mixed))
    assert abs(mv.mean) > STILL_MOVING and mv.interval[0] < 0 < mv.interval[1]
    assert not mv.moving


def test_one_seed_is_not_evidence_and_a_short_curve_cannot_show_it_is_level():
    one = [curve(0, 0.0)]
    assert claim_of(one).verdict == "not evidence (1 seed; holds so far)"
    assert claim_of(one, passes=False).verdict == "not evidence (1 seed; fails so far)"
    assert claim_of([curve(0, 3.0)]).verdict.startswith("not reached at 500,000")  # 1 seed
    short = [curve(s, 0.0, steps=np.array([1000, 2000, 3000])) for s in range(2)]
    assert claim_of(short).verdict == "not reached at 3,000 episodes (holds so far)"


def test_no_check_is_no_data_whatever_the_curves():
    c = claim_of([curve(s, 5.0) for s in range(3)])
    c.checks = {}
    assert c.verdict.startswith("no data")
    assert verdict({}, ["coin: no runs"]) == "no data (missing: coin: no runs)"


def test_a_claim_that_is_no_learning_curve_is_not_judged_for_movement():
    c = claim_of([curve(s, 5.0) for s in range(3)])
    c.judged = False  # training rates
    assert c.movement() == {} and c.verdict == "holds"


def test_comparisons_pair_seeds_at_the_episodes_both_runs_reached():
    """SOM to 500k against NOM to 250k on seed 0: the seed's margin is read at 250k."""
    som = [curve(0, 2.0, level=12.0), curve(1, 2.0, level=12.0)]
    half = STEPS[STEPS <= 250_000]
    nom = [curve(0, 0.0, level=8.0, steps=half), curve(1, 0.0, level=8.0)]
    d = derive(rel_margin, finals(som), finals(nom))
    # seed 0: SOM's final over its points up to 250k (the last 10% of those 25: 230k-250k)
    som_250k = 12.0 + 2.0 * (np.array([230_000, 240_000, 250_000]) - 500_000) / 100_000
    assert d.per_seed[0] == pytest.approx(rel_margin(som_250k.mean(), 8.0))
    # seed 1: both to 500k, the last 5 points of each
    som_end = 12.0 + 2.0 * (STEPS[-5:] - 500_000) / 100_000
    assert d.per_seed[1] == pytest.approx(rel_margin(som_end.mean(), 8.0))
    lo, hi = d.interval
    assert lo < np.mean(list(d.per_seed.values())) < hi
    assert d.to_dict()["interval"] == [lo, hi]


def test_every_claim_that_does_not_hold_says_its_most_likely_cause():
    from analysis.claims.why import CAUSES, explain

    moving = claim_of([curve(s, 1.0 + 0.1 * s) for s in range(3)], passes=False)
    explain(moving)
    assert moving.why == "the budget: m0 still moves over the last 20% of training."
    level = [curve(s, 0.0) for s in range(3)]
    door = claim_of(level, passes=False)
    door.id = "door-som-beats-baselines"
    explain(door)
    assert door.why.startswith("the game's structure: the board gives the other's goal away")
    # without the bounds' runs, the cause alone (tests/analysis/test_bounds_and_traces.py
    # gives the lines that read them)
    assert door.why.split(": ", 1)[1].startswith(CAUSES[door.id][1])
    unknown = claim_of(level, passes=False)
    explain(unknown)
    assert unknown.why == "not measured yet."
    held = claim_of(level)
    explain(held)
    assert held.why == ""
    spread = claim_of(level)
    spread.unsettled = {"SOM clearly > NOM": "[0.08, 0.18] holds 0.15"}
    explain(spread)
    assert spread.verdict.startswith("not evidence (3 seeds")
    assert spread.why == (
        "the seeds' spread: SOM clearly > NOM: [0.08, 0.18] holds 0.15, so the seeds read "
        "both ways; more seeds decide it."
    )
    one_seed = claim_of([curve(0, 0.0)], passes=False)
    explain(one_seed)
    assert one_seed.why == "the seeds' spread: one seed, so no interval over seeds."
    nothing = claim_of(level, passes=False)
    nothing.id, nothing.checks = "recipe-som-wins", {}  # a cause in CAUSES, but no runs
    explain(nothing)
    assert nothing.verdict.startswith("no data") and nothing.why == ""


def _margin_over_seeds(som_levels: list[float], nom_level: float = 10.0):
    som = [curve(s, 0.0, level=v) for s, v in enumerate(som_levels)]
    nom = [curve(s, 0.0, level=nom_level) for s in range(len(som_levels))]
    return derive(rel_margin, finals(som), finals(nom))


def test_a_comparison_whose_interval_holds_its_threshold_is_not_evidence():
    """SOM 13.6% above NOM on average, one seed at 9%, one at 18%: the 90% interval over the
    two seeds holds the 15% of "clearly", so the seeds read both ways and the claim is
    neither held nor refuted; with the seeds close together it is decided by its mean."""
    spread = _margin_over_seeds([11.0, 12.2])  # margins 9.1% and 18.0%
    c = Claim("x", "SOM clearly above NOM", "margin >= 15%")
    c.add("margin over nom", spread, "≥ 15%", "%")
    c.compare("SOM clearly > NOM", spread, 0.15)
    assert c.checks == {"SOM clearly > NOM": False}
    assert "SOM clearly > NOM" in c.unsettled
    assert c.verdict.startswith("not evidence (2 seeds: SOM clearly > NOM, its 90% interval")
    assert c.verdict.endswith("fails so far)")
    assert c.to_dict()["unsettled"] == c.unsettled

    close = _margin_over_seeds([11.0, 11.1])  # 9.1% and 9.9%: clear of 15%
    c = Claim("x", "SOM clearly above NOM", "margin >= 15%")
    c.add("margin over nom", close, "≥ 15%", "%")
    c.compare("SOM clearly > NOM", close, 0.15)
    assert not c.unsettled and c.verdict == "does not hold"
    c = Claim("x", "about as many", "|x - y| / larger < 15%")
    c.add("|x - y| / larger", close, "< 15%", "%")
    c.compare("x ≈ y", close, 0.15, above=False)
    assert c.checks == {"x ≈ y": True} and c.verdict == "holds"


def test_a_range_whose_interval_holds_an_end_of_it_is_not_evidence():
    """The paper's "about 75%" is checked on the mean in [70%, 80%]; where the t interval over
    seeds holds an end of that range, the seeds read both ways (as for a comparison)."""
    straddles = finals([curve(s, 0.0, level=v) for s, v in enumerate([0.775, 0.842, 0.790])])
    c = Claim("x", "about 75%", "in [70%, 80%]")
    c.add("acc", straddles, "∼75%", "%")
    c.within("≈ 75%", straddles, 0.75, 0.75)
    assert c.checks == {"≈ 75%": False}  # the mean, 80.2%, is above 80%
    lo, hi = straddles.interval
    assert c.unsettled == {"≈ 75%": f"[{lo:.3g}, {hi:.3g}] over 3 seeds holds 0.8"}
    assert lo < 0.8 < hi
    assert c.verdict.startswith("not evidence (3 seeds: ≈ 75%") and "fails so far" in c.verdict

    tight = finals([curve(s, 0.0, level=v) for s, v in enumerate([0.84, 0.85, 0.86])])
    c = Claim("x", "about 75%", "in [70%, 80%]")
    c.add("acc", tight, "∼75%", "%")
    c.within("≈ 75%", tight, 0.75, 0.75)
    assert not c.unsettled and c.verdict == "does not hold"
    inside = finals([curve(s, 0.0, level=v) for s, v in enumerate([0.74, 0.75, 0.76])])
    c = Claim("x", "about 75%", "in [70%, 80%]")
    c.add("acc", inside, "∼75%", "%")
    c.within("≈ 75%", inside, 0.75, 0.75)
    assert c.checks == {"≈ 75%": True} and c.verdict == "holds"

    # two unsettled checks, the passing one first: the verdict names the failing one
    both = Claim("x", "in range in every game", "in [55%, 85%]")
    both.add("coin/acc", straddles, "∼60–80%", "%")
    both.within(
        "coin/acc in range",
        finals([curve(s, 0.0, level=v) for s, v in enumerate([0.80, 0.84, 0.88])]),
        0.60,
        0.80,
    )
    both.within(
        "door/acc in range",
        finals([curve(s, 0.0, level=v) for s, v in enumerate([0.10, 0.60])]),
        0.60,
        0.80,
    )
    assert list(both.unsettled) == ["coin/acc in range", "door/acc in range"]
    assert both.checks == {"coin/acc in range": True, "door/acc in range": False}
    assert both.verdict.startswith("not evidence (3 seeds: door/acc in range, its 90% interval")


def explained(claim_id: str, checks: dict[str, bool]) -> Claim:
    """A claim on level curves of three seeds with these checks, its cause explained."""
    from analysis.claims.why import explain

    claim = claim_of([curve(s, 0.0) for s in range(3)], passes=False)
    claim.id, claim.checks = claim_id, checks
    explain(claim)
    return claim


def test_an_inference_accuracy_claim_that_fails_on_door_names_door_s_cause():
    from analysis.claims.why import explain

    door = explained(
        "inference-accuracy-range", {"coin/SOM in range": True, "door/SOM in range": False}
    )
    assert door.why.startswith("the game's structure: On Door the accuracy counts the estimates")
    assert "a switch-sitter moves on its belief about the goer's goal" in door.why
    both = explained(
        "inference-inferred-fraction", {"recipe in range": False, "door in range": False}
    )
    assert both.why.startswith("the game's structure: On Door")
    assert both.why.endswith("; on Recipe, not measured yet.")
    recipe = explained("inference-accuracy-range", {"recipe/som-vs-nom/SOM in range": False})
    assert recipe.why == "not measured yet."
    level = [curve(s, 0.0) for s in range(3)]
    spread = claim_of(level)
    spread.unsettled = {"a": "[0, 1] holds 0.5", "b": "[0, 1] holds 0.5"}
    explain(spread)
    assert spread.why.startswith("the seeds' spread: a: [0, 1] holds 0.5; b: [0, 1] holds 0.5,")


def test_a_check_that_fails_clear_of_its_threshold_decides_beside_an_unsettled_one():
    """A claim on every game that fails on one game clear of its range does not hold,
    whatever another game's unsettled check says."""
    wide = finals([curve(s, 0.0, level=v) for s, v in enumerate([0.80, 0.84, 0.88])])
    low = finals([curve(s, 0.0, level=v) for s, v in enumerate([0.21, 0.36, 0.24, 0.28])])
    c = Claim("x", "in range in every game", "in [55%, 85%]")
    c.add("coin/acc", wide, "∼60–80%", "%")
    c.add("door/acc", low, "∼60–80%", "%")
    c.within("coin/acc in range", wide, 0.60, 0.80)
    c.within("door/acc in range", low, 0.60, 0.80)
    assert list(c.unsettled) == ["coin/acc in range"] and not c.checks["door/acc in range"]
    assert c.verdict == "does not hold"


def test_a_check_on_one_seed_does_not_decide_a_claim_of_several():
    """SOM against NOM on three seeds, against IPP on one: IPP's failing check has no
    interval, so it leaves the claim open, and NOM's unsettled check names it."""
    from analysis.claims.why import explain

    som = [curve(s, 0.0, level=v) for s, v in enumerate([11.0, 12.2, 11.6])]  # 9%, 18%, 14%
    nom = [curve(s, 0.0, level=10.0) for s in range(3)]
    ipp = [curve(0, 0.0, level=10.5)]
    c = Claim("x", "SOM clearly above the baselines", "margin >= 15%")
    c.add("som", finals(som), "—")
    over_nom, over_ipp = (
        derive(rel_margin, finals(som), finals(nom)),
        derive(rel_margin, finals(som), finals(ipp)),
    )
    c.compare("SOM clearly > NOM", over_nom, 0.15)
    c.compare("SOM clearly > IPP", over_ipp, 0.15)
    assert c.thin == {"SOM clearly > IPP"} and not c.checks["SOM clearly > IPP"]
    assert c.verdict.startswith("not evidence (3 seeds: SOM clearly > NOM, its 90% interval")
    alone = Claim("x", "SOM clearly above IPP", "margin >= 15%")
    alone.add("som", finals(som), "—")
    alone.compare("SOM clearly > IPP", over_ipp, 0.15)
    assert alone.verdict == "not evidence (3 seeds: SOM clearly > IPP on 1 seed; fails so far)"
    explain(alone)
    assert (
        alone.why == "the seeds' spread: SOM clearly > IPP on one seed, so no interval over seeds."
    )


def test_a_run_logged_sparsely_is_fitted_on_its_last_three_points_within_its_second_half():
    """Recipe's main phase: 50,176 episodes logged every 10,240 has 2 points in its last
    20%; the slope comes from its last 3 points (from 30,720), which lie in its second half.
    A curve whose last 3 points reach back past its half cannot show its end."""
    steps = np.array([10_240, 20_480, 30_720, 40_960, 50_176])
    falling = RunCurve("r", 0, steps, np.array([0.54, 0.52, 0.50, 0.48, 0.46]))
    assert end_slope(falling) == pytest.approx(
        np.polyfit(steps[2:], falling.values[2:], 1)[0] * 1e5
    )
    assert end_change(falling) == pytest.approx(end_slope(falling) * 0.2 * 50_176 / 1e5 / 0.46)
    half = RunCurve("h", 0, np.array([10, 20, 30, 40]), np.array([1.0, 2.0, 3.0, 4.0]))
    assert end_slope(half) == pytest.approx(1e4)  # its last 3 start at 20: half of 40 counts
    early = RunCurve("e", 0, np.array([10, 15, 20, 40]), np.array([1.0, 2.0, 3.0, 4.0]))
    assert math.isnan(end_slope(early))  # its last 3 points start at 15, before half of 40
    assert math.isnan(end_slope(RunCurve("t", 0, steps[-2:], np.array([1.0, 2.0]))))


def beats(som_slope: float, nom_slope: float, som_level: float, nom_level: float = 10.0) -> Claim:
    """SOM above NOM (margin > 0) on three seeds, each curve moving at its slope."""
    som = finals([curve(s, som_slope, level=som_level + 0.2 * s) for s in range(3)])
    nom = finals([curve(s, nom_slope, level=nom_level + 0.2 * s) for s in range(3)])
    c = Claim("x", "SOM beats NOM", "margin > 0")
    c.add("som", som, "—")
    c.add("nom", nom, "—")
    c.compare("SOM > NOM", derive(rel_margin, som, nom), 0.0)
    return c


def test_a_curve_moving_away_from_every_flip_does_not_keep_the_claim_open():
    """SOM above NOM and still rising: the margin only grows, so the claim is decided;
    NOM rising toward SOM could still flip it. A failing claim whose failing side keeps
    running away is decided too; one whose curve climbs back toward the threshold is not."""
    ahead = beats(2.0, 0.0, som_level=14.0)  # SOM +14% over its last 20%, away from a flip
    assert ahead.movement()["som"].moving and ahead.movement()["som"].away
    assert ahead.verdict == "holds"
    assert ahead.movement()["som"].to_dict()["away"] is True
    caught = beats(0.0, 2.0, som_level=14.0)  # NOM rising toward SOM
    assert caught.movement()["nom"].moving and not caught.movement()["nom"].away
    assert caught.verdict == "not reached at 500,000 episodes (holds so far)"
    behind = beats(0.0, 2.0, som_level=6.0)  # NOM above SOM and pulling away
    assert behind.movement()["nom"].away and behind.verdict == "does not hold"
    back = beats(2.0, 0.0, som_level=6.0)  # SOM below NOM, climbing back
    assert not back.movement()["som"].away
    assert back.verdict == "not reached at 500,000 episodes (fails so far)"


def test_a_range_check_counts_any_movement_inside_it_and_only_a_return_outside():
    rising = finals([curve(s, 0.05, level=0.5 + 0.01 * s) for s in range(3)])  # +~10%
    below = Claim("x", "about 75%", "in [70%, 80%]")
    below.add("acc", rising, "75%", "%")
    below.within("acc ≈ 75%", rising, 0.75, 0.75)
    assert below.verdict.startswith("not reached")  # climbing toward the range
    falling = finals([curve(s, -0.05, level=0.5 + 0.01 * s) for s in range(3)])
    away = Claim("x", "about 75%", "in [70%, 80%]")
    away.add("acc", falling, "75%", "%")
    away.within("acc ≈ 75%", falling, 0.75, 0.75)
    assert away.movement()["acc"].away and away.verdict == "does not hold"
    inside = Claim("x", "about 50%", "in [45%, 55%]")
    inside.add("acc", rising, "50%", "%")
    inside.within("acc ≈ 50%", rising, 0.50, 0.50)
    assert inside.verdict.startswith("not reached")  # rising toward 55% from inside


def test_a_claim_with_a_check_of_unstated_bounds_keeps_every_movement():
    """Where some check records no :class:`Bounds`, a moving curve may decide it in a way
    the claim cannot see: every movement keeps the claim open, as before."""
    c = beats(2.0, 0.0, som_level=14.0)
    c.checks["SOM separates Other from Neither"] = True  # made without bounds
    assert not c.movement()["som"].away
    assert c.verdict == "not reached at 500,000 episodes (holds so far)"


def test_bounds_move_a_difference_of_two_quantities_the_way_its_inputs_move():
    from analysis.claims.base import Bounds, minus

    door = finals([curve(s, 0.0, level=0.3) for s in range(2)])
    coin = finals([curve(s, 0.0, level=0.6) for s in range(2)])
    b = Bounds((door, coin), minus, hi=0.0)  # "Door < Coin" holds at 0.3 − 0.6
    assert b.number() == pytest.approx(-0.3)
    assert b.number(door, 0.1) == pytest.approx(-0.2)
    assert b.toward_flip(True, door, +0.1) and not b.toward_flip(True, door, -0.1)
    assert b.toward_flip(True, coin, -0.1) and not b.toward_flip(True, coin, +0.1)
    margin = derive(rel_margin, door, coin)
    m = Bounds((margin,), lambda x: x, lo=0.0)  # fails: door is below coin
    assert m.toward_flip(False, door, +0.1) and not m.toward_flip(False, coin, +0.1)
    assert not m.uses(finals([curve(0, 0.0)]))  # another quantity moves nothing


def test_a_range_failed_above_is_left_behind_by_rising_and_approached_by_falling():
    from analysis.claims.base import Bounds

    acc = finals([curve(s, 0.0, level=0.9) for s in range(2)])
    b = Bounds((acc,), lambda x: x, lo=0.55, hi=0.85)  # fails: 90% is above the range
    assert b.toward_flip(False, acc, -0.05) and not b.toward_flip(False, acc, +0.05)
    assert b.toward_flip(False, acc, math.nan)  # a change that cannot be fitted: toward


def test_about_as_many_counts_a_curve_that_would_cross_the_other_and_leave_the_band():
    """Other rising toward a level Self: |Other − Self| shrinks now, but the check is on
    the signed margin inside ±15%, and Other rising through Self would leave it: the claim
    stays open (an absolute difference, moving one step, would read "away")."""
    from analysis.claims.coin import _about_as_many

    counts = {
        "other": finals([curve(s, 1.6, level=9.2 + 0.1 * s) for s in range(3)]),  # +~18%
        "self": finals([curve(s, 0.0, level=10.0 + 0.1 * s) for s in range(3)]),
    }
    c = Claim("x", "Other about as many as Self", "|Other − Self| < 15%")
    for k, v in counts.items():
        c.add(k, v, "—")
    _about_as_many(c, "tog", counts, ("other", "self"), "0", "Other ≈ Self")
    assert c.checks["Other ≈ Self"] and c.movement()["other"].moving
    assert not c.movement()["other"].away
    assert c.verdict == "not reached at 500,000 episodes (holds so far)"


def test_a_check_on_a_value_the_bounds_cannot_follow_keeps_every_movement():
    from analysis.claims.base import Derived

    c = beats(2.0, 0.0, som_level=14.0)
    spread = Derived(0.3, [0, 1, 2], [500_000] * 3)  # computed without derive(): no inputs
    c.check("spread > 0.1", True, (spread,), lo=0.1)
    assert not c.movement()["som"].away and c.verdict.startswith("not reached")
