r"""Door's spread over seeds (issue #29, items 5 and 6): SOM and NOM (or, with ``--models``,
TOG, IPP and SPP) at the Door budget on more seeds than the reproduction trains, and SOM's
inference accuracy by the role the other took.

The overnight profile trains Door's SOM and NOM on seeds 0 and 1; their final success rates
have been far apart from one seed to the next (SOM 0.38 ± 0.20 at 700k). This trains more
seeds (default 2 and 3) of both, each as the queue would (``somlab train --game door --model
M --seed S`` at ``PROFILES["overnight"]``'s Door budget, log and checkpoint intervals, one
thread), and a 1000-episode ``somlab eval`` of each SOM run, whose trace has each slot's
role (:mod:`somlab.evaluate`). Point ``--home`` at the reproduction's ``SOMLAB_HOME`` and
the runs join its store: its export and report then count them as main runs (same name
rule, same budget), beside the queue's seeds. A rerun skips what is finished and continues
what was stopped (:mod:`experiments.driver`).

    .venv/bin/python experiments/door_seeds.py --home ~/somlab-runs/overnight-3m
    .venv/bin/python experiments/door_seeds.py --home ~/somlab-runs/overnight-3m --report
    .venv/bin/python experiments/door_seeds.py --home /tmp/ds --seeds 0 --episodes 64 \
        --log-every 32 --eval-episodes 16

``--report`` trains nothing. It prints, over every Door main run at this budget in the store
(the queue's and these), each model's final ``door/success`` per seed (the mean of the
last 10% of its points) with the 90% t interval over seeds (the report's), SOM less each other model
paired by seed,
and, from SOM's evaluation traces, the accuracy of SOM's final estimate about a goer, a
sitter and a partner that did neither (:func:`analysis.mechanism.door_accuracy_by_role`).

Not a test: each 400k-episode SOM run takes 30–70 min on one core of this machine.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from analysis.stats import CONFIDENCE, final_value  # noqa: E402
from experiments.driver import Planned, cell, client_of, latest_run, somlab, train_all  # noqa: E402
from somlab.reproduce import PROFILES  # noqa: E402

MODELS = ("som", "nom", "tog", "ipp", "spp")
DEFAULT_MODELS = ("som", "nom")
PROFILE = PROFILES["overnight"]


def plan(args: argparse.Namespace) -> list[Planned]:
    sets = [
        f"train.log_every={args.log_every}",
        f"train.checkpoint_every={args.checkpoint_every}",
        "train.threads=1",
    ]
    out = []
    for seed in args.seeds:
        for model in args.models:
            argv = ["train", "--game", "door", "--model", model, "--seed", str(seed)]
            argv += ["--episodes", str(args.episodes)]
            for item in sets:
                argv += ["--set", item]
            query = f"params.episodes = '{args.episodes}'"
            out.append(Planned("door", f"{model}-s{seed}", query, tuple(argv)))
    return out


def evaluate_all(args: argparse.Namespace) -> None:
    """A ``somlab eval`` of each finished SOM run of the plan that has no finished one."""
    client = client_of(args.home)
    logs = args.home / "logs" / "door_seeds"
    for planned in plan(args):
        if not planned.name.startswith("som-"):
            continue
        run = latest_run(client, planned)
        if run is None or run.info.status != "FINISHED":
            continue
        evals = client.search_runs(
            [run.info.experiment_id],
            f"tags.`somlab.type` = 'eval' and tags.`somlab.source_run` = '{run.info.run_id}'"
            " and attributes.status = 'FINISHED'",
        )
        if evals:
            continue
        print(f"eval of {planned.name} ({run.info.run_id}) ...", end=" ", flush=True)
        argv = ["eval", run.info.run_id, "--episodes", str(args.eval_episodes)]
        code = somlab(args.home, argv, logs / f"{planned.name}-eval.log")
        print("done" if code == 0 else f"exit {code}", flush=True)
        if code != 0:
            raise SystemExit(code)


def report(args: argparse.Namespace) -> None:
    os.environ["SOMLAB_HOME"] = str(args.home)
    os.environ.pop("MLFLOW_TRACKING_URI", None)
    from analysis.mechanism import door_accuracy_by_role
    from analysis.runs import train_runs
    from somlab import tracking

    runs = train_runs("door")
    runs = runs[runs["model"].isin(MODELS) & (runs["episodes"] == args.episodes)]
    if runs.empty:
        print(f"no finished Door runs of SOM or NOM at {args.episodes:,} episodes in {args.home}")
        return
    history = tracking.metric_history(list(runs["run_id"]), ["door/success"])
    final: dict[tuple[str, int], float] = {}
    for row in runs.itertuples():
        points = history[history["run_id"] == row.run_id].sort_values("step")
        final[(row.model, int(row.seed))] = final_value(points["value"].to_numpy())
    seeds = sorted({s for _, s in final})
    cols = "".join(f"{'s' + str(s):>8}" for s in seeds)
    print(
        f"\nDoor: final door/success (the mean of the last 10% of its points) at "
        f"{args.episodes:,} episodes, {len(final)} runs; {CONFIDENCE:.0%} t interval over seeds"
    )
    print(f"{'model':<10}{cols}{'mean':>9} {'interval':>17}")
    present = [m for m in MODELS if any(k[0] == m for k in final)]
    for model in present:
        vals = [final.get((model, s), math.nan) for s in seeds]
        per = "".join(f"{v:>8.3f}" if math.isfinite(v) else f"{'-':>8}" for v in vals)
        print(f"{model:<10}{per}{cell(vals)}")
    for other in present:
        if other == "som":
            continue
        diffs = [final.get(("som", s), math.nan) - final.get((other, s), math.nan) for s in seeds]
        per = "".join(f"{v:>+8.3f}" if math.isfinite(v) else f"{'-':>8}" for v in diffs)
        print(f"{'SOM-' + other.upper():<10}{per}{cell(diffs)}")

    evals = tracking.runs_frame("door", run_type="eval", status="FINISHED")
    print("\nSOM's final estimate about the other, by the role the other took (eval traces):")
    print(f"{'run':<10}{'episodes':>9}  accuracy about a goer / a sitter / neither (rows)")
    for row in runs[runs["model"] == "som"].sort_values("seed").itertuples():
        mine = evals[evals.get("tags.somlab.source_run", "") == row.run_id] if len(evals) else []
        if len(mine) == 0:
            print(f"som-s{row.seed:<6}{'-':>9}  no finished evaluation")
            continue
        eval_id = mine.sort_values("start_time").iloc[-1]["run_id"]
        trace = tracking.load_table(eval_id, "eval_trace.json")
        table = door_accuracy_by_role(trace)
        parts = [
            f"{table.loc[r, 'accuracy']:.3f} ({int(table.loc[r, 'episodes'])})"
            if r in table.index
            else "-"
            for r in ("goer", "sitter", "neither")
        ]
        print(f"som-s{row.seed:<6}{trace['episode'].nunique():>9}  {' / '.join(parts)}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--home", type=Path, required=True, help="the SOMLAB_HOME of the runs")
    p.add_argument("--seeds", default="2,3", help="comma-separated (default 2,3)")
    p.add_argument(
        "--models",
        default=",".join(DEFAULT_MODELS),
        help=f"comma-separated, of {', '.join(MODELS)} (default {','.join(DEFAULT_MODELS)})",
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=PROFILE.episodes_of("door"),
        help="episodes per run (default: the overnight profile's Door budget)",
    )
    p.add_argument("--log-every", type=int, default=PROFILE.overrides["train.log_every"])
    p.add_argument(
        "--checkpoint-every", type=int, default=PROFILE.overrides["train.checkpoint_every"]
    )
    p.add_argument("--eval-episodes", type=int, default=PROFILE.eval_episodes)
    p.add_argument("--report", action="store_true", help="print the tables; train nothing")
    args = p.parse_args()
    try:
        args.seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        p.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    args.models = args.models.split(",")
    bad = [m for m in args.models if m not in MODELS]
    if bad:
        p.error(f"unknown model {bad[0]!r} (of {', '.join(MODELS)})")
    if min(args.episodes, args.log_every, args.checkpoint_every, args.eval_episodes) < 1:
        p.error("--episodes, --log-every, --checkpoint-every and --eval-episodes must be >= 1")
    if min(args.seeds) < 0:
        p.error("--seeds must be >= 0")
    args.home = args.home.expanduser().resolve()
    args.home.mkdir(parents=True, exist_ok=True)
    if not args.report:
        train_all(args.home, plan(args), args.home / "logs" / "door_seeds")
        evaluate_all(args)
    report(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
