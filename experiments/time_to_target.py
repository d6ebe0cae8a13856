"""Time-to-target on every game: episodes and wall clock until a model reaches a yardstick.

The trade-off between throughput and updates, judged by wall clock to skill: the same model at
several batch sizes, each trained (``somlab train``, logged to MLflow like any run) for a fixed
wall-clock budget, ``--jobs`` at a time with one torch thread each (``--threads`` to change);
then, for each fraction of the game's yardstick (SPEC §4, played by the scripted players with
the same game code), the first logged point at or above it: its episode count and wall clock.

- Coin: TOG's reward against greedy-both's.
- Recipe: NOM's pre-training crafting rate (the no-overlap variant, the whole budget spent
  pre-training) against greedy-own's.
- Door: TOG's pool's success against greedy-both's.

    .venv/bin/python experiments/time_to_target.py --game coin --batch-sizes 512,1024 --minutes 15
    .venv/bin/python experiments/time_to_target.py --game door --batch-sizes 256,512
    .venv/bin/python experiments/time_to_target.py --game door --runs 512=RUN_A,256=RUN_B

Not a test: it takes ``minutes × ceil(len(batch sizes) / jobs)`` of wall clock.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ThreadPoolExecutor

# A script's own folder is first on sys.path (Python puts it there): the experiments next
# to it import as modules, with no path of their own.
import coin_learning
import learning
from coin_learning import parse_runs, read_curves, train

from somlab import tracking

# game: (default model, metric, wall-clock metric, yardstick name, extra overrides)
TARGETS = {
    "coin": ("tog", "train/reward", "perf/wall_s", "greedy-both", []),
    "recipe": (
        "nom",
        "pretrain/recipe/win",
        "pretrain/perf/wall_s",
        "pretrain:greedy-own",
        ["train.recipe_pretrain_episodes=1000000000"],
    ),
    "door": ("tog", "door/success", "perf/wall_s", "greedy-both", []),
}


def yardstick(game: str, name: str) -> float:
    if game == "coin":
        return coin_learning.yardsticks()[name]
    return learning.yardsticks(game)[name]


def first_reaching(
    points: dict[int, dict[str, float]],
    target: float,
    key: str = "train/reward",
    wall_key: str = "perf/wall_s",
) -> tuple[int, float] | None:
    """(episodes, wall seconds) of the first logged point whose ``key`` is >= target."""
    for step, values in points.items():
        if values.get(key, float("-inf")) >= target:
            return step, values.get(wall_key, float("nan"))
    return None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--game", default="coin", choices=sorted(TARGETS))
    p.add_argument("--batch-sizes", default="256,512,1024", help="comma-separated")
    p.add_argument("--minutes", type=float, default=15.0, help="wall clock per run")
    p.add_argument("--jobs", type=int, default=2, help="runs at once (one thread each)")
    p.add_argument("--model", default="", help="default: TOG (Coin, Door), NOM (Recipe)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of each run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-every", type=int, default=4096, help="episodes between points")
    p.add_argument("--fractions", default="0.2,0.4,0.5,0.7", help="of the yardstick")
    p.add_argument("--runs", default="", help="B=RUN_ID,... : analyse these runs, train none")
    args = p.parse_args()
    try:
        fractions = [float(f) for f in args.fractions.split(",")]
        if args.runs:
            ids = {int(b): r for b, r in parse_runs(args.runs).items()}
        else:
            sizes = [int(b) for b in args.batch_sizes.split(",")]
    except ValueError as err:
        print(f"time_to_target: error: {err}", file=sys.stderr)
        return 2
    model, key, wall_key, yard_name, fixed = TARGETS[args.game]
    model = args.model or model
    tracking.setup()
    if not args.runs:

        def one(b: int) -> str:
            extra = [f"train.batch_size={b}", f"train.log_every={args.log_every}", *fixed]
            return train(model, args.minutes, args.seed, args.threads, extra, game=args.game)

        with ThreadPoolExecutor(args.jobs) as pool:
            ids = dict(zip(sizes, pool.map(one, sizes), strict=True))
    try:
        curves = read_curves(ids, label="B=", keys=(key, wall_key))
    except ValueError as err:
        print(err)
        return 2
    target = yardstick(args.game, yard_name)
    print(f"{args.game}: {key} against {yard_name} {target:.3f} (20k episodes)")
    print(f"{'B':>5} {'run':<34} {'final':>16} " + " ".join(f"{f:>17.0%}" for f in fractions))
    for b, points in sorted(curves.items()):
        run_id = ids[b]
        last_step, last = list(points.items())[-1]
        cells = []
        for f in fractions:
            hit = first_reaching(points, f * target, key, wall_key)
            cells.append(f"{hit[0]:>8} ep {hit[1]:>5.0f} s" if hit else f"{'not reached':>17}")
        final = f"{last.get(key, float('nan')):.3f} @ {last_step}"
        print(f"{b:>5} {run_id:<34} {final:>16} " + " ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
