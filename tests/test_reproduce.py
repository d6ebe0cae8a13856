"""The ``smoke`` profile of ``somlab reproduce`` end to end, on a real local MLflow store and
a real Optuna journal in a temporary folder: every figure and the report exist, the report's
numbers equal those recomputed from the runs, and a re-run duplicates nothing."""

from __future__ import annotations

import json
import math

import pytest

from analysis import FIGURES
from somlab.reproduce import plan
from tests.cli_helpers import run_somlab


def somlab(home, *args):
    return run_somlab(home, *args, timeout=1200)


def final(values: list[float]) -> float:
    """The report's definition: mean of the last 10% of logged points (at least one)."""
    n = max(1, math.ceil(0.1 * len(values)))
    return sum(values[-n:]) / n


@pytest.mark.slow
def test_smoke_profile_end_to_end(tmp_path):
    from mlflow.tracking import MlflowClient

    out = somlab(
        tmp_path, "reproduce", "--profile", "smoke", "--figures-dir", "figs", "--workers", "2"
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "worker-h" in out.stderr  # the progress bar of the queue
    figs = tmp_path / "figs"
    for name in FIGURES:
        assert (figs / f"{name}.png").stat().st_size > 0, name
        assert (figs / f"{name}.pdf").stat().st_size > 0, name
    assert "## " in (figs / "REPORT.md").read_text()
    report = json.loads((figs / "report.json").read_text())
    assert report["claims"], "no claims measured"

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    checked = 0
    for claim in report["claims"]:
        for key, value in claim["values"].items():
            if not (key.startswith("reward/") and isinstance(value, dict) and value.get("run_ids")):
                continue
            per_run = []
            for run_id in value["run_ids"]:
                hist = sorted(
                    client.get_metric_history(run_id, "train/reward"), key=lambda m: m.step
                )
                per_run.append(final([m.value for m in hist]))
            assert per_run == pytest.approx(value["per_run"]), (claim["id"], key)
            assert sum(per_run) / len(per_run) == pytest.approx(value["mean"])
            checked += 1
    assert checked >= 4

    # every job ran exactly once; a re-run has nothing left and adds no training run
    exps = [e.experiment_id for e in client.search_experiments()]
    runs = client.search_runs(exps, "tags.`somlab.type` = 'train'", max_results=10_000)
    keys = [r.data.tags["somlab.job"] for r in runs]
    assert sorted(keys) == sorted(j.key for j in plan("smoke") if j.kind == "train")
    again = somlab(tmp_path, "reproduce", "--profile", "smoke", "--figures-dir", "figs")
    assert again.returncode == 0, again.stderr[-3000:]
    assert (
        f"{len(plan('smoke'))} finished, 0 resumed from their checkpoints, 0 to go" in again.stdout
    )
    runs_after = client.search_runs(exps, "tags.`somlab.type` = 'train'", max_results=10_000)
    assert len(runs_after) == len(runs)

    # the report run is the profile's, found again and updated by the re-run, and tied to
    # every run of the profile
    reports = client.search_runs(exps, "tags.`somlab.type` = 'report'")
    assert len(reports) == 1
    report_run = reports[0]
    assert report_run.info.run_name == "report-smoke"
    assert report_run.data.tags["somlab.profile"] == "smoke"
    assert report_run.data.params["plan.profile"] == "smoke"
    assert int(report_run.data.params["plan.runs"]) == len(plan("smoke"))
    assert report_run.data.params["plan.seeds.coin"] == "1"
    assert report_run.info.status == "FINISHED"
    assert len(client.get_metric_history(report_run.info.run_id, "report/claims_hold")) == 2
    listed = {a.path for a in client.list_artifacts(report_run.info.run_id)}
    assert {
        "REPORT.md",
        "REPORT.html",
        "report.json",
        "claims.json",
        "plan.json",
        "figures",
    } <= listed
    tied = client.search_runs(
        exps, f"tags.`somlab.report_run` = '{report_run.info.run_id}'", max_results=10_000
    )
    assert len(tied) == len(plan("smoke"))  # every training and evaluation run
    assert all(r.data.tags["somlab.profile"] == "smoke" for r in tied)
    assert all(r.data.tags.get("mlflow.note.content") for r in tied)


def test_the_inference_steps_sweep_runs_each_game_around_its_own_default():
    # the main SOM runs are the sweep's points at the game's default (Recipe 5, else 10)
    jobs = [j for j in plan("paper") if j.kind == "train" and j.model == "som" and j.seed == 0]
    for game, default in (("coin", 10), ("door", 10), ("recipe", 5)):
        steps = sorted(
            j.config().num_inference_steps
            for j in jobs
            if j.game == game and dict(j.tags).get("somlab.sweep") == "ninf"
        )
        assert steps == [1, 5, 10, 20], game
        main = [
            j for j in jobs if j.game == game and "inference.num_steps" not in dict(j.overrides)
        ]
        assert {j.config().num_inference_steps for j in main} == {default}


def test_overnight_covers_the_seeds_sweep_and_ablation_it_promises():
    from somlab.reproduce import ABLATIONS, PROFILES

    prof = PROFILES["overnight"]
    jobs = plan("overnight")
    train = [j for j in jobs if j.kind == "train" and not j.config().is_scripted]
    main = [
        j
        for j in train
        if "somlab.sweep" not in dict(j.tags) or "inference.num_steps" not in dict(j.overrides)
    ]
    main = [j for j in main if "somlab.ablation" not in dict(j.tags)]
    exact = [j for j in main if dict(j.overrides).get("inference.method") == "exact"]
    assert sorted((j.game, j.model, j.seed, j.episodes) for j in exact) == [
        ("coin", "som", 0, 3_000_000),
        ("coin", "som", 1, 3_000_000),
    ]  # SOM-exact beside SOM (issue #19), at SOM's budget
    main = [j for j in main if j not in exact]
    coin = {(j.model, j.seed): j.episodes for j in main if j.game == "coin"}
    # issue #28: SOM and NOM to the paper's 3M on 3 seeds, IPP and SPP on 2, TOG to 1M
    assert coin == {
        **{(m, s): 3_000_000 for m in ("som", "nom") for s in range(3)},
        **{(m, s): 3_000_000 for m in ("ipp", "spp") for s in range(2)},
        **{("tog", s): 1_000_000 for s in range(3)},
    }
    for game, seeds in (("recipe", 2), ("door", 2)):
        assert {j.seed for j in main if j.game == game} == set(range(seeds)), game
        per_setting = 10 if game == "recipe" else 5  # Recipe: 5 pairings + 5 same-type pairs
        assert len([j for j in main if j.game == game]) == per_setting * seeds, game
        assert {j.episodes for j in main if j.game == game} == {prof.episodes[game]}
    sweep = [j for j in train if "inference.num_steps" in dict(j.overrides)]
    assert len([j for j in sweep if j.game == "coin"]) == 3  # 1, 5, 20 steps; 1 seed
    # where SOM's Coin accuracy has levelled at 3M (issue #28): past 1.30M, the top of the
    # 90% interval of the episode it levels at
    assert {j.episodes for j in sweep if j.game == "coin"} == {1_300_000}
    assert len([j for j in sweep if j.game == "door"]) == 3
    ablation = [j for j in train if dict(j.tags).get("somlab.ablation")]
    assert sorted((j.model, j.seed) for j in ablation) == [
        ("nom", 0),
        ("nom", 1),
        ("som", 0),
        ("som", 1),
    ]
    for j in ablation:
        config = j.config()
        assert (config.game_options.frame, config.game_options.coin_reward_timing) == (
            "absolute",
            "end",
        )
        assert dict(ABLATIONS["paper-frame-timing"]).items() <= dict(j.overrides).items()
    # the 1000-episode evaluations: every main SOM run, no sweep point, no ablation
    evals = {j.source for j in jobs if j.kind == "eval"}
    assert evals == {j.key for j in main + exact if j.model == "som"}
    # the queue's order: Coin's SOM and NOM first, seed by seed, then SOM-exact
    learned = [j.key for j in jobs if j.kind == "train" and not j.config().is_scripted]
    assert learned[:8] == [
        "coin/som/s0",
        "coin/nom/s0",
        "coin/som/s1",
        "coin/nom/s1",
        "coin/som/s2",
        "coin/nom/s2",
        "coin/som-methodexact/s0",
        "coin/som-methodexact/s1",
    ]
    keys = [j.key for j in jobs]
    assert len(keys) == len(set(keys))


def test_a_part_of_the_protocol_is_every_job_of_its_games_and_nothing_else():
    whole = plan("quick")
    part = plan("quick", ("recipe", "door"))
    assert part == [j for j in whole if j.game in ("recipe", "door")]
    assert {j.game for j in part} == {"recipe", "door"} and any(j.kind == "eval" for j in part)
    assert all(j.source in {p.key for p in part} for j in part if j.kind == "eval")


def test_a_recipe_runs_eta_counts_its_pre_training():
    """A Recipe run plays its pre-training before its adversarial episodes: the ETA counts
    both, at the profile's pre-training where it sets one and the config's default where it
    does not."""
    import dataclasses

    from somlab.config import RunConfig
    from somlab.reproduce import Job, job_episodes, job_seconds

    default = RunConfig().train.recipe_pretrain_episodes
    assert default > 0
    jobs = {j.key: j for j in plan("overnight")}
    som = jobs["recipe/som-vs-nom/s0"]
    assert dict(som.overrides)["train.recipe_pretrain_episodes"] == 120_000
    assert job_episodes(som) == 50_000 + 120_000
    bare = dataclasses.replace(som, overrides=(("train.log_every", 10_240),))
    assert isinstance(bare, Job) and job_episodes(bare) == 50_000 + default
    assert job_episodes(jobs["coin/som/s0"]) == 3_000_000
    assert job_episodes(jobs["eval/recipe/som-vs-nom/s0"]) == 1000  # no pre-training
    paper = {j.key: j for j in plan("paper")}["recipe/som-vs-nom/s0"]
    assert job_episodes(paper) == 1_000_000 + 500_000 + 100_000  # the profile's own phases
    yardstick = jobs["recipe/greedy-own/s0"]  # scripted: plays no pre-training
    assert job_episodes(yardstick) == 10_000
    assert yardstick.config().train.recipe_pretrain_episodes == 0
    rate = {("recipe", "som"): 100.0}
    assert job_seconds(bare, rate) == pytest.approx((50_000 + default) / 100.0, abs=10)


def test_makespan_plays_the_queue_in_order_on_the_workers():
    from somlab.reproduce import makespan, workers_for

    assert makespan([5, 3, 3, 1], 1) == 12
    assert makespan([5, 3, 3, 1], 2) == 6  # 5+1 and 3+3
    assert makespan([1, 1, 10], 2) == 11  # the long job comes last: in order, not sorted
    assert makespan([], 3) == 0
    assert workers_for([3600.0] * 48, 24) == 2
    assert workers_for([3600.0] * 49, 24) == 3
    assert workers_for([30 * 3600.0, 60.0], 24) is None  # no number of workers splits one job
    assert workers_for([], 24) == 1


def test_the_dry_run_says_the_eta_where_to_watch_and_where_the_figures_go(tmp_path):
    out = somlab(tmp_path, "reproduce", "--profile", "smoke", "--dry-run", "--workers", "2")
    assert out.returncode == 0, out.stderr[-3000:]
    text = out.stdout
    assert "ETA on this machine:" in text and "with 2 worker(s)" in text
    assert "to finish in 24 h:" in text
    assert "MLflow UI" in text
    assert f"{tmp_path.resolve() / 'figures' / 'smoke'}" in text
    lines = text.splitlines()
    # the first screen: the plan, where the figures go, the UI's address and the command
    # that serves it for this SOMLAB_HOME, what it continues; the ETA after the probe
    assert lines[0].startswith("profile smoke: ") and "queue " in lines[0]
    assert lines[1] == f"figures and REPORT.md: {tmp_path.resolve() / 'figures' / 'smoke'}"
    assert lines[2].startswith("watch: MLflow UI at http://127.0.0.1:5000/#/experiments?")
    assert f"`SOMLAB_HOME={tmp_path.resolve()} make ui`" in lines[2]
    assert lines[3] == f"nothing run yet: {len(plan('smoke'))} to go"
    assert lines.index(next(x for x in lines if x.startswith("ETA on this machine"))) > 3
    assert "?timeout" not in text
    assert not (tmp_path / "figures").exists()  # a dry run draws nothing
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "a dry run wrote files"


def test_the_throughput_probe_times_every_learned_run_and_workers_side_by_side(
    tmp_path, monkeypatch
):
    from somlab.reproduce import measure_throughput

    monkeypatch.setenv("SOMLAB_HOME", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    jobs = [j for j in plan("smoke") if j.kind == "train" and j.model in ("som", "nom")]
    measured = measure_throughput(jobs, workers=2, threads=1)
    assert set(measured.rates) == {(j.game, j.model) for j in jobs}
    assert all(rate > 0 for rate in measured.rates.values())
    assert 0 < measured.side_by_side <= 1
    assert 0 <= measured.busy <= 1


def test_a_probe_past_its_budget_takes_the_reference_rates_and_says_so(tmp_path, monkeypatch):
    from somlab.reproduce import REFERENCE_RATES, measure_throughput

    monkeypatch.setenv("SOMLAB_HOME", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    jobs = [j for j in plan("smoke") if j.kind == "train" and j.model in ("som", "nom")]
    pairs = list(dict.fromkeys((j.game, j.model) for j in jobs))
    spent = measure_throughput(jobs, workers=2, threads=1, budget_s=0)
    assert spent.assumed == pairs and not spent.probed
    assert spent.rates == {pair: REFERENCE_RATES[pair] for pair in pairs}
    notes = " ".join(spent.notes(2))
    assert "over the 0 s probe budget, not probed: coin som" in notes

    # a budget that ends during the first probe (Coin's SOM at its own batch size: over a
    # second a batch): it keeps its one timed batch, the rest are assumed, and the
    # side-by-side timing is left out
    jobs = [j for j in plan("overnight") if j.kind == "train" and j.game == "coin"]
    jobs = [j for j in jobs if j.model in ("som", "nom")][:2]
    pairs = [(j.game, j.model) for j in jobs]
    short = measure_throughput(jobs, workers=2, threads=1, read_runs=False, budget_s=0.5)
    assert short.probed == short.short == pairs[:1]
    assert short.assumed == pairs[1:]
    assert short.rates[pairs[0]] > 0 and not short.side_by_side_measured
    assert "fewer than 3 timed batches" in " ".join(short.notes(2))


def test_the_restart_line_counts_finished_resumed_and_fresh_jobs():
    from somlab.reproduce import continues_line

    jobs = plan("smoke")
    state = {jobs[0].key: "COMPLETE", jobs[1].key: "COMPLETE", jobs[2].key: "WAITING"}
    resumed = {jobs[2].key: 0.5}
    assert continues_line(jobs, state, resumed) == (
        f"2 finished, 1 resumed from their checkpoints, {len(jobs) - 3} to go"
    )
    assert continues_line(jobs, {}, {}) == f"nothing run yet: {len(jobs)} to go"


def test_the_eta_left_counts_only_what_unfinished_jobs_have_left():
    from somlab.reproduce import makespan, remaining_seconds

    seconds = {"a": 100.0, "b": 200.0, "c": 300.0, "d": 50.0}
    left = remaining_seconds(["a", "b", "c", "d"], {"a"}, {"b": 0.25, "a": 0.5}, seconds)
    assert left == [150.0, 300.0, 50.0]  # a finished; b three quarters to go
    assert makespan(left, 2) == 300.0  # b then d on one worker (200), c on the other


def test_the_plan_table_gives_the_hours_left_beside_the_hours_of_all_runs():
    from somlab.reproduce.eta import describe
    from somlab.reproduce.profiles import Job

    jobs = [Job(f"coin/som/s{s}", "train", "coin", "som", seed=s, episodes=3600) for s in (0, 1, 2)]
    state = {jobs[0].key: "COMPLETE", jobs[1].key: "RUNNING"}
    table, _ = describe(jobs, state, {("coin", "som"): 1.0}, {jobs[1].key: 0.5})
    header, row = table.splitlines()
    assert header.split()[3:] == ["episodes", "1-worker", "h", "left", "h", "left"]
    assert row.split() == ["coin", "train", "3", "10,800", "3.0", "2", "1.5"]
