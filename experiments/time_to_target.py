"""Time-to-target on Coin: episodes and wall clock until TOG reaches fractions of greedy-both.

Issue #3 asks for the trade-off between throughput and updates: the same model at several
batch sizes, each trained (``somlab train``, logged to MLflow like any run) for a fixed
wall-clock budget with one torch thread, ``--jobs`` at a time; then, for each fraction of the
scripted greedy-both reward (SPEC §4 yardstick, computed by the game code), the first logged
point at or above it: its episode count and ``perf/wall_s``. Runs already made can be read
back instead (``--runs B=RUN_ID,...``).

    .venv/bin/python experiments/time_to_target.py --batch-sizes 256,1024 --minutes 15 --jobs 2
    .venv/bin/python experiments/time_to_target.py --runs 512=RUN_A,256=RUN_B,1024=RUN_C

Not a test: it takes ``minutes × ceil(len(batch sizes) / jobs)`` of wall clock.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from coin_learning import parse_runs, read_curves, train, yardsticks  # noqa: E402

from somlab import tracking  # noqa: E402


def first_reaching(points: dict[int, dict[str, float]], target: float) -> tuple[int, float] | None:
    """(episodes, wall seconds) of the first logged point whose reward is >= target."""
    for step, values in points.items():
        if values.get("train/reward", float("-inf")) >= target:
            return step, values.get("perf/wall_s", float("nan"))
    return None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch-sizes", default="256,512,1024", help="comma-separated")
    p.add_argument("--minutes", type=float, default=15.0, help="wall clock per run")
    p.add_argument("--jobs", type=int, default=2, help="runs at once (one thread each)")
    p.add_argument("--model", default="tog")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-every", type=int, default=4096, help="episodes between points")
    p.add_argument("--fractions", default="0.2,0.3,0.4,0.5,0.7", help="of greedy-both")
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
    tracking.setup()
    if not args.runs:

        def one(b: int) -> str:
            extra = [f"train.batch_size={b}", f"train.log_every={args.log_every}"]
            return train(args.model, args.minutes, args.seed, 1, extra)

        with ThreadPoolExecutor(args.jobs) as pool:
            ids = dict(zip(sizes, pool.map(one, sizes), strict=True))
    try:
        curves = read_curves(ids, label="B=")
    except ValueError as err:
        print(err)
        return 2
    greedy_both = yardsticks()["greedy-both"]
    print(f"greedy-both mean reward (20k episodes): {greedy_both:.2f}")
    print(f"{'B':>5} {'run':<34} {'final':>16} " + " ".join(f"{f:>17.0%}" for f in fractions))
    for b, points in sorted(curves.items()):
        run_id = ids[b]
        last_step, last = list(points.items())[-1]
        cells = []
        for f in fractions:
            hit = first_reaching(points, f * greedy_both)
            cells.append(f"{hit[0]:>8} ep {hit[1]:>5.0f} s" if hit else f"{'not reached':>17}")
        final = f"{last['train/reward']:.2f} @ {last_step}"
        print(f"{b:>5} {run_id:<34} {final:>16} " + " ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
