"""The claims of issue #16 (items 3 and 4), each on a small real MLflow store: a case where the
claim holds and one where the data make it fail, so that no check passes whatever the data.

Runs are logged as training logs them (``TrainingRun``; one ``log_batch`` per run, in tmpfs
where there is one); a later run of the same model, seed and inference steps replaces the
earlier one, which is how a test flips the data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from analysis import claims as groups
from analysis import report
from analysis.claims import ABLATION, Claim, Derived, Measurements, measure_claims
from analysis.claims.base import derive, rel_margin
from analysis.claims.verdicts import verdict
from analysis.report import write_report
from analysis.runs import MAIN_NUM_STEPS, MODELS, snapshot
from analysis.stats import Final
from tests.analysis.test_figures import (  # noqa: F401  (template_db is a fixture)
    STEP,
    Logged,
    _fresh_store,
    log_eval,
    log_run,
    template_db,
    wall_s,
)

BASELINES = ("nom", "ipp", "spp")


@pytest.fixture
def runs(tmp_path_factory: pytest.TempPathFactory, template_db: Path):  # noqa: F811
    """A fresh store (in memory where possible) and a logger of runs into it."""
    with _fresh_store(tmp_path_factory, "claims", template_db):
        yield Logger(Logged(batched=True))


class Logger:
    """Logs a run with constant or given curves: ``log("coin", "som", 0, reward=[...])``."""

    def __init__(self, logged: Logged) -> None:
        self.logged = logged
        self.count = 0

    def log(
        self,
        game: str,
        model: str,
        seed: int = 0,
        opponent: str = "",
        num_steps: int = 0,
        tags: dict[str, str] | None = None,
        points: int = 3,
        **curves: float | list[float],
    ) -> str:
        keys = {k: k.replace("__", "/") for k in curves}
        full = {
            keys[k]: list(v) if isinstance(v, list) else [float(v)] * points
            for k, v in curves.items()
        }
        self.count += 1
        label = f"{self.count}"
        return log_run(self.logged, label, game, model, seed, full, opponent, num_steps, tags)


def checks_verdict(c: Claim) -> str:
    """The verdict of a claim's checks alone (before the movement of its curves and its seed
    count, which tests/analysis/test_verdicts.py covers): these tests log one seed of short,
    flat curves."""
    return verdict(c.checks, c.missing)


def claims_of(group=None, ablation: str | None = None) -> dict[str, Claim]:
    """The claims measured now: every claim (with the ablation's notes), or one group's."""
    if group is None:
        return {c.id: c for c in measure_claims()}
    with snapshot():
        return {c.id: c for c in group(Measurements(ablation))}


NINF = {"somlab.sweep": "ninf"}


# --------------------------------------------------------------------------- Coin


def test_som_collects_fewer_other_than_self_and_baselines_more_self_than_other(runs):
    runs.log("coin", "som", coin__self=2.0, coin__other=1.4, coin__neither=0.6)
    for b in BASELINES:
        runs.log("coin", b, coin__self=2.0, coin__other=0.7, coin__neither=0.68)
    claims = claims_of(groups.coin_claims)
    som, base = claims["coin-som-other-neither"], claims["coin-baselines-other-neither"]
    assert checks_verdict(som) == "holds" and checks_verdict(base) == "holds"
    assert som.values["som/(Self − Other) / larger"].value == pytest.approx(0.6 / 2.0)
    assert base.values["nom/(Self − Other) / larger"].value == pytest.approx(1.3 / 2.0)

    # SOM picks up about as many Other as Self (TOG's strategy); NOM hardly prefers Self
    runs.log("coin", "som", coin__self=2.0, coin__other=1.9, coin__neither=0.6)
    runs.log("coin", "nom", coin__self=0.75, coin__other=0.7, coin__neither=0.68)
    claims = claims_of(groups.coin_claims)
    som, base = claims["coin-som-other-neither"], claims["coin-baselines-other-neither"]
    assert som.checks == {"Other clearly > Neither": True, "Other clearly < Self": False}
    assert checks_verdict(som) == "does not hold"
    assert base.checks["NOM: Self clearly > Other"] is False
    assert base.checks["IPP: Self clearly > Other"] is True
    assert checks_verdict(base) == "does not hold"


def test_prediction_accuracy_of_ipp_and_spp_is_about_half(runs):
    for model in ("ipp", "spp"):
        for seed in (0, 1):
            runs.log("coin", model, seed, pred__action_acc=0.48 + 0.04 * seed)
    c = claims_of(groups.coin_claims)["coin-prediction-accuracy"]
    assert checks_verdict(c) == "holds"
    assert c.values["spp/action prediction accuracy"].mean == pytest.approx(0.50)
    assert c.values["spp/action prediction accuracy"].std == pytest.approx(0.04 / np.sqrt(2))

    runs.log("coin", "spp", 1, pred__action_acc=0.9)  # seed 1 again: SPP predicts too well
    c = claims_of(groups.coin_claims)["coin-prediction-accuracy"]
    assert c.checks == {"IPP ≈ 50%": True, "SPP ≈ 50%": False}
    assert checks_verdict(c) == "does not hold"


def som_coin(runs: Logger, seed: int, acc: list[float], other: list[float]) -> None:
    n = len(acc)
    runs.log(
        "coin", "som", seed, tags=NINF, som__inference_acc=acc, coin__other=other,
        coin__neither=[0.6] * n,
    )  # fmt: skip


def test_accuracy_levels_when_other_coins_part_from_neither(runs):
    rising = [0.40, 0.47, 0.54, 0.61, 0.68] + [0.76] * 6  # at its level from episode 6000
    for seed in (0, 1):
        som_coin(runs, seed, rising, [0.62] * 5 + [1.4] * 6)  # clearly > 0.6 from 6000
    c = claims_of(groups.coin_claims)["coin-accuracy-with-separation"]
    assert checks_verdict(c) == "holds", c.checks
    assert c.values["som/episode accuracy levels"].value == 6 * STEP
    assert c.values["som/episode Other separates from Neither"].value == 6 * STEP
    assert c.values["som/episode accuracy levels"].per_seed == {0: 6 * STEP, 1: 6 * STEP}

    # Other parts from Neither at once, while the accuracy still climbs to the end
    slow = [0.30 + 0.045 * k for k in range(11)]
    for seed in (0, 1):
        som_coin(runs, seed, slow, [1.4] * 11)
    c = claims_of(groups.coin_claims)["coin-accuracy-with-separation"]
    assert c.values["som/episode Other separates from Neither"].value == STEP
    assert c.values["som/episode accuracy levels"].value == 10 * STEP
    assert c.checks == {"SOM separates Other from Neither": True, "the two coincide": False}
    assert checks_verdict(c) == "does not hold"

    # SOM never separates: Other stays about as many as Neither
    for seed in (0, 1):
        som_coin(runs, seed, rising, [0.65] * 11)
    c = claims_of(groups.coin_claims)["coin-accuracy-with-separation"]
    assert c.checks == {"SOM separates Other from Neither": False}
    assert checks_verdict(c) == "does not hold"


# --------------------------------------------------------------------------- Recipe


def test_pretraining_crafts_at_least_about_ninety_percent(runs):
    for model in MODELS:
        runs.log("recipe", model, pretrain__recipe__win=0.92, pretrain__recipe__win_opponent=0.88)
    c = claims_of(groups.recipe_claims)["recipe-pretrain-crafting"]
    assert checks_verdict(c) == "holds"
    assert c.values["nom-vs-nom/pre-training crafting"].mean == pytest.approx(0.90)

    # crafting more often than the paper's agents is learning the simpler task too
    runs.log("recipe", "tog", pretrain__recipe__win=0.99, pretrain__recipe__win_opponent=0.98)
    c = claims_of(groups.recipe_claims)["recipe-pretrain-crafting"]
    assert c.checks["TOG ≥ 85%"] is True and checks_verdict(c) == "holds"

    runs.log("recipe", "ipp", pretrain__recipe__win=0.5, pretrain__recipe__win_opponent=0.6)
    c = claims_of(groups.recipe_claims)["recipe-pretrain-crafting"]
    assert c.checks["IPP ≥ 85%"] is False and c.checks["NOM ≥ 85%"] is True
    assert checks_verdict(c) == "does not hold"


def test_baselines_win_fifteen_to_twenty_percent_against_som(runs):
    for b in BASELINES:
        runs.log("recipe", "som", opponent=b, recipe__win=0.78, recipe__win_opponent=0.18)
    claims = claims_of(groups.recipe_claims)
    assert checks_verdict(claims["recipe-baselines-win-little"]) == "holds"
    assert checks_verdict(claims["recipe-som-wins"]) == "holds"
    assert claims["recipe-baselines-win-little"].values["som-vs-spp/spp"].mean == 0.18

    # IPP in slot 0 now (a later run of the pairing in the other slot order is pooled)
    runs.log("recipe", "ipp", 1, opponent="som", recipe__win=0.45, recipe__win_opponent=0.5)
    claims = claims_of(groups.recipe_claims)
    c = claims["recipe-baselines-win-little"]
    assert c.values["som-vs-ipp/ipp"].mean == pytest.approx((0.18 + 0.45) / 2)
    assert c.checks["IPP vs SOM in range"] is False
    assert checks_verdict(c) == "does not hold"


# --------------------------------------------------------------------------- Door


def margins_store(runs: Logger, door: dict[str, float], coin_spp: float = 9.0) -> None:
    for model, reward in {"som": 12.0, "ipp": 8.5, "spp": coin_spp}.items():
        runs.log("coin", model, train__reward=reward)
    for b in ("ipp", "spp"):
        runs.log("recipe", "som", opponent=b, recipe__win=0.77, recipe__win_opponent=0.2)
    for model, success in door.items():
        runs.log("door", model, door__success=success)


def test_door_margin_is_smaller_than_in_coin_and_recipe_and_slight_over_spp(runs):
    # NOM beats IPP and SPP on Door: no matter, the comparison is across games
    margins_store(runs, {"som": 0.8, "ipp": 0.7, "spp": 0.72, "nom": 0.79})
    c = claims_of(groups.door_claims)["door-smaller-margin"]
    assert checks_verdict(c) == "holds", c.checks
    assert c.values["door/margin over spp"].value == pytest.approx((0.8 - 0.72) / 0.8)
    assert c.values["coin/margin over ipp"].value == pytest.approx((12 - 8.5) / 12)
    assert c.values["recipe/margin over spp"].value == pytest.approx((0.77 - 0.2) / 0.77)

    runs.log("door", "ipp", door__success=0.2)  # Door's margin over IPP the largest of all
    c = claims_of(groups.door_claims)["door-smaller-margin"]
    assert c.checks["margin over IPP: Door < Coin"] is False
    assert c.checks["margin over IPP: Door < Recipe"] is False
    assert c.checks["Door: SOM beats SPP only slightly"] is True
    assert checks_verdict(c) == "does not hold"

    # IPP as before; SOM's Door margin over SPP below Coin's (now 0.5) but not slight
    runs.log("door", "ipp", door__success=0.7)
    runs.log("door", "spp", door__success=0.6)
    runs.log("coin", "spp", train__reward=6.0)
    c = claims_of(groups.door_claims)["door-smaller-margin"]
    assert c.values["door/margin over spp"].value == pytest.approx(0.25)
    assert c.checks["margin over SPP: Door < Coin"] is True  # Coin's is 0.5
    assert c.checks["Door: SOM beats SPP only slightly"] is False
    assert checks_verdict(c) == "does not hold"


# --------------------------------------------------------------------------- inference


def test_door_accuracy_spreads_most_over_seeds(runs):
    runs.log("coin", "som", 0, som__inference_acc=0.75)
    runs.log("coin", "som", 1, som__inference_acc=0.77)
    runs.log("recipe", "som", 0, opponent="nom", som__inference_acc=0.70)
    runs.log("recipe", "som", 1, opponent="nom", som__inference_acc=0.72)
    runs.log("recipe", "som", 0, opponent="spp", som__inference_acc=0.1)  # 1 seed: left out
    runs.log("door", "som", 0, som__inference_acc=[0.2, 0.4, 0.6])
    runs.log("door", "som", 1, som__inference_acc=[0.5, 0.7, 0.8])
    c = claims_of(groups.inference_claims)["inference-door-spread"]
    assert checks_verdict(c) == "holds", (c.checks, c.missing)
    spread = np.mean(np.std([[0.2, 0.4, 0.6], [0.5, 0.7, 0.8]], axis=0, ddof=1))
    assert c.values["door/SOM/spread"].value == pytest.approx(spread)
    assert c.values["coin/SOM/spread"].value == pytest.approx(0.02 / np.sqrt(2))
    assert set(c.checks) == {"Door > coin/SOM", "Door > recipe/SOM vs NOM"}
    assert c.notes == ["recipe/SOM vs SPP left out: 1 seed (a spread needs 2)."]

    runs.log("door", "som", 1, som__inference_acc=[0.2, 0.4, 0.605])  # the seeds agree
    c = claims_of(groups.inference_claims)["inference-door-spread"]
    assert c.checks == {"Door > coin/SOM": False, "Door > recipe/SOM vs NOM": False}
    assert checks_verdict(c) == "does not hold"


def test_goals_are_inferred_in_seventy_to_eighty_percent_of_eval_episodes(runs):
    sources = {
        "coin": runs.log("coin", "som", som__inference_acc=0.7),
        "recipe": runs.log("recipe", "som", opponent="nom", som__inference_acc=0.7),
        "door": runs.log("door", "som", som__inference_acc=0.7),
    }
    for game, source in sources.items():
        log_eval(runs.logged, game, source, game, [1, 2, 3, -1] * 5)  # 15 of 20: 75%
    c = claims_of(groups.inference_claims)["inference-inferred-fraction"]
    assert checks_verdict(c) == "holds"
    assert c.values["coin/inferred"].value == pytest.approx(0.75)
    assert c.values["coin/inferred"].detail["total"] == 20

    # a second evaluation of the Coin run, pooled with the first, where few goals are inferred
    log_eval(runs.logged, "coin-2", sources["coin"], "coin", [-1, -1, -1, 2] * 5)
    c = claims_of(groups.inference_claims)["inference-inferred-fraction"]
    assert c.values["coin/inferred"].value == pytest.approx(20 / 40)
    assert c.checks == {"coin in range": False, "recipe in range": True, "door in range": True}
    assert checks_verdict(c) == "does not hold"


# --------------------------------------------------------------------------- inference steps


def sweep_store(runs: Logger, coin: dict[int, float], acc: float = 0.6, all_games=True) -> None:
    """The sweep (1, 5, 10, 20 steps) of Coin (rewards given) and of the other games."""
    for n, reward in coin.items():
        steps = 0 if n == MAIN_NUM_STEPS["coin"] else n
        runs.log(
            "coin", "som", num_steps=steps, tags=NINF, train__reward=reward,
            som__inference_acc=acc + n / 100,
        )  # fmt: skip
    for n in (1, 5, 10, 20) if all_games else ():
        steps = 0 if n == MAIN_NUM_STEPS["recipe"] else n
        runs.log(
            "recipe", "som", opponent="nom", num_steps=steps, tags=NINF,
            recipe__win=0.5 + n / 100, recipe__win_opponent=0.3, som__inference_acc=acc + n / 100,
        )  # fmt: skip
        steps = 0 if n == MAIN_NUM_STEPS["door"] else n
        runs.log(
            "door", "som", num_steps=steps, tags=NINF, door__success=0.5 + n / 100,
            som__inference_acc=acc + n / 100,
        )  # fmt: skip


def test_inference_steps_gain_the_papers_six_point_nine_and_under_point_45_percent(runs):
    sweep_store(runs, {1: 10.0, 5: 10.69, 10: 12.0, 20: 12.04}, all_games=False)
    c = claims_of(groups.ninf_claims)["ninf-threshold"]
    assert checks_verdict(c) == "holds", c.checks
    assert c.values["coin/gain/1-5"].value == pytest.approx(0.069)
    assert c.values["coin/gain/10-20"].value == pytest.approx(0.04 / 12)

    # +1.7% from 10 to 20: below a quarter of 6.9% (the old check), above the paper's 0.45%
    runs.log("coin", "som", num_steps=20, tags=NINF, train__reward=12.2, som__inference_acc=0.8)
    c = claims_of(groups.ninf_claims)["ninf-threshold"]
    assert c.checks == {"Coin: gain 1→5 ≈ 6.9%": True, "Coin: gain 10→20 < 0.45%": False}
    assert checks_verdict(c) == "does not hold"

    # 10→20 as before; +20% from 1 to 5: the right sign, not the paper's size
    runs.log("coin", "som", num_steps=20, tags=NINF, train__reward=12.04, som__inference_acc=0.8)
    runs.log("coin", "som", num_steps=5, tags=NINF, train__reward=12.0, som__inference_acc=0.7)
    c = claims_of(groups.ninf_claims)["ninf-threshold"]
    assert c.checks == {"Coin: gain 1→5 ≈ 6.9%": False, "Coin: gain 10→20 < 0.45%": True}
    assert checks_verdict(c) == "does not hold"


def test_a_sweep_point_of_the_main_runs_is_read_at_the_sweeps_budget(runs):
    """The main runs (10 steps on Coin) train longer than the sweep's own points (overnight:
    3M against 1.3M): read at their end they would pass their later gains off as the effect
    of the steps; every point is read at the shortest run's episodes."""
    for n, reward in ((1, 10.0), (5, 10.69), (20, 12.04)):
        runs.log("coin", "som", num_steps=n, tags=NINF, train__reward=reward,
                 som__inference_acc=0.6)  # fmt: skip
    runs.log(
        "coin", "som", tags=NINF, points=6, train__reward=[12.0] * 3 + [30.0] * 3,
        som__inference_acc=[0.6] * 3 + [0.9] * 3,
    )  # fmt: skip
    c = claims_of(groups.ninf_claims)["ninf-threshold"]
    ten = c.values["coin/score/10"]
    assert ten.mean == pytest.approx(12.0)  # not 30: its points after 3 * STEP are left out
    assert ten.episodes == [3 * STEP]
    assert c.values["coin/gain/10-20"].value == pytest.approx(0.04 / 12)
    assert checks_verdict(c) == "holds", c.checks
    acc = claims_of(groups.ninf_claims)["ninf-accuracy-rises"]
    assert acc.values["coin/accuracy/10"].mean == pytest.approx(0.6)


def test_score_and_accuracy_rise_with_the_inference_steps(runs):
    sweep_store(runs, {1: 10.0, 5: 10.69, 10: 12.0, 20: 12.04})
    claims = claims_of(groups.ninf_claims)
    assert checks_verdict(claims["ninf-score-rises"]) == "holds"
    assert checks_verdict(claims["ninf-accuracy-rises"]) == "holds"
    assert claims["ninf-accuracy-rises"].values["door/accuracy/20"].mean == pytest.approx(0.8)

    # Door's accuracy at 20 steps below that at 1; Recipe's win falls at 10 and 20 steps
    runs.log("door", "som", num_steps=20, tags=NINF, door__success=0.7, som__inference_acc=0.55)
    for n, win in ((10, 0.45), (20, 0.4)):
        runs.log(
            "recipe", "som", opponent="nom", num_steps=n, tags=NINF, recipe__win=win,
            recipe__win_opponent=0.3, som__inference_acc=0.8,
        )  # fmt: skip
    claims = claims_of(groups.ninf_claims)
    acc, score = claims["ninf-accuracy-rises"], claims["ninf-score-rises"]
    assert acc.checks["door: most steps > fewest"] is False
    assert acc.checks["coin: most steps > fewest"] is True
    assert checks_verdict(acc) == "does not hold"
    assert score.checks["recipe/SOM vs NOM: most steps > fewest"] is False
    assert score.checks["recipe/SOM vs NOM: mostly rising"] is False
    assert score.checks["door: most steps > fewest"] is True
    assert checks_verdict(score) == "does not hold"


# --------------------------------------------------------------------------- training time


def test_som_trains_slower_than_the_baselines(runs):
    for game in ("coin", "recipe", "door"):
        for model in ("som", *BASELINES):
            runs.log(game, model, perf__wall_s=wall_s(10.0 if model == "som" else 50.0))
    c = claims_of(groups.time_claims)["som-slower"]
    assert checks_verdict(c) == "holds"
    assert len(c.checks) == 9

    runs.log("door", "som", perf__wall_s=wall_s(80.0))
    c = claims_of(groups.time_claims)["som-slower"]
    assert not c.checks["Door: SOM slower than NOM"]
    assert c.checks["Coin: SOM slower than NOM"]
    assert checks_verdict(c) == "does not hold"
    assert not any("Only the checks against SPP fail" in note for note in c.notes)

    runs.log("door", "som", perf__wall_s=wall_s(20.0))
    runs.log("door", "spp", perf__wall_s=wall_s(5.0))  # only SPP slower than SOM
    c = claims_of(groups.time_claims)["som-slower"]
    assert [name for name, ok in c.checks.items() if not ok] == ["Door: SOM slower than SPP"]
    assert any("Only the checks against SPP fail" in note for note in c.notes), c.notes


def test_a_pause_of_the_queue_does_not_make_a_run_slow(runs):
    """A run paused (SIGSTOP) for hours before its last point trained as fast as before:
    its rate is the median of its intervals, not the mean since its start."""
    for model in ("som", *BASELINES):
        runs.log("coin", model, perf__wall_s=wall_s(10.0 if model == "som" else 50.0))
    runs.log("coin", "nom", perf__wall_s=wall_s(50.0, pause_s=10_000))
    c = claims_of(groups.time_claims)["som-slower"]
    assert c.values["coin/nom/episodes per s"].mean == pytest.approx(50.0)
    assert c.checks["Coin: SOM slower than NOM"]
    # a run that logged its intervals' own rates (as the trainer does) is read
    # from them: the median, 40, not the final window's 0.1
    runs.log("coin", "nom", perf__interval_episodes_per_s=[40.0, 40.0, 0.1])
    c = claims_of(groups.time_claims)["som-slower"]
    assert c.values["coin/nom/episodes per s"].mean == pytest.approx(40.0)


# --------------------------------------------------------------------------- the ablation


def test_coin_needs_a_clear_margin_and_door_only_a_higher_mean(runs):
    """The paper: SOM "clearly outperforms" the baselines on Coin, and on Door is "still
    able to outperform" them: 5% ahead holds on Door, not on Coin."""
    for model, score in {"som": 10.5, "nom": 10.0, "ipp": 8.0, "spp": 8.0}.items():
        runs.log("coin", model, train__reward=score)
        runs.log("door", model, door__success=score / 20)
    coin = claims_of(groups.coin_claims)["coin-som-beats-baselines"]
    assert coin.checks == {
        "SOM clearly > NOM": False,
        "SOM clearly > IPP": True,  # (10.5 − 8) / 10.5 = 24%
        "SOM clearly > SPP": True,
    }
    assert coin.values["margin over nom"].value == pytest.approx(0.5 / 10.5)
    assert checks_verdict(coin) == "does not hold"
    door = claims_of(groups.door_claims)["door-som-beats-baselines"]
    assert door.checks == {"SOM > NOM": True, "SOM > IPP": True, "SOM > SPP": True}


def coin_pair(runs: Logger, som: list[float], nom: list[float], tags=None) -> None:
    for seed in (0, 1):
        runs.log("coin", "som", seed, tags=tags, train__reward=[x + seed for x in som])
        runs.log("coin", "nom", seed, tags=tags, train__reward=[x + seed for x in nom])


def test_a_claim_that_holds_only_under_the_deviations_says_so(runs, tmp_path):
    paper = {"somlab.ablation": ABLATION}
    coin_pair(runs, [6.0, 8.0, 10.0], [5.0, 6.0, 7.0])  # the defaults: SOM ahead
    claims = claims_of()
    assert all(c.ablation is None and not c.notes for c in claims.values())  # no ablation yet
    assert [r["setting"] for r in claims["coin-som-beats-baselines"].table] == ["defaults"] * 2

    # the paper's setting: NOM ahead; NOM trained longer, the table compares at 3000 episodes
    coin_pair(runs, [4.0, 5.0, 6.0], [5.0, 6.0, 9.0, 9.5, 10.0], tags=paper)
    claims = claims_of()
    c = claims["coin-som-beats-baselines"]
    assert c.values["reward/som"].mean == pytest.approx(10.5)  # the ablation stays out
    assert c.checks == {"SOM clearly > NOM": True}
    assert c.ablation is not None and c.ablation.checks == {"SOM clearly > NOM": False}
    assert any(
        "“SOM clearly > NOM” holds only under somlab's deviations" in note for note in c.notes
    ), c.notes
    rows = {(r["setting"], r["seed"]): r for r in c.table}
    assert rows[("defaults", 0)]["som_minus_nom"] == pytest.approx(3.0)
    assert rows[("paper", 1)]["episodes"] == 3 * STEP
    assert rows[("paper", 1)]["nom"] == pytest.approx(10.0)  # NOM at 3000, not at 5000
    assert rows[("paper", 1)]["som_minus_nom"] == pytest.approx(-3.0)
    assert any("with the defaults SOM > NOM on 2 of 2 seeds" in note for note in c.notes)
    assert any("SOM > NOM on 0 of 2 seeds" in note for note in c.notes)
    assert checks_verdict(c).startswith("no data")  # the main runs' verdict (IPP, SPP missing)

    text = write_report(tmp_path, {}, list(claims.values())).read_text()
    assert "## Ablation: Coin with the paper's frame and reward timing" in text
    assert "| the paper's absolute frame and Coin reward paid at the end | 1 | 3,000 |" in text
    assert "holds only under somlab's deviations from the paper" in text

    coin_pair(runs, [8.0, 9.0, 10.0], [5.0, 6.0, 7.0], tags=paper)  # now SOM ahead there too
    c = claims_of()["coin-som-beats-baselines"]
    assert c.ablation.checks == {"SOM clearly > NOM": True}
    assert any("“SOM clearly > NOM” holds with the paper's" in note for note in c.notes)
    assert not any("only under" in note for note in c.notes)


def test_an_ablation_shorter_than_the_main_runs_is_compared_at_its_episodes(runs):
    """overnight trains the ablation to 700k beside Coin's 3M: each seed's defaults row is
    read at the ablation's episodes, and the notes say the budgets differ."""
    paper = {"somlab.ablation": ABLATION}
    coin_pair(runs, [6.0, 8.0, 10.0, 30.0, 30.0], [5.0, 6.0, 7.0, 8.0, 8.0])
    coin_pair(runs, [4.0, 5.0, 6.0], [5.0, 6.0, 9.0], tags=paper)
    c = claims_of()["coin-som-beats-baselines"]
    rows = {(r["setting"], r["seed"]): r for r in c.table}
    assert rows[("defaults", 0)]["episodes"] == 3 * STEP
    assert rows[("defaults", 0)]["som"] == pytest.approx(10.0)  # not 30, read at 3 * STEP
    assert rows[("defaults", 0)]["som_minus_nom"] == pytest.approx(3.0)
    assert c.values["reward/som"].mean == pytest.approx(30.5)  # the claim: the whole run
    budgets = f"The ablation's runs trained {3 * STEP:,} Coin episodes, the main runs {5 * STEP:,}"
    assert any(note.startswith(budgets) for note in c.notes), c.notes


# --------------------------------------------------------------------------- every row


def test_every_claim_row_gives_paper_measured_std_seeds_and_episodes(runs, tmp_path):
    coin_pair(runs, [6.0, 8.0, 10.0], [5.0, 6.0, 7.0])
    runs.log("coin", "spp", coin__self=2.0, coin__other=0.7, coin__neither=0.68)
    claims = measure_claims()
    text = write_report(tmp_path, {}, claims).read_text()
    rows = [line for line in text.splitlines() if line.startswith("| reward/")]
    assert rows, text
    # a 90% t interval over the 2 seeds: 10.5 ± t(0.95, 1) * 0.707 / sqrt(2)
    assert (
        "| reward/som | highest of the four | 10.500 ± 0.707 | [7.343, 13.657] "
        "| n/a (too few points) | 2 (0, 1) | 3,000 |"
    ) in rows
    for c in claims:
        for name, value in c.values.items():
            assert c.paper[name], (c.id, name)
            assert value.seeds and value.episodes, (c.id, name)
    header = (
        "| quantity | paper | measured (mean ± std over seeds) | 90% interval "
        "| change over the last 20% | seeds | episodes |"
    )
    assert header in text
    table_rows = [line for line in text.splitlines() if line.startswith("| spp/")]
    assert all(line.replace("\\|", "").count("|") == 8 for line in table_rows)
    assert "| spp/\\|Other − Neither\\| / larger | 0 (“as many”) | 2.9% ± — | — | — |" in text
    spp_self = "| spp/self | > Other | 2.000 ± — | — | n/a (too few points) | 1 (0) | 3,000 |"
    assert spp_self in table_rows
    # the summary: three narrow tables (MLflow's viewer cuts wide ones), one row per claim
    summary = text.split("## Summary", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in summary.splitlines() if line.startswith("| Coin: SOM earns")]
    assert len(rows) == 1, summary
    som_id = next(c.id for c in claims if c.claim.startswith("Coin: SOM earns"))
    measured, budget = (
        [line for line in part.splitlines() if line.startswith(f"| `{som_id}` |")]
        for part in summary.split("### ")[1:]
    )
    assert "reward/som: *highest of the four* → 10.500 ± 0.707; " in measured[0]
    assert "<br>" not in text  # no HTML: MLflow's viewer shows it literally
    assert budget[0].endswith("| 2 | 3,000 | Coin ~2–3M (SOM parts Other from Neither at ~2M) |")
    tables = [line for line in summary.splitlines() if line.startswith("| ")]
    assert len(tables) == 3 * (len(claims) + 2)
    assert max(line.replace("\\|", "").count("|") - 1 for line in tables) <= 5
    c = Claim("x", "A claim.", "How.", checks={"a > b": True})
    c.add("a", Final(np.array([1.0, 3.0]), [0, 1], ["a0", "a1"], [10, 10]), "2", "")
    c.add("b", Final(np.array([0.5]), [0], ["b0"], [20]), "|x|", "%")
    assert report._summary_rows(c) == (
        "| A claim. | holds | — |",
        "| `x` | a: *2* → 2.000 ± 1.414; b: *\\|x\\|* → 50.0% ± — |",
        "| `x` | — | 1–2 | 10 | Coin ~2–3M (SOM parts Other from Neither at ~2M); "
        "Recipe not stated (100k untrained, then training); Door ~10–20M |",
    )
    many = Claim("y", "B claim.", "How.", missing=["coin: no runs of tog", "coin: no runs of ipp"])
    assert report._summary_rows(many)[0] == (
        "| B claim. | no data (2 sets of runs missing; its section lists them) | — |"
    )


def test_a_derived_value_is_the_mean_over_the_paired_seeds_and_the_centre_of_its_interval():
    a = Final(np.array([1.0, 3.0]), [0, 1], ["a0", "a1"], [10, 10])
    b = Final(np.array([2.0, 2.0]), [0, 1], ["b0", "b1"], [10, 20])
    d = derive(lambda x, y: x - y, a, b)
    assert isinstance(d, Derived)
    assert d.value == 0.0 and d.per_seed == {0: -1.0, 1: 1.0}
    assert d.std == pytest.approx(np.std([-1.0, 1.0], ddof=1))
    assert d.episodes == [10, 10, 10, 20] and d.seeds == [0, 1]
    # a ratio: the mean of the seeds' ratios, not the ratio of the means (2/3 here)
    r = derive(rel_margin, a, b)
    assert r.per_seed == {0: pytest.approx(-0.5), 1: pytest.approx(1 / 3)}
    assert r.value == pytest.approx((-0.5 + 1 / 3) / 2)
    assert r.value == pytest.approx(sum(r.interval) / 2)
    # a seed that one side lacks weighs on neither: seed 2 of `e` is left out
    e = Final(np.array([1.0, 3.0, 100.0]), [0, 1, 2], ["e0", "e1", "e2"], [10, 10, 10])
    assert derive(lambda x, y: x - y, e, b).value == 0.0
    assert derive(lambda x, y: x - y, e, b).seeds == [0, 1]
    # two runs of one seed (both slot orders of a Recipe pairing): no seed-by-seed values,
    # and the value is the quantity of the means
    c = Final(np.array([1.0, 2.0]), [0, 0], ["c0", "c1"], [10, 10])
    assert derive(lambda x, y: x - y, c, b).per_seed == {}
    assert derive(lambda x, y: x - y, c, b).value == pytest.approx(1.5 - 2.0)
    assert np.isnan(derive(lambda x, y: x - y, c, b).std)


def test_door_som_against_a_baseline_is_paired_by_seed_with_an_interval(runs):
    """Door's "SOM beats the baselines" is read as Coin's is: SOM's margin over each
    baseline, paired by seed, with a t interval over the seeds both have. Seeds that read
    both ways leave it unsettled (the report's *not evidence*), however the means fall."""
    for seed, (som, nom) in enumerate([(0.70, 0.50), (0.30, 0.52), (0.65, 0.55)]):
        runs.log("door", "som", seed=seed, door__success=som)
        runs.log("door", "nom", seed=seed, door__success=nom)
    runs.log("door", "som", seed=3, door__success=0.10)  # a seed NOM lacks: not paired
    door = claims_of(groups.door_claims)["door-som-beats-baselines"]
    margin = door.values["margin over nom"]
    assert margin.seeds == [0, 1, 2]
    assert set(margin.per_seed) == {0, 1, 2}
    assert margin.per_seed[1] == pytest.approx((0.30 - 0.52) / 0.52)
    assert "SOM > NOM" in door.unsettled
