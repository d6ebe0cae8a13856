"""A profile's worker-hours and wall-clock on this machine, and those of variants of it: how
the ``overnight`` budgets were cut to fit 12 h. The rates come from one throughput probe (the
dry run's, :func:`somlab.reproduce.measure_throughput`) or, with ``--rates-from EXPORT``, from
the training rates an export's runs logged (the median of each run's log intervals, then the
mean over seeds; a Recipe pairing at the harmonic mean of its two models' rates, since each
batch steps both). Writes nothing.

    .venv/bin/python experiments/profile_hours.py --profile overnight --workers 2 \\
        --rates-from docs/results/overnight/export \\
        --variant door=300000 --variant ablation=1,ninf.coin=1000000

A variant is ``KEY=N,...`` over the profile: ``coin``/``recipe``/``door`` (a game's episodes),
``ablation`` (seeds), ``ablation_episodes``, ``ninf.GAME`` (the sweep's episodes),
``ninf_seeds.GAME``, ``pretrain`` (Recipe's pre-training episodes), ``seeds.GAME``,
``MODEL.GAME`` (a model's own episodes on a game, e.g. ``tog.coin=700000``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from somlab import reproduce  # noqa: E402
from somlab.config import LEARNED_MODELS  # noqa: E402


def variant(base: reproduce.Profile, spec: str) -> reproduce.Profile:
    """``spec`` (see the module docstring) over ``base``."""
    episodes = dict(base.episodes)
    seeds = (
        dict(base.seeds) if isinstance(base.seeds, dict) else dict.fromkeys(episodes, base.seeds)
    )
    ninf = dict(base.ninf_episodes)
    ninf_seeds = dict(base.ninf_seeds) if isinstance(base.ninf_seeds, dict) else {}
    model_episodes = {g: dict(m) for g, m in base.model_episodes.items()}
    game_overrides = {g: dict(o) for g, o in base.game_overrides.items()}
    changes: dict[str, object] = {}
    for item in filter(None, spec.split(",")):
        key, _, value = item.partition("=")
        n = int(value)
        head, _, game = key.partition(".")
        if key in episodes:
            episodes[key] = n
        elif key == "ablation":
            changes["ablation_seeds"] = n
        elif key == "ablation_episodes":
            changes["ablation_episodes"] = n
        elif key == "pretrain":
            game_overrides.setdefault("recipe", {})["train.recipe_pretrain_episodes"] = n
        elif head == "ninf" and game in episodes:
            ninf[game] = n
        elif head == "ninf_seeds" and game in episodes:
            ninf_seeds[game] = n
        elif head == "seeds" and game in episodes:
            seeds[game] = n
        elif head in LEARNED_MODELS and game in episodes:
            model_episodes.setdefault(game, {})[head] = n
        else:
            raise SystemExit(f"profile_hours: unknown key {key!r} in --variant {spec!r}")
    return dataclasses.replace(
        base,
        episodes=episodes,
        seeds=seeds,
        ninf_episodes=ninf,
        ninf_seeds=ninf_seeds or base.ninf_seeds,
        model_episodes=model_episodes,
        game_overrides=game_overrides,
        **changes,
    )


def export_rates(folder: str) -> dict[tuple[str, str], float]:
    """Episodes per second per (game, model) of an export's main runs of each model playing
    itself (the report's ``som-slower`` reading)."""
    from analysis.claims.base import Measurements
    from analysis.runs import GAMES, MODELS, RATE_KEY
    from analysis.source import ExportSource, use_source
    from analysis.stats import median_value

    rates = {}
    with use_source(ExportSource(folder)):
        m = Measurements()
        for game in GAMES:
            for model in MODELS:
                found, _ = m.final(game, model, RATE_KEY, median_value)
                if found is not None:
                    rates[(game, model)] = found.mean
    return rates


def job_seconds(job: reproduce.Job, rates: dict[tuple[str, str], float]) -> float:
    """A job's seconds at ``rates``: a Recipe pairing at the harmonic mean of its models'."""
    if job.kind == "train" and job.opponent and (job.game, job.opponent) in rates:
        a, b = rates.get((job.game, job.model), 100.0), rates[(job.game, job.opponent)]
        rate = 2 / (1 / a + 1 / b)
        return reproduce.job_episodes(job) / rate + reproduce.RUN_OVERHEAD_S
    return reproduce.job_seconds(job, rates)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--profile", default="overnight", choices=sorted(reproduce.PROFILES))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--rates-from", metavar="EXPORT", help="read the rates from an export")
    p.add_argument("--by-game", action="store_true", help="also the worker-hours per game")
    p.add_argument("--variant", action="append", default=[], metavar="KEY=N,...")
    args = p.parse_args()
    base = reproduce.PROFILES[args.profile]
    if args.rates_from:
        rates = export_rates(args.rates_from)
        print(
            f"rates from {args.rates_from}: "
            + ", ".join(f"{g}/{m} {r:.0f}" for (g, m), r in sorted(rates.items()))
        )
    else:
        measured = reproduce.measure_throughput(reproduce.plan(args.profile), 1, 1, read_runs=False)
        rates = measured.rates
        print(f"probe: other processes at {100 * measured.busy:.0f}% of the CPUs")
    for spec in ["", *args.variant]:
        reproduce.PROFILES["_variant"] = variant(base, spec)
        jobs = reproduce.plan("_variant")
        seconds = [job_seconds(j, rates) for j in jobs]
        wall = reproduce.makespan(seconds, args.workers) / 3600
        print(
            f"{spec or args.profile:<48} {len(seconds):>4} runs {sum(seconds) / 3600:6.1f} "
            f"worker-h {wall:6.1f} h with {args.workers} workers"
        )
        if args.by_game:
            for game in ("coin", "recipe", "door"):
                hours = sum(s for j, s in zip(jobs, seconds, strict=True) if j.game == game)
                print(f"    {game:<8}{hours / 3600:6.1f} worker-h")
    return 0


if __name__ == "__main__":
    sys.exit(main())
