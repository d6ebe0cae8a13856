"""The figures and the report from a real MLflow store of synthetic runs.

Runs are logged the way training and evaluation log them (``TrainingRun`` with a
``RunConfig``; metrics against the episode count; ``log_table`` for the eval trace). The
values of the full store make every SPEC §6 claim hold, and the tests recompute the report's
numbers from what they logged; small stores in ``tmp_path`` lack runs or flip the data.

The stores are made cheaply: MLflow's migrations make a fresh SQLite store slow to create,
so one migrated database is made per session and copied into each store; the full store
(about fifty runs, shared read-only by the module's tests) lives in tmpfs where there is one
and logs each run's history in one ``log_batch``, since SQLite waits for the disk at every
commit.
"""

from __future__ import annotations

import ast
import json
import math
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

import analysis
from analysis import FIGURES, draw_all
from analysis.claims import measure_claims
from analysis.claims.verdicts import verdict
from analysis.plotting import Missing, result_missing, result_paths
from analysis.runs import MAIN_NUM_STEPS
from somlab import tracking
from somlab.config import InferenceConfig, RunConfig

STEP = 1_000
POINTS = 3
"""Logged points per run (final = the last point); the main Coin runs log LONG points."""
LONG = 11
"""11 points: the final value is the mean of the last two (ceil(10% of 11))."""


# --------------------------------------------------------------------------- the store


def _fast_tmp(tmp_path_factory: pytest.TempPathFactory, name: str) -> Path:
    """A temporary folder in memory (tmpfs) where there is one, else under pytest's tmp.
    SQLite waits for the disk at every commit; MLflow commits several times per run."""
    shm = Path("/dev/shm")
    if shm.is_dir():
        return Path(tempfile.mkdtemp(prefix=f"somlab-{name}-", dir=shm))
    return tmp_path_factory.mktemp(name)


@pytest.fixture(scope="session")
def template_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An empty, migrated MLflow database to copy (migrating is slow)."""
    root = _fast_tmp(tmp_path_factory, "template")
    with pytest.MonkeyPatch.context() as mp:
        _point_at(mp, root)
        tracking.setup()
    _release_mlflow()
    db = tmp_path_factory.mktemp("template") / "mlflow.db"
    shutil.copy(root / "mlflow.db", db)
    shutil.rmtree(root, ignore_errors=True)
    return db


def _point_at(mp: pytest.MonkeyPatch, home: Path, template: Path | None = None) -> None:
    """Points somlab's tracking at ``home`` (as tests/conftest.py's ``somlab_home`` does:
    an empty MLFLOW_TRACKING_URI counts as unset and lets monkeypatch restore it)."""
    if template is not None:
        shutil.copy(template, home / "mlflow.db")
    mp.setenv("MLFLOW_TRACKING_URI", "")
    mp.setenv("SOMLAB_HOME", str(home))
    mp.chdir(home)


def _release_mlflow() -> None:
    mlflow = sys.modules.get("mlflow")
    if mlflow is not None:
        mlflow.set_tracking_uri(None)


@contextmanager
def _fresh_store(
    tmp_path_factory: pytest.TempPathFactory, name: str, template_db: Path
) -> Iterator[tuple[Path, pytest.MonkeyPatch]]:
    """A new store (a copy of ``template_db``) in a :func:`_fast_tmp` folder, with somlab
    pointed at it for the block: yields the folder and the block's monkeypatch. Afterwards,
    even when the block fails, MLflow lets go of the store and a tmpfs folder is removed
    (memory; pytest keeps its own tmp folders)."""
    home = _fast_tmp(tmp_path_factory, name)
    try:
        with pytest.MonkeyPatch.context() as mp:
            _point_at(mp, home, template_db)
            yield home, mp
    finally:
        _release_mlflow()
        if str(home).startswith("/dev/shm/"):
            shutil.rmtree(home, ignore_errors=True)


@pytest.fixture
def store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, template_db: Path) -> Path:
    """A fresh, empty store in this test's tmp_path."""
    _point_at(monkeypatch, tmp_path, template_db)
    yield tmp_path
    _release_mlflow()


def ramp(final: float, seed: int, points: int = POINTS, spread: float = 0.0) -> list[float]:
    """A rising learning curve ending at ``final`` (± spread/2 by seed)."""
    offset = spread * (seed - 0.5)
    return [final * (0.6 + 0.4 * k / points) + offset for k in range(1, points + 1)]


def wall_s(rate: float, points: int = POINTS, pause_s: float = 0.0) -> list[float]:
    """``perf/wall_s`` of a run training at ``rate`` episodes/s from its start, one point
    per :data:`STEP` episodes, as the trainer logs it: the seconds since the start, which
    a pause of ``pause_s`` before the last point adds to."""
    return [(k + 1) * STEP / rate + (pause_s if k == points - 1 else 0.0) for k in range(points)]


@dataclass
class Logged:
    """What a test logged: the values of each run by a label, for recomputing."""

    runs: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    traces: dict[str, list[dict]] = field(default_factory=dict)
    ids: dict[str, str] = field(default_factory=dict)
    batched: bool = False
    """Log each run's history with one ``MlflowClient.log_batch`` instead of one
    ``TrainingRun.log_metrics`` per episode count (the same rows in the store, fewer
    commits, each of which waits for the disk)."""


def log_run(
    logged: Logged,
    label: str,
    game: str,
    model: str,
    seed: int,
    curves: dict[str, list[float]],
    opponent: str = "",
    num_steps: int = 0,
    tags: dict[str, str] | None = None,
    method: str = "sgd",
) -> str:
    points = max(len(v) for v in curves.values())
    config = RunConfig(
        game=game,
        model=model,
        opponent=opponent,
        seed=seed,
        episodes=points * STEP,
        inference=InferenceConfig(num_steps=num_steps, method=method),
    )
    run = tracking.TrainingRun(config, extra_tags=tags)
    if logged.batched:  # the whole history in one MLflow call (one SQLite commit, not many)
        now = int(time.time() * 1000)
        metrics = [
            Metric(key, float(v[k]), now, (k + 1) * STEP)
            for k in range(points)
            for key, v in curves.items()
        ]
        MlflowClient(tracking.setup()).log_batch(run.run_id, metrics=metrics)
    else:  # as the trainer logs: one call per logged episode count
        for k in range(points):
            run.log_metrics({key: v[k] for key, v in curves.items()}, (k + 1) * STEP)
    run.end()
    logged.runs[label] = curves
    return run.run_id


def log_eval(logged: Logged, label: str, source: str, game: str, t_infs: list[int]) -> None:
    """An eval run of ``source`` whose SOM slot infers with these t_inf (-1 = not inferred);
    on Recipe slot 1 is a NOM player (no inference columns), which makes MLflow read the
    Recipe table's ``inferred`` back as floats, and the other tables' as booleans (as the
    real evaluations' are: tests/analysis/test_export.py reads both back from one CSV)."""
    config = RunConfig(game=game, model="som", opponent="nom" if game == "recipe" else "")
    rows = []
    for episode, t_inf in enumerate(t_infs):
        rows.append(
            {
                "episode": episode,
                "slot": 0,
                "model": "som",
                "goal": 0,
                "other_goal": 1,
                "estimates": [1, 1],
                "estimate_steps": [2, 4],
                "inferred": t_inf > 0,
                "t_inf": t_inf,
                "outcome": "success",
            }
        )
        if game == "recipe":
            rows.append({"episode": episode, "slot": 1, "model": "nom", "outcome": "success"})
    run = tracking.TrainingRun(config, run_type="eval", extra_tags={"somlab.source_run": source})
    run.log_table(rows, "eval_trace.json")
    run.end()
    logged.traces[label] = rows


# Target final values: every SPEC §6 claim holds on these.
COIN = {
    "tog": {"train/reward": 20.0, "coin/self": 2.0, "coin/other": 2.0, "coin/neither": 0.2},
    "som": {"train/reward": 12.0, "coin/self": 2.0, "coin/other": 1.4, "coin/neither": 0.6},
    "nom": {"train/reward": 8.0, "coin/self": 2.0, "coin/other": 0.7, "coin/neither": 0.7},
    "ipp": {"train/reward": 8.5, "coin/self": 2.0, "coin/other": 0.7, "coin/neither": 0.68},
    "spp": {"train/reward": 9.0, "coin/self": 2.0, "coin/other": 0.72, "coin/neither": 0.7},
}
for _model, _targets in COIN.items():  # IPP and SPP predict actions
    if _model in ("ipp", "spp"):
        _targets["pred/action_acc"] = 0.5
COIN_SOM_SHAPE = {  # SOM's accuracy levels off where its Other coins part from Neither
    "som/inference_acc": [0.40, 0.47, 0.54, 0.61, 0.68] + [0.76] * 6,
    "coin/other": [0.62] * 5 + [1.4] * 6,
    "coin/neither": [0.6] * 11,
}
COIN_SCRIPTED = {"random": 0.8, "greedy-own": 5.0, "greedy-both": 15.0}
RECIPE_PAIRS = {  # (slot 0, slot 1): (win of slot 0, win of slot 1)
    ("som", "ipp"): (0.77, 0.20),
    ("som", "spp"): (0.76, 0.20),
    ("som", "tog"): (0.30, 0.65),
    ("nom", "spp"): (0.30, 0.32),
}
DOOR = {"tog": 0.9, "som": 0.8, "nom": 0.5, "ipp": 0.7, "spp": 0.72}
SWEEP = {  # num_steps: (coin reward, recipe SOM win, door success, inference accuracy)
    1: (10.3, 0.60, 0.60, 0.60),
    5: (11.0, 0.70, 0.70, 0.70),
    20: (11.52, 0.76, 0.80, 0.75),
}
"""The sweep's other points; its points at the game's default (10; Recipe 5, where the
sweep's 5 stands for 10) are the main SOM runs (tagged like it)."""
T_INF = {  # cycles of t_inf per eval episode; -1 = not inferred
    "coin": [1, 2, 3, 4, 5, 7, 2, 3, 1, 9, -1, -1],  # 8 of 10 inferred within 5
    "recipe": [1, 2, 3, 5, 4, 2, 3, 12, 1, 2, -1, -1],  # 9 of 10
    "door": [3, 6, 8, 10, 12, 5, 7, 14, 9, 2, -1, -1],  # 3 of 10
}
"""10 of 12 episodes inferred in every game (the paper: 70–80%)."""


def log_everything(logged: Logged) -> dict[str, str]:
    ids: dict[str, str] = {}
    ninf = {"somlab.sweep": "ninf"}
    # Coin: five models x two seeds, scripted yardsticks, an eval, the sweep
    for model, targets in COIN.items():
        for seed in (0, 1):
            # every Coin model logs LONG points: comparisons pair seeds at equal episodes
            points = LONG
            curves = {k: ramp(v, seed, points, spread=0.04 * v) for k, v in targets.items()}
            curves["perf/wall_s"] = wall_s(50.0 if model == "som" else 200.0, points)  # slowest
            tags = None
            if model == "som":  # the main SOM runs are the sweep's 10-step points (reproduce)
                # the seeds 0.02 apart, their accuracy 0.004 (on 2 seeds a 90% t interval is
                # ±3.2 times their difference, and "about 75%" is checked in [70%, 80%])
                apart = {k: 0.004 if k == "som/inference_acc" else 0.02 for k in COIN_SOM_SHAPE}
                curves.update(
                    {k: [x + apart[k] * (seed - 0.5) for x in v] for k, v in COIN_SOM_SHAPE.items()}
                )
                tags = ninf
            ids[f"coin/{model}/{seed}"] = log_run(
                logged, f"coin/{model}/{seed}", "coin", model, seed, curves, tags=tags
            )
    for name, value in COIN_SCRIPTED.items():
        log_run(logged, f"coin/{name}", "coin", name, 0, {"train/reward": [value] * 3})
    for n, (reward, _, _, acc) in SWEEP.items():
        for seed in (0, 1) if n == 5 else (0,):
            curves = {  # as long as the main runs (the 10-step points): paired by episodes
                "train/reward": ramp(reward, seed, LONG, spread=0.2),
                "som/inference_acc": ramp(acc, seed, LONG, spread=0.02),
            }
            log_run(logged, f"coin/ninf/{n}/{seed}", "coin", "som", seed, curves, "", n, ninf)
    # Recipe: SOM–NOM in both slot orders (seed 0: SOM in slot 0; seed 1: SOM in slot 1)
    acc = {"som/inference_acc": ramp(0.7, 0)}
    win = {"recipe/win": ramp(0.78, 0), "recipe/win_opponent": ramp(0.18, 0)}
    ids["recipe/som-nom/0"] = log_run(
        logged, "recipe/som-nom/0", "recipe", "som", 0, {**win, **acc}, "nom", tags=ninf
    )
    win = {"recipe/win": ramp(0.16, 1), "recipe/win_opponent": ramp(0.80, 1)}
    log_run(logged, "recipe/nom-som/1", "recipe", "nom", 1, {**win, **acc}, opponent="som")
    for (a, b), (wa, wb) in RECIPE_PAIRS.items():
        curves = {"recipe/win": ramp(wa, 0), "recipe/win_opponent": ramp(wb, 0)}
        if "som" in (a, b):
            curves.update(acc)
        log_run(logged, f"recipe/{a}-{b}/0", "recipe", a, 0, curves, opponent=b)
    for model in COIN:
        curves = {"recipe/win": ramp(0.45, 0), "recipe/win_opponent": ramp(0.44, 0)}
        curves["pretrain/recipe/win"] = ramp(0.9, 0)
        curves["pretrain/recipe/win_opponent"] = ramp(0.88, 0)
        curves["perf/wall_s"] = wall_s(20.0 if model == "som" else 80.0)
        if model == "som":
            curves.update(acc)
        log_run(logged, f"recipe/{model}-{model}/0", "recipe", model, 0, curves)
    for name, value in {"random": 0.05, "greedy-own": 0.4}.items():
        log_run(logged, f"recipe/{name}", "recipe", name, 0, {"recipe/win": [value] * 3})
    for n, (_, win_som, _, acc_n) in SWEEP.items():
        curves = {
            "recipe/win": ramp(win_som, 0),
            "recipe/win_opponent": ramp(0.2, 0),
            "som/inference_acc": ramp(acc_n, 0),
        }
        steps = 10 if n == MAIN_NUM_STEPS["recipe"] else n  # the main runs are Recipe's 5
        log_run(logged, f"recipe/ninf/{steps}", "recipe", "som", 0, curves, "nom", steps, ninf)
    # Door
    for model, success in DOOR.items():
        for seed in (0, 1) if model == "som" else (0,):
            rate = 30.0 if model == "som" else 100.0
            curves = {"door/success": ramp(success, 0), "perf/wall_s": wall_s(rate)}
            tags = None
            if model == "som":  # two seeds that learn to infer at different stages
                curves["som/inference_acc"] = ramp(0.65 + 0.1 * seed, 0)
                tags = ninf
            ids[f"door/{model}/{seed}"] = log_run(
                logged, f"door/{model}/{seed}", "door", model, seed, curves, tags=tags
            )
    for name, value in {"random": 0.1, "greedy-own": 0.3, "greedy-both": 0.6}.items():
        log_run(logged, f"door/{name}", "door", name, 0, {"door/success": [value] * 3})
    for n, (_, _, success, acc_n) in SWEEP.items():
        curves = {"door/success": ramp(success, 0), "som/inference_acc": ramp(acc_n, 0)}
        log_run(logged, f"door/ninf/{n}", "door", "som", 0, curves, "", n, ninf)
    # Evaluation traces of trained SOM runs
    log_eval(logged, "coin", ids["coin/som/0"], "coin", T_INF["coin"] * 4)
    log_eval(logged, "recipe", ids["recipe/som-nom/0"], "recipe", T_INF["recipe"] * 4)
    log_eval(logged, "door", ids["door/som/0"], "door", T_INF["door"] * 4)
    logged.ids.update(ids)
    return ids


@pytest.fixture(scope="module")
def full(tmp_path_factory: pytest.TempPathFactory, template_db: Path):
    """A store holding every run the figures and claims need, and draw_all's result.

    Shared by the module's tests (read only), in memory where possible: SQLite waits for
    the disk at every commit, and some fifty runs make many commits."""
    logged = Logged(batched=True)
    with _fresh_store(tmp_path_factory, "full", template_db) as (home, _):
        log_everything(logged)
        result = draw_all(home / "figures", log_to_mlflow=True)
        yield home, logged, result


def final_of(values: list[float]) -> float:
    k = max(1, math.ceil(0.1 * len(values)))
    return float(np.mean(values[-k:]))


def over_seeds(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def claims_by_id(report_json: Path) -> dict[str, dict]:
    return {c["id"]: c for c in json.loads(report_json.read_text())["claims"]}


# --------------------------------------------------------------------------- all data


def test_every_figure_is_drawn_as_png_and_pdf_when_all_runs_exist(full):
    home, _, result = full
    out = home / "figures"
    assert set(result["figures"]) == set(FIGURES)
    for name, drawn in result["figures"].items():
        assert not isinstance(drawn, Missing), str(drawn)
        assert sorted(p.name for p in drawn) == [f"{name}.pdf", f"{name}.png"]
        for path in drawn:
            assert path.parent == out and path.stat().st_size > 1000
            magic = b"\x89PNG" if path.suffix == ".png" else b"%PDF"
            assert path.read_bytes()[:4] == magic
    report = result["report"].read_text()
    assert result["report"] == out / "REPORT.md"
    for name in FIGURES:
        assert f"![{name}]({name}.png)" in report
    assert "final = the mean of each run's last 10% of logged points" in report


def test_all_claims_hold_on_data_made_to_satisfy_them(full):
    claims = claims_by_id(full[2]["report_json"])
    assert len(claims) == 25
    # every check passes; the verdicts themselves say that these few short runs decide nothing
    checked = {k: verdict(c["checks"], c["missing"]) for k, c in claims.items()}
    assert checked == {k: "holds" for k in claims}
    undecided = ("not reached", "not evidence")
    against = {
        k: c["verdict"]
        for k, c in claims.items()
        if c["verdict"] != "holds"
        and not (c["verdict"].startswith(undecided) and "holds so far" in c["verdict"])
    }
    assert against == {}
    # the claims on the longer, two-seed curves are decided; the rest are short or one seed
    assert claims["inference-accuracy-coin"]["verdict"] == "holds"
    assert claims["coin-som-beats-baselines"]["verdict"].startswith("not reached")


def test_report_numbers_equal_those_recomputed_from_the_logged_values(full):
    _, logged, result = full
    claims = claims_by_id(result["report_json"])
    runs = logged.runs

    # Coin: SOM's final reward over seeds (11 points per run: mean of the last two)
    som = [final_of(runs[f"coin/som/{s}"]["train/reward"]) for s in (0, 1)]
    reported = claims["coin-som-beats-baselines"]["values"]["reward/som"]
    assert reported["per_run"] == pytest.approx(som)
    assert (reported["mean"], reported["std"]) == pytest.approx(over_seeds(som))
    assert reported["seeds"] == [0, 1] and reported["episodes"] == [LONG * STEP] * 2
    nom = [final_of(runs[f"coin/nom/{s}"]["train/reward"]) for s in (0, 1)]
    assert claims["coin-som-beats-baselines"]["values"]["reward/nom"]["mean"] == pytest.approx(
        np.mean(nom)
    )
    other = np.mean([final_of(runs[f"coin/som/{s}"]["coin/other"]) for s in (0, 1)])
    neither = np.mean([final_of(runs[f"coin/som/{s}"]["coin/neither"]) for s in (0, 1)])
    values = claims["coin-som-other-neither"]["values"]
    assert values["som/other"]["mean"] == pytest.approx(other)
    rel = values["som/(Other − Neither) / larger"]
    per_seed = [
        1
        - final_of(runs[f"coin/som/{s}"]["coin/neither"])
        / final_of(runs[f"coin/som/{s}"]["coin/other"])
        for s in (0, 1)
    ]
    assert rel["mean"] == pytest.approx(np.mean(per_seed))  # the mean of the paired seeds'
    assert rel["mean"] != pytest.approx((other - neither) / other)  # not that of the means
    assert rel["n_seeds"] == 2 and rel["std"] > 0  # seed by seed

    # Recipe: SOM's win against NOM pools slot 0 (seed 0) and slot 1 (seed 1) runs
    som_wins = [
        final_of(runs["recipe/som-nom/0"]["recipe/win"]),
        final_of(runs["recipe/nom-som/1"]["recipe/win_opponent"]),
    ]
    reported = claims["recipe-som-wins"]["values"]["som-vs-nom/som"]
    assert reported["per_run"] == pytest.approx(som_wins)
    assert reported["std"] == pytest.approx(np.std(som_wins, ddof=1))
    spp = runs["recipe/spp-spp/0"]
    wins = zip(spp["recipe/win"], spp["recipe/win_opponent"], strict=True)
    same = final_of([(a + b) / 2 for a, b in wins])
    assert claims["recipe-same-type"]["values"]["spp-vs-spp"]["mean"] == pytest.approx(same)
    tog_minus_som = final_of(runs["recipe/som-tog/0"]["recipe/win_opponent"]) - final_of(
        runs["recipe/som-tog/0"]["recipe/win"]
    )
    difference = claims["recipe-tog-beats-som"]["values"]["difference"]
    assert difference["mean"] == pytest.approx(tog_minus_som)

    # Door margins: relative to the larger, SOM's mean over its two seeds
    som = np.mean([final_of(runs[f"door/som/{s}"]["door/success"]) for s in (0, 1)])
    ipp = final_of(runs["door/ipp/0"]["door/success"])
    margin = claims["door-smaller-margin"]["values"]["door/margin over ipp"]
    assert margin["mean"] == pytest.approx((som - ipp) / som)

    # Inference: accuracy and the share of inferred episodes within five steps
    acc = np.mean([final_of(runs[f"coin/som/{s}"]["som/inference_acc"]) for s in (0, 1)])
    values = claims["inference-accuracy-range"]["values"]
    assert values["coin/SOM"]["mean"] == pytest.approx(acc)
    assert set(values) == {"coin/SOM", "recipe/SOM vs NOM", "recipe/SOM vs SOM"} | {
        "recipe/SOM vs IPP",
        "recipe/SOM vs SPP",
        "recipe/SOM vs TOG",
        "door/SOM",
    }
    for game in ("coin", "recipe", "door"):
        t = [r["t_inf"] for r in logged.traces[game] if r.get("inferred")]
        within = claims["inference-door-slower"]["values"][f"{game}/within_5"]
        assert within["mean"] == pytest.approx(np.mean([x <= 5 for x in t]))
        assert within["total"] == len(t)
        inferred = claims["inference-inferred-fraction"]["values"][f"{game}/inferred"]
        som_rows = [r for r in logged.traces[game] if r["model"] == "som"]
        assert inferred["total"] == len(som_rows)  # the SOM slot only (Recipe: a NOM slot too)
        assert inferred["hits"] == len(t)
    assert claims["inference-within-5"]["values"]["coin/within_5"]["mean"] == pytest.approx(0.8)

    # Inference steps: relative gains of the sweep's final rewards on Coin
    prefix = {1: "coin/ninf/1/", 5: "coin/ninf/5/", 10: "coin/som/", 20: "coin/ninf/20/"}
    means = {
        n: np.mean([final_of(v["train/reward"]) for k, v in runs.items() if k.startswith(p)])
        for n, p in prefix.items()
    }
    values = claims["ninf-threshold"]["values"]
    # a gain pairs seeds: points 1 and 20 have seed 0 alone, so each gain is seed 0's
    seed0 = {n: final_of(runs[f"{p}0"]["train/reward"]) for n, p in prefix.items()}
    assert values["coin/gain/1-5"]["mean"] == pytest.approx((seed0[5] - seed0[1]) / seed0[1])
    gain = (seed0[20] - seed0[10]) / seed0[10]
    assert values["coin/gain/10-20"]["mean"] == pytest.approx(gain)
    assert values["coin/gain/1-5"]["seeds"] == [0]
    assert values["coin/score/5"]["mean"] == pytest.approx(means[5])
    assert values["coin/score/5"]["n_seeds"] == 2 and values["coin/score/20"]["n_seeds"] == 1
    assert values["coin/score/10"]["run_ids"] == [
        logged.ids["coin/som/0"],
        logged.ids["coin/som/1"],
    ]


def test_figures_and_report_are_logged_as_an_mlflow_report_run(full):
    home, _, result = full
    with pytest.MonkeyPatch.context() as mp:
        _point_at(mp, home)
        frame = tracking.runs_frame("report", run_type="report")
        assert list(frame["run_id"]) == [result["run_id"]]
        from mlflow.tracking import MlflowClient

        client = MlflowClient(tracking.setup())
        names = {Path(a.path).name for a in client.list_artifacts(result["run_id"], "figures")}
        top = {a.path for a in client.list_artifacts(result["run_id"])}
    assert names == {f"{n}.{ext}" for n in FIGURES for ext in ("png", "pdf")}
    assert {"REPORT.md", "REPORT.html", "report.json", "figures"} <= top


# --------------------------------------------------------------------------- missing runs


def coin_runs(logged: Logged, rewards: dict[str, float], seed: int = 0) -> dict[str, str]:
    ids = {}
    for model, reward in rewards.items():
        curves = {"train/reward": ramp(reward, seed)}
        curves.update({f"coin/{k}": ramp(1.0, seed) for k in ("self", "other", "neither")})
        ids[model] = log_run(logged, f"{model}/{seed}", "coin", model, seed, curves)
    return ids


def test_a_figure_with_missing_runs_says_exactly_what_it_lacks(store):
    logged = Logged()
    coin_runs(logged, {"som": 10.0, "tog": 12.0, "nom": 9.0, "ipp": 8.0})  # no SPP
    for name in ("random", "greedy-own"):  # no greedy-both
        log_run(logged, name, "coin", name, 0, {"train/reward": [1.0] * 3})
    # neither an unfinished SPP run, nor an Optuna trial's, nor a sweep-only point counts
    run = tracking.TrainingRun(RunConfig(game="coin", model="spp"))
    run.log_metrics({"train/reward": 30.0}, STEP)
    run.end(status="KILLED")
    spp = {"train/reward": [30.0]}
    log_run(logged, "trial", "coin", "spp", 0, spp, tags={"somlab.study": "s", "somlab.trial": "0"})
    log_run(logged, "ninf5", "coin", "spp", 0, spp, num_steps=5, tags={"somlab.sweep": "ninf"})

    out = store / "figures"
    drawn = FIGURES["coin_reward"].draw(out)
    assert isinstance(drawn, Missing)
    assert drawn.items == [
        "coin: no finished runs of model spp",
        "coin: no finished runs of scripted player greedy-both (yardstick)",
    ]
    assert sorted(p.name for p in drawn.paths) == ["coin_reward.pdf", "coin_reward.png"]
    assert all(p.exists() for p in drawn.paths)
    # nothing of Recipe exists: nothing drawn, every pairing and yardstick named
    recipe = FIGURES["recipe_win"].draw(out)
    assert isinstance(recipe, Missing) and recipe.paths == []
    assert "recipe: no finished runs of pair som-vs-nom (either slot order)" in recipe.items
    assert "recipe: no finished runs of pair tog-vs-tog" in recipe.items
    assert "recipe: no finished runs of scripted player greedy-own (yardstick)" in recipe.items
    assert not (out / "recipe_win.png").exists()
    cdf = FIGURES["inference_cdf"].draw(out)
    assert isinstance(cdf, Missing) and cdf.paths == []
    assert cdf.items == [
        "coin: no eval traces (eval_trace.json) of finished SOM training runs",
        "recipe: no finished runs of model som",
        "door: no finished runs of model som",
    ]
    steps = FIGURES["inference_steps"].draw(out)
    assert isinstance(steps, Missing)
    assert "coin: no finished SOM runs of the ninf sweep (tag somlab.sweep=ninf)" in steps.items


def test_som_exact_runs_are_a_model_of_their_own_beside_som(store):
    """A SOM run with exact inference is "som-exact": it neither replaces SOM's run of the
    same seed nor counts as SOM, and it is drawn beside SOM (reward, strategy, accuracy, CDF)
    without ever being reported missing when absent."""
    from analysis.runs import EXACT, eval_traces, som_runs, train_runs

    logged = Logged()
    ids = coin_runs(logged, {"som": 10.0, "tog": 12.0, "nom": 9.0, "ipp": 8.0, "spp": 8.5})
    out = store / "figures"
    assert not any("exact" in m for m in result_missing(FIGURES["coin_reward"].draw(out)))
    curves = {
        "train/reward": ramp(11.0, 0),
        "som/inference_acc": ramp(0.8, 0),
        "som/t_inf_mean": ramp(3.0, 0),
    }
    curves.update({f"coin/{k}": ramp(1.0, 0) for k in ("self", "other", "neither")})
    exact = log_run(logged, "exact/0", "coin", "som", 0, curves, method="exact")
    log_eval(logged, "exact", exact, "coin", [1, 1, 2, -1])
    log_eval(logged, "sgd", ids["som"], "coin", [3, 4, 5, 6, -1])

    runs = train_runs("coin")
    assert dict(zip(runs["model"], runs["run_id"], strict=True)) == {
        **ids,
        EXACT: exact,
    }
    assert list(som_runs(runs, "coin")) == ["SOM"]
    groups = som_runs(runs, "coin", exact=True)
    assert {k: list(v["run_id"]) for k, v in groups.items()} == {
        "SOM": [ids["som"]],
        "SOM-exact": [exact],
    }
    assert sorted(eval_traces("coin")[0]["t_inf"]) == [-1, 3, 4, 5, 6]
    assert sorted(eval_traces("coin", EXACT)[0]["t_inf"]) == [-1, 1, 1, 2]
    for name in ("coin_reward", "coin_strategy", "inference_accuracy", "inference_cdf"):
        drawn = FIGURES[name].draw(out)
        assert not any("exact" in m for m in result_missing(drawn)), name
        assert result_paths(drawn) and all(p.exists() for p in result_paths(drawn))
    claims = {c.id: c for c in measure_claims()}
    assert claims["coin-som-beats-baselines"].values["reward/som"].seeds == [0]

    # the report's table of SOM-exact against SOM: seed by seed, at equal episodes
    from analysis.report import Measurements, exact_vs_sgd, write_report
    from analysis.stats import final_value

    (row,) = exact_vs_sgd(Measurements())
    assert row["seed"] == 0 and row["episodes"] == POINTS * STEP
    assert row["reward_sgd"] == pytest.approx(final_value(np.array(ramp(10.0, 0))))
    assert row["reward_exact"] == pytest.approx(final_value(np.array(ramp(11.0, 0))))
    assert row["accuracy_exact"] == pytest.approx(final_value(np.array(ramp(0.8, 0))))
    assert row["accuracy_sgd"] is None  # SOM's run here logged no accuracy
    assert row["t_inf_train_exact"] == pytest.approx(final_value(np.array(ramp(3.0, 0))))
    assert row["t_inf_train_sgd"] is None
    assert (row["slots_sgd"], row["inferred_sgd"], row["t_inf_sgd"]) == (5, 0.8, 4.5)
    assert (row["slots_exact"], row["inferred_exact"]) == (4, 0.75)
    assert row["t_inf_exact"] == pytest.approx(4 / 3)
    write_report(out, {})
    report = (out / "REPORT.md").read_text()
    assert "## SOM-exact against SOM on Coin (not the paper's)" in report
    section = report.split("## SOM-exact against SOM")[1].split("## Claims")[0]
    (line,) = [x for x in section.splitlines() if x.startswith("| 0 | ")]
    header = [x for x in section.splitlines() if x.startswith("| seed |")][0]
    assert line.count("|") == header.count("|") == 15
    cells = dict(zip(header.split("|")[1:-1], line.split("|")[1:-1], strict=True))
    assert cells[" eval inferred exact "].strip() == "75.0%"
    assert cells[" t_inf SOM "].strip() == "—"
    assert json.loads((out / "report.json").read_text())["exact_vs_sgd"][0]["slots_exact"] == 4


def test_verdicts_follow_the_data(store):
    logged = Logged()
    coin_runs(logged, {"som": 7.0, "tog": 12.0, "nom": 9.0, "ipp": 8.0})
    verdicts = {c.id: verdict(c.checks, c.missing) for c in measure_claims()}
    # SOM < NOM fails a check even though SPP is missing
    assert verdicts["coin-som-beats-baselines"] == "does not hold"
    assert verdicts["coin-tog-upper-bound"] == (
        "no data (missing: coin: no finished runs of model spp)"
    )
    assert verdicts["recipe-spp-ties-nom"] == (
        "no data (missing: recipe: no finished runs of pair nom-vs-spp (either slot order))"
    )

    # a rerun of SOM seed 0 (started later) replaces the first; SPP arrives
    coin_runs(logged, {"som": 11.0, "spp": 8.5})
    verdicts = {c.id: verdict(c.checks, c.missing) for c in measure_claims()}
    assert verdicts["coin-som-beats-baselines"] == "holds"
    assert verdicts["coin-tog-upper-bound"] == "holds"

    # a second seed where SOM is far worse pulls its margin over NOM below 15%; IPP and SPP
    # have no second seed, so SOM's seed 1 weighs on neither comparison (paired by seed)
    som_run = coin_runs(logged, {"som": 2.0, "nom": 9.0}, seed=1)["som"]
    claims = {c.id: c for c in measure_claims()}
    assert verdict(claims["coin-som-beats-baselines"].checks, []) == "does not hold"
    assert claims["coin-som-beats-baselines"].checks == {
        "SOM clearly > NOM": False,
        "SOM clearly > IPP": True,
        "SOM clearly > SPP": True,
    }
    assert claims["coin-som-beats-baselines"].values["margin over ipp"].seeds == [0]
    assert claims["coin-som-beats-baselines"].values["reward/som"].seeds == [0, 1]

    # traces: SOM on Coin infers late, then (a later evaluation of the same run) early
    log_eval(logged, "slow", som_run, "coin", [6, 8, 3, 9, -1])
    claim = {c.id: c for c in measure_claims()}["inference-within-5"]
    assert verdict(claim.checks, claim.missing) == "does not hold"
    assert claim.values["coin/within_5"].value == pytest.approx(0.25)
    log_eval(logged, "fast", som_run, "coin", [1, 2, 2, 3, 1, 2, 4, 1, 2, 3, 1, 2])
    claim = {c.id: c for c in measure_claims()}["inference-within-5"]
    assert claim.values["coin/within_5"].value == pytest.approx(13 / 16)  # both evals pooled
    assert claim.checks == {"coin within 5 steps": True}
    assert verdict(claim.checks, claim.missing).startswith(
        "no data (missing: recipe: no finished runs of model som"
    )


def test_draw_all_without_runs_reports_every_figure_missing(store, capsys):
    result = draw_all(store / "out", log_to_mlflow=False)
    assert result["run_id"] is None
    assert all(isinstance(r, Missing) and not r.paths for r in result["figures"].values())
    printed = capsys.readouterr().out
    assert "coin_reward: not drawn, lacks:" in printed
    assert "  - coin: no finished runs of model som" in printed
    data = json.loads(result["report_json"].read_text())
    assert all(c["verdict"].startswith("no data") for c in data["claims"])
    assert data["figures"]["coin_reward"]["paths"] == []


# --------------------------------------------------------------------------- imports


def test_analysis_never_imports_the_trainer_or_the_games():
    banned = ("somlab.train", "somlab.rollout", "somlab.evaluate", "somlab.models")
    banned += ("somlab.games", "somlab.metrics")
    root = Path(analysis.__file__).parent
    for path in root.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            for name in names:
                assert not name.startswith(banned), f"{path.name} imports {name}"


def test_runs_against_an_opponent_that_does_not_learn_are_not_the_figures_pairings(store):
    """experiments/frozen_opponents.py's runs (a scripted opponent, or the opponent frozen
    by train.opponent_learns) share a store with the reproduction's without joining its
    Recipe pairings: the figures read only the pairing where both learn."""
    from analysis.runs import train_runs
    from somlab.config import TrainConfig

    logged = Logged()
    both_learn = log_run(logged, "som-nom", "recipe", "som", 0, {"recipe/win": ramp(0.5, 0)}, "nom")
    log_run(logged, "som-df", "recipe", "som", 0, {"recipe/win": ramp(0.1, 0)}, "doubled-first")
    frozen = RunConfig(
        game="recipe",
        model="som",
        opponent="nom",
        episodes=POINTS * STEP,
        train=TrainConfig(opponent_learns=False),
    )
    run = tracking.TrainingRun(frozen)
    run.log_metrics({"recipe/win": 0.9}, STEP)
    run.end()

    runs = train_runs("recipe")
    assert list(runs["run_id"]) == [both_learn]
