"""Does it learn? TOG, NOM and SOM on Coin, each for a fixed wall-clock budget.

Trains the three models with the default config (the one the core issue asks to learn),
each as a normal MLflow-logged run (``somlab train``), by default one at a time with the
whole machine (``--jobs 1``, ``--threads`` = the CPU count), then prints every run's curve
and the SPEC §4 yardsticks computed with the same game code (scripted greedy-both,
greedy-own, random), with the ratios the issue asks for: TOG / greedy-both, NOM /
greedy-own, SOM vs NOM at the same number of episodes.

    .venv/bin/python experiments/coin_learning.py --minutes 30            # 90 minutes
    .venv/bin/python experiments/coin_learning.py --jobs 2 --threads 1    # side by side
    .venv/bin/python experiments/coin_learning.py --runs nom=RUN_ID,som=RUN_ID  # read back

Not a test: it takes ``minutes × ceil(models / jobs)`` of wall clock. ``--runs`` reads runs
already made (e.g. each trained alone with the whole machine) instead of training them.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import torch

from somlab import tracking
from somlab.games import make
from somlab.games.scripted import play_scripted


def yardsticks(episodes: int = 20_000, seed: int = 123) -> dict[str, float]:
    out = {}
    for name in ("random", "greedy-own", "greedy-both", "greedy-all"):
        game = make("coin", batch_size=episodes, seed=seed)
        gen = torch.Generator().manual_seed(seed)
        out[name] = play_scripted(game, (name, name), gen)["reward"].mean().item()
    return out


def train(
    model: str,
    minutes: float,
    seed: int,
    threads: int,
    extra: list[str],
    game: str = "coin",
    opponent: str = "",
) -> str:
    """One ``somlab train`` run for ``minutes`` of wall clock (Recipe: pre-training
    included); returns its MLflow run id."""
    cmd = [
        sys.executable,
        "-m",
        "somlab.cli",
        "train",
        "--game",
        game,
        "--model",
        model,
        "--seed",
        str(seed),
        "--episodes",
        "100000000",
        "--set",
        f"train.time_limit_s={minutes * 60}",
        "--set",
        f"train.threads={threads}",
        "--set",
        "train.log_every=20000",
        "--set",
        "train.checkpoint_every=200000",
    ]
    if opponent:
        cmd += ["--opponent", opponent]
    for item in extra:
        cmd += ["--set", item]
    env = dict(os.environ, TQDM_MININTERVAL="30")
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    match = re.search(r"run id: (\w+)", out.stdout)
    if out.returncode != 0 or not match:
        raise RuntimeError(f"{model} failed:\n{out.stderr[-2000:]}")
    return match.group(1)


COIN_KEYS = (
    "train/reward",
    "coin/self",
    "coin/other",
    "coin/neither",
    "som/inference_acc",
    "perf/wall_s",
)


def curve(run_id: str, keys: tuple[str, ...] = COIN_KEYS) -> dict[int, dict[str, float]]:
    """``{episodes: {metric: value}}`` of a run's logged points, for ``keys`` (read by
    :func:`somlab.tracking.metric_history`)."""
    frame = tracking.metric_history([run_id], list(keys))
    points: dict[int, dict[str, float]] = {}
    for step, key, value in zip(frame["step"], frame["key"], frame["value"], strict=True):
        points.setdefault(int(step), {})[key] = float(value)
    return dict(sorted(points.items()))


def read_curves(ids: dict, label: str = "", keys: tuple[str, ...] = COIN_KEYS) -> dict:
    """``{key: curve(run id)}``; ValueError naming the first run with no logged point (a
    wrong or shortened id), so that a script stops before it plays the yardsticks."""
    curves = {key: curve(run_id, keys) for key, run_id in ids.items()}
    for key, points in curves.items():
        if not points:
            raise ValueError(
                f"run {ids[key]} ({label}{key}) has no logged point (give the full run id)"
            )
    return curves


def parse_runs(text: str) -> dict[str, str]:
    """``key=RUN_ID,key=RUN_ID`` -> {key: run id}; ValueError on an item without ``=``."""
    pairs = [item.split("=", 1) for item in text.split(",")]
    if any(len(pair) != 2 for pair in pairs):
        raise ValueError(f"expected key=RUN_ID pairs separated by commas, got {text!r}")
    return dict(pairs)


def runs_argument(parser: argparse.ArgumentParser, text: str) -> dict[str, str]:
    """:func:`parse_runs` of a ``--runs`` value; a bad one ends the script (status 2)."""
    try:
        return parse_runs(text)
    except ValueError:
        parser.error("--runs takes model=RUN_ID pairs separated by commas")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=30.0, help="wall clock per run")
    p.add_argument("--jobs", type=int, default=1, help="runs at once")
    p.add_argument(
        "--threads",
        type=int,
        default=len(os.sched_getaffinity(0)),
        help="torch threads of each run (default: the CPUs this process may use)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--models", default="tog,nom,som")
    p.add_argument("--set", action="append", default=[], help="extra config override")
    p.add_argument(
        "--runs", default="", help="model=RUN_ID,... : read these runs instead of training"
    )
    args = p.parse_args()
    tracking.setup()
    if args.runs:
        ids = runs_argument(p, args.runs)
    else:
        models = args.models.split(",")
        with ThreadPoolExecutor(args.jobs) as pool:
            run = lambda m: train(m, args.minutes, args.seed, args.threads, args.set)  # noqa: E731
            ids = dict(zip(models, pool.map(run, models), strict=True))
    try:
        curves = read_curves(ids)
    except ValueError as err:
        print(err)
        return 2
    ys = yardsticks()
    print("yardsticks (20k episodes):", {k: round(v, 2) for k, v in ys.items()})
    for model, points in curves.items():
        print(f"\n{model} run {ids[model]}")
        print(
            f"{'episodes':>10} {'wall_s':>7} {'reward':>7} {'self':>5} {'other':>5} "
            f"{'neither':>7} {'inf_acc':>7}"
        )
        for step, v in points.items():
            print(
                f"{step:>10} {v.get('perf/wall_s', float('nan')):>7.0f} "
                f"{v.get('train/reward', float('nan')):>7.2f} {v.get('coin/self', 0):>5.2f} "
                f"{v.get('coin/other', 0):>5.2f} {v.get('coin/neither', 0):>7.2f} "
                f"{v.get('som/inference_acc', float('nan')):>7.2f}"
            )

    def final(m: str) -> float:
        return list(curves[m].values())[-1]["train/reward"] if m in curves else float("nan")

    print()
    if "tog" in curves:
        print(
            f"TOG final {final('tog'):.2f} = {final('tog') / ys['greedy-both']:.1%} of "
            f"greedy-both {ys['greedy-both']:.2f} (target 70%)"
        )
    if "nom" in curves:
        print(
            f"NOM final {final('nom'):.2f} = {final('nom') / ys['greedy-own']:.1%} of "
            f"greedy-own {ys['greedy-own']:.2f} (target 70%)"
        )
    if "som" in curves and "nom" in curves and set(curves["som"]) & set(curves["nom"]):
        common = sorted(set(curves["som"]) & set(curves["nom"]))
        reward = {m: [curves[m][e]["train/reward"] for e in common] for m in ("som", "nom")}
        above = sum(s > n for s, n in zip(reward["som"], reward["nom"], strict=True))
        tail = max(1, len(common) // 10)
        som_tail, nom_tail = (sum(reward[m][-tail:]) / tail for m in ("som", "nom"))
        print(
            f"at {common[-1]} episodes: SOM {reward['som'][-1]:.2f} vs NOM {reward['nom'][-1]:.2f};"
            f" SOM above NOM at {above} of {len(common)} common log points; mean over the last"
            f" {tail} ({common[-tail]}-{common[-1]} episodes): SOM"
            f" {som_tail:.2f} vs NOM {nom_tail:.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
