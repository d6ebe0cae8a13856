"""One learning-efficiency probe: a Coin training run for a wall-clock budget, without MLflow.

Prints (and appends to ``--log``) reward, Self/Other/Neither coins and policy entropy at
every logged point, so settings can be compared at equal episodes. The tables in
docs/DECISIONS.md come from runs of this script, two at a time, e.g.

    .venv/bin/python experiments/coin_sweep.py --name b512 --minutes 8 --model tog \
        --set train.batch_size=512

Not a test and not a tracked run: real runs go through ``somlab train``.
"""

from __future__ import annotations

import argparse
import sys
import time

from somlab.config import LEARNED_MODELS, ConfigError, RunConfig, apply_overrides
from somlab.train import Trainer

KEYS = ("train/reward", "coin/self", "coin/other", "coin/neither", "losses/entropy")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--name", required=True, help="label of this setting")
    p.add_argument("--minutes", type=float, default=8.0, help="wall-clock budget")
    p.add_argument("--model", default="tog", choices=LEARNED_MODELS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--log", default=None, help="also append the lines to this file")
    args = p.parse_args()
    try:
        config = apply_overrides(
            RunConfig(game="coin", model=args.model, seed=args.seed, episodes=10**9),
            ["train.threads=1", f"train.time_limit_s={args.minutes * 60}", *args.set],
        )
    except ConfigError as err:
        print(f"coin_sweep: error: {err}", file=sys.stderr)
        return 2
    out = open(args.log, "a") if args.log else None
    t0 = time.perf_counter()

    def log(metrics: dict[str, float], step: int) -> None:
        values = " ".join(f"{k.split('/')[-1]}={metrics[k]:.2f}" for k in KEYS if k in metrics)
        line = f"{args.name} {step} t={time.perf_counter() - t0:.0f}s {values}"
        print(line, flush=True)
        if out is not None:
            print(line, file=out, flush=True)

    Trainer(config, log=log).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
