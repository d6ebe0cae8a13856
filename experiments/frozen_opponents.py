r"""Does inference pay against Recipe opponents that leave room for it? (issue #29, item 3)

SOM, TOG and NOM train in slot 0 against opponents in slot 1 that do not learn (not the
paper's setting, where both learn), and against the paper's own for control:

- ``doubled-first``: the scripted player that first collects the type its recipe needs two
  copies of (``somlab.games.scripted.BOUNDS``), so that half the time it leaves the scarce
  item to an agent that goes for it (``--opponent doubled-first``);
- ``nom-frozen``: the NOM that pre-training made, frozen from then on
  (``train.opponent_learns=false``; the paper's "first 100k episodes not trained", for the
  whole run);
- ``nom``: NOM learning too, the paper's setting (the control).

Every run is an MLflow run in ``--home`` (its ``SOMLAB_HOME``), one ``somlab train``
process at a time, with ``--set train.threads=1``, at the overnight profile's Recipe budget
(``somlab.reproduce.PROFILES["overnight"]``: 50k adversarial episodes after 120k of
pre-training) unless ``--episodes`` / ``--pretrain`` lower it. A run already FINISHED at
this budget is skipped, a KILLED one continues from its checkpoint (``somlab train
--resume``), so an interrupted experiment continues where it stopped. Then it prints slot
0's final win rate (``recipe/win``, the mean of the last 10% of its points) per model and
opponent with a t interval over the seeds, and SOM−NOM and TOG−NOM paired by seed.

    .venv/bin/python experiments/frozen_opponents.py --home ~/somlab-frozen
    .venv/bin/python experiments/frozen_opponents.py --home ~/somlab-frozen --report
    .venv/bin/python experiments/frozen_opponents.py --home ~/somlab-frozen --report \
        --figure docs/results/frozen-opponents/recipe_win.png
    .venv/bin/python experiments/frozen_opponents.py --home /tmp/fo --seeds 1 \
        --episodes 2048 --pretrain 2048 --log-every 512
    .venv/bin/python experiments/frozen_opponents.py --time 3

``--report`` prints the table and trains nothing.

Not a test: 9 configurations × 2 seeds of 170k episodes each. ``--time N`` trains nothing
and writes nothing: it times N adversarial batches of each configuration at one thread (after
two untimed ones, compiled as the full run would be) and says how busy the CPUs were.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from analysis.stats import CONFIDENCE, final_value  # noqa: E402
from experiments.driver import Planned, cell, client_of, latest_run, train_all  # noqa: E402
from somlab.config import RunConfig, apply_overrides  # noqa: E402
from somlab.reproduce import PROFILES  # noqa: E402

MODELS = ("som", "tog", "nom")
OPPONENTS = {
    "doubled-first": ("doubled-first", []),
    "nom-frozen": ("nom", ["train.opponent_learns=false"]),
    "nom": ("nom", []),
}
"""Each opponent's label: its ``--opponent`` and its ``--set`` overrides."""
PROFILE = PROFILES["overnight"]
KEYS = ("recipe/win", "recipe/win_opponent", "som/inference_acc")


@dataclass(frozen=True)
class Job:
    model: str
    opponent: str  # a label of OPPONENTS
    seed: int

    def sets(self, args: argparse.Namespace) -> list[str]:
        return [
            f"train.recipe_pretrain_episodes={args.pretrain}",
            f"train.log_every={args.log_every}",
            f"train.checkpoint_every={args.checkpoint_every}",
            "train.threads=1",
            *OPPONENTS[self.opponent][1],
        ]

    def config(self, args: argparse.Namespace) -> RunConfig:
        base = RunConfig(
            game="recipe",
            model=self.model,
            opponent=OPPONENTS[self.opponent][0],
            seed=self.seed,
            episodes=args.episodes,
        )
        return apply_overrides(base, self.sets(args))

    def argv(self, args: argparse.Namespace) -> list[str]:
        out = ["train", "--game", "recipe", "--model", self.model]
        out += ["--opponent", OPPONENTS[self.opponent][0], "--seed", str(self.seed)]
        out += ["--episodes", str(args.episodes)]
        for item in self.sets(args):
            out += ["--set", item]
        return out


def planned(job: Job, args: argparse.Namespace) -> Planned:
    """``job`` as the driver trains it, found in the store at this budget."""
    config = job.config(args)
    query = (
        f"params.episodes = '{config.episodes}'"
        f" and params.`train.recipe_pretrain_episodes` = '{args.pretrain}'"
    )
    return Planned("recipe", config.run_name, query, tuple(job.argv(args)))


def latest(client, job: Job, args: argparse.Namespace):
    return latest_run(client, planned(job, args))


def finals(client, jobs: list[Job], args: argparse.Namespace) -> dict[Job, dict[str, float]]:
    """Each FINISHED job's final values of :data:`KEYS`."""
    out: dict[Job, dict[str, float]] = {}
    for job in jobs:
        run = latest(client, job, args)
        if run is None or run.info.status != "FINISHED":
            continue
        values = {}
        for key in KEYS:
            points = sorted(client.get_metric_history(run.info.run_id, key), key=lambda m: m.step)
            values[key] = final_value([m.value for m in points])
        out[job] = values
    return out


def report(jobs: list[Job], args: argparse.Namespace) -> None:
    got = finals(client_of(args.home), jobs, args)
    seeds = sorted({j.seed for j in jobs})
    models = sorted({j.model for j in jobs}, key=MODELS.index)
    opponents = [o for o in OPPONENTS if any(j.opponent == o for j in jobs)]
    print(
        f"\nslot 0's final win rate (recipe/win, the mean of the last 10% of its points) after "
        f"{args.episodes:,} adversarial episodes ({args.pretrain:,} of pre-training), "
        f"{len(got)} of {len(jobs)} runs finished; the interval is the {CONFIDENCE:.0%} t "
        "interval over seeds"
    )
    seed_cols = "".join(f"{'s' + str(s):>8}" for s in seeds)
    print(
        f"{'opponent':<15}{'model':<6}{seed_cols}{'mean':>9} {'interval':>17}"
        "  opponent's win, SOM's inference accuracy (means)"
    )
    for opp in opponents:
        for model in models:
            vals = [got.get(Job(model, opp, s), {}).get("recipe/win", math.nan) for s in seeds]
            per_seed = "".join(f"{v:>8.3f}" if math.isfinite(v) else f"{'-':>8}" for v in vals)
            rest = [got.get(Job(model, opp, s)) for s in seeds]
            opp_win = [r["recipe/win_opponent"] for r in rest if r]
            acc = [
                r["som/inference_acc"] for r in rest if r and math.isfinite(r["som/inference_acc"])
            ]
            extra = f"  {sum(opp_win) / len(opp_win):.3f}" if opp_win else "  -"
            if acc:
                extra += f", {sum(acc) / len(acc):.3f}"
            print(f"{opp:<15}{model:<6}{per_seed}{cell(vals)}{extra}")
    print("\npaired by seed (slot 0's win rate, model - NOM against the same opponent):")
    print(f"{'opponent':<15}{'pair':<10}{seed_cols}{'mean':>9} {'interval':>17}")
    for opp in opponents:
        for model in [m for m in models if m != "nom"]:
            diffs = []
            for s in seeds:
                a, b = got.get(Job(model, opp, s)), got.get(Job("nom", opp, s))
                diffs.append(a["recipe/win"] - b["recipe/win"] if a and b else math.nan)
            per_seed = "".join(f"{v:>+8.3f}" if math.isfinite(v) else f"{'-':>8}" for v in diffs)
            print(f"{opp:<15}{model.upper() + '-NOM':<10}{per_seed}{cell(diffs)}")


def figure(jobs: list[Job], args: argparse.Namespace, out: Path) -> None:
    """Slot 0's ``recipe/win`` against adversarial episodes, one panel per opponent, each
    model's mean over the seeds with its ± std band (:mod:`analysis.plotting`'s styles),
    written to ``out`` (PNG)."""
    import numpy as np

    from analysis.plotting import MODEL_STYLE, X_LABEL_RECIPE, draw_band, new_figure, styled
    from analysis.stats import RunCurve, band

    client = client_of(args.home)
    opponents = [o for o in OPPONENTS if any(j.opponent == o for j in jobs)]
    models = [m for m in MODELS if any(j.model == m for j in jobs)]

    @styled
    def draw() -> None:
        fig = new_figure(len(opponents), sharey=True)
        for ax, opp in zip(fig.axes, opponents, strict=True):
            for model in models:
                curves = []
                for job in (j for j in jobs if j.opponent == opp and j.model == model):
                    run = latest(client, job, args)
                    if run is None or run.info.status != "FINISHED":
                        continue
                    points = sorted(
                        client.get_metric_history(run.info.run_id, "recipe/win"),
                        key=lambda m: m.step,
                    )
                    steps = np.array([m.step for m in points], dtype=float)
                    values = np.array([m.value for m in points])
                    curves.append(RunCurve(run.info.run_id, job.seed, steps, values))
                if curves:
                    draw_band(
                        ax, band(curves), f"{model.upper()} ({len(curves)})", MODEL_STYLE[model]
                    )
            ax.set_title(f"slot 1: {opp}")
            ax.set_ylim(-0.02, 1.02)
            ax.set_ylabel("slot 0's win fraction")
            ax.set_xlabel(X_LABEL_RECIPE)
            ax.legend(loc="lower right")
        fig.savefig(out, dpi=150)

    draw()
    print(f"wrote {out}")


def time_batches(args: argparse.Namespace) -> None:
    """Episodes/s of ``args.time`` adversarial batches of every configuration, one thread."""
    import torch

    sys.path.insert(0, str(REPO / "benchmarks"))
    from throughput import TrainerBench, measure

    from somlab.train import make_backend

    torch.set_num_threads(1)
    print(
        f"adversarial batches at one thread ({args.time} timed after 2 untimed each; "
        f"compiled as a run of {args.pretrain + args.episodes:,} episodes is); 'busy': the share "
        "of the CPUs other processes used meanwhile"
    )
    print(f"{'opponent':<15}{'model':<6}{'batch':>6}{'s/batch':>9}{'episodes/s':>12}{'busy':>7}")
    for opp, (opponent, sets) in OPPONENTS.items():
        for model in MODELS:
            over = [
                f"opponent={opponent}",
                f"episodes={args.episodes}",
                f"train.recipe_pretrain_episodes={args.pretrain}",
                "train.threads=1",
                *sets,
            ]
            bench = TrainerBench("recipe", model, over)
            if not bench.config.train.opponent_learns:  # as the Trainer plays the phase
                bench.backend = make_backend(bench.agents, bench.config, None, (1,))
            m = measure(bench, warmup=2, repeats=1, batches=args.time, retries=0)
            seconds = m.batch_s()[0]
            print(
                f"{opp:<15}{model:<6}{bench.batch_size:>6}{seconds:>9.2f}"
                f"{bench.batch_size / seconds:>12.0f}{max(m.busy):>7.0%}",
                flush=True,
            )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--home", type=Path, help="the SOMLAB_HOME of the runs (required unless --time)")
    p.add_argument("--seeds", type=int, default=2, help="seeds 0..N-1 (default 2)")
    p.add_argument(
        "--models", default=",".join(MODELS), help="slot 0's models (default som,tog,nom)"
    )
    p.add_argument(
        "--opponents", default=",".join(OPPONENTS), help=f"of {', '.join(OPPONENTS)} (default all)"
    )
    recipe = PROFILE.game_overrides["recipe"]
    p.add_argument(
        "--episodes",
        type=int,
        default=PROFILE.episodes_of("recipe"),
        help="adversarial episodes per run (default: the overnight profile's)",
    )
    p.add_argument(
        "--pretrain",
        type=int,
        default=recipe["train.recipe_pretrain_episodes"],
        help="pre-training episodes (default: the overnight profile's)",
    )
    p.add_argument("--log-every", type=int, default=PROFILE.overrides["train.log_every"])
    p.add_argument(
        "--checkpoint-every", type=int, default=PROFILE.overrides["train.checkpoint_every"]
    )
    p.add_argument("--report", action="store_true", help="print the table; train nothing")
    p.add_argument(
        "--figure", type=Path, default=None, metavar="PNG", help="with --report: draw the curves"
    )
    p.add_argument("--time", type=int, default=0, metavar="N", help="time N batches of each")
    args = p.parse_args()
    models = args.models.split(",")
    opponents = args.opponents.split(",")
    bad = [m for m in models if m not in MODELS] + [o for o in opponents if o not in OPPONENTS]
    if bad:
        p.error(f"unknown model or opponent {bad[0]!r}")
    if (
        min(args.seeds, args.episodes, args.log_every, args.checkpoint_every) < 1
        or args.pretrain < 0
    ):
        p.error("--seeds, --episodes, --log-every and --checkpoint-every must be >= 1")
    if args.time:
        time_batches(args)
        return 0
    if args.home is None:
        p.error("--home is required (the SOMLAB_HOME of the runs)")
    args.home = args.home.expanduser().resolve()
    args.home.mkdir(parents=True, exist_ok=True)
    jobs = [Job(m, o, s) for s in range(args.seeds) for o in opponents for m in models]
    if not args.report:
        logs = args.home / "logs" / "frozen_opponents"
        train_all(args.home, [planned(j, args) for j in jobs], logs)
    report(jobs, args)
    if args.figure is not None:
        figure(jobs, args, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
