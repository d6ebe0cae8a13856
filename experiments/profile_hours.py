"""A profile's worker-hours and wall-clock on this machine, and those of variants of it, from
one throughput probe (the dry run's, :func:`somlab.reproduce.measure_throughput`): how the
``overnight`` budgets were cut to fit 12 h. Writes nothing.

    .venv/bin/python experiments/profile_hours.py --profile overnight --workers 2 \\
        --variant recipe=150000,ablation=2 --variant recipe=100000,ablation=1
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from somlab import reproduce  # noqa: E402


def variant(base: reproduce.Profile, spec: str) -> reproduce.Profile:
    """``coin=N,recipe=N,door=N`` (episodes) and ``ablation=N`` (seeds) over ``base``."""
    episodes = dict(base.episodes)
    ablation = base.ablation_seeds
    for item in filter(None, spec.split(",")):
        key, _, value = item.partition("=")
        if key in episodes:
            episodes[key] = int(value)
        elif key == "ablation":
            ablation = int(value)
        else:
            raise SystemExit(f"profile_hours: unknown key {key!r} in --variant {spec!r}")
    return dataclasses.replace(base, episodes=episodes, ablation_seeds=ablation)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--profile", default="overnight", choices=sorted(reproduce.PROFILES))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--variant", action="append", default=[], metavar="KEY=N,...")
    args = p.parse_args()
    base = reproduce.PROFILES[args.profile]
    measured = reproduce.measure_throughput(reproduce.plan(args.profile), 1, 1, read_runs=False)
    print(f"probe: other processes at {100 * measured.busy:.0f}% of the CPUs")
    for spec in ["", *args.variant]:
        reproduce.PROFILES["_variant"] = variant(base, spec)
        seconds = [reproduce.job_seconds(j, measured.rates) for j in reproduce.plan("_variant")]
        wall = reproduce.makespan(seconds, args.workers) / 3600
        print(
            f"{spec or args.profile:<40} {len(seconds):>4} runs {sum(seconds) / 3600:6.1f} "
            f"worker-h {wall:6.1f} h with {args.workers} workers"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
