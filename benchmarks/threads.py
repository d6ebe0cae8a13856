"""Training throughput by torch thread count, on an idle machine and beside busy cores
(issue #31): the measurement behind ``train.threads``'s default.

Every cell is one fresh process (so that OpenMP's settings, read when torch loads, apply):
the default config of a game and model (:class:`benchmarks.throughput.TrainerBench`) on
``T`` torch threads, one warm-up batch, then timed training batches until ``--batches``
are timed or ``--cell-s`` seconds have passed (at least one batch: a cell that falls off a
cliff still ends). The loads are ``idle`` (nothing else running) and ``busy N``: N
processes spinning in a Python loop beside it, as a shared machine's other work would.
``OMP_WAIT_POLICY`` (OpenMP's threads spin, ``ACTIVE``, or sleep, ``PASSIVE``, while they
wait for work) is a column when ``--wait-policies`` names more than the default.

    .venv/bin/python benchmarks/threads.py                      # every game, SOM, 1 and 2 threads
    .venv/bin/python benchmarks/threads.py --games coin --busy 1,2 --wait-policies default,PASSIVE

Prints one row per cell (env steps/s; its ratio to the same game's 1-thread idle cell) and,
last, per game the thread count whose slowest load is fastest. Needs a machine with nothing
else running: stop other training first (its CPU share is printed per cell).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if __package__ in (None, ""):
    sys.path.insert(0, str(ROOT))

SPIN = "while True:\n    pass\n"


def run_cell(
    game: str, model: str, threads: int, batches: int, cell_s: float, sets: tuple = ()
) -> dict:
    """In this process: the cell's median batch rate (env steps/s) and the timed batches."""
    import statistics

    import torch

    from benchmarks.throughput import TrainerBench
    from somlab.cpu import CpuMonitor

    torch.set_num_threads(threads)
    bench = TrainerBench(game, model, [f"train.threads={threads}", *sets])
    bench.batch()  # warm-up (compilation, first allocations)
    monitor = CpuMonitor()
    rates, start = [], time.perf_counter()
    while len(rates) < batches and (not rates or time.perf_counter() - start < cell_s):
        timing = bench.batch()
        rates.append(timing.steps / timing.seconds)
    return {
        "steps_per_s": statistics.median(rates),
        "batches": len(rates),
        "other_share": monitor.other_share(),
    }


def cell_in_subprocess(args: argparse.Namespace, game: str, threads: int, policy: str) -> dict:
    """One cell (:func:`run_cell`) in a fresh process; ``args`` gives ``model``,
    ``batches`` and ``cell_s``."""
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    if policy != "default":
        env["OMP_WAIT_POLICY"] = policy
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--cell",
        f"{game},{args.model},{threads}",
        "--batches",
        str(args.batches),
        "--cell-s",
        str(args.cell_s),
        *(f"--cell-set={item}" for item in getattr(args, "sets", ())),
    ]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def spinners(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(n)]


def stop(processes: list[subprocess.Popen]) -> None:
    for p in processes:
        p.kill()
    for p in processes:
        p.wait()


def beside_busy(
    game: str, model: str, threads: int, batches: int, cell_s: float, sets: tuple = ()
) -> dict:
    """``make bench``'s row beside a busy process: one cell idle, then one beside a process
    spinning in a Python loop, each in a fresh process; ``{"idle": cell, "busy": cell,
    "ratio": busy/idle}``; ``sets``: config overrides of both cells. The default thread count
    keeps the ratio near 1 (0.91-1.06x on every game, docs/PERFORMANCE.md "Threads"); two
    threads gave 0.34-0.45x of one."""
    args = argparse.Namespace(model=model, batches=batches, cell_s=cell_s, sets=sets)
    idle = cell_in_subprocess(args, game, threads, "default")
    busy = spinners(1)
    try:
        time.sleep(0.5)
        loaded = cell_in_subprocess(args, game, threads, "default")
    finally:
        stop(busy)
    return {"idle": idle, "busy": loaded, "ratio": loaded["steps_per_s"] / idle["steps_per_s"]}


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--games", default="coin,recipe,door", help="comma-separated games")
    p.add_argument("--model", default="som", help="the model (default som, the slowest)")
    p.add_argument("--threads", default="1,2", help="comma-separated torch thread counts")
    p.add_argument("--busy", default="1", help="comma-separated numbers of spinning processes")
    p.add_argument(
        "--wait-policies",
        default="default",
        help="comma-separated OMP_WAIT_POLICY values (default: torch's own)",
    )
    p.add_argument("--batches", type=int, default=3, help="timed batches per cell (default 3)")
    p.add_argument("--cell-s", type=float, default=30.0, help="seconds per cell at most")
    p.add_argument("--cell", help=argparse.SUPPRESS)  # internal: run one cell, print JSON
    # internal: a config override of the cell (repeatable)
    p.add_argument("--cell-set", action="append", default=[], help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    from somlab.config import GAME_NAMES, LEARNED_MODELS

    args.games = [g for g in args.games.split(",") if g]
    args.policies = [w for w in args.wait_policies.split(",") if w]
    try:
        args.thread_counts = [int(t) for t in args.threads.split(",") if t]
        args.busy_counts = [int(b) for b in args.busy.split(",") if b]
    except ValueError as err:
        p.error(f"--threads and --busy take comma-separated integers ({err})")
    for g in args.games:
        if g not in GAME_NAMES:
            p.error(f"unknown game {g!r}; choose from {', '.join(GAME_NAMES)}")
    if args.model not in LEARNED_MODELS:
        p.error(f"unknown model {args.model!r}; choose from {', '.join(LEARNED_MODELS)}")
    if any(t < 1 for t in args.thread_counts) or any(b < 1 for b in args.busy_counts):
        p.error("--threads and --busy counts must be at least 1")
    if args.batches < 1 or args.cell_s <= 0:
        p.error("--batches must be at least 1 and --cell-s positive")
    for w in args.policies:
        if w not in ("default", "ACTIVE", "PASSIVE"):
            p.error(f"unknown wait policy {w!r}; choose from default, ACTIVE, PASSIVE")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    if args.cell:
        game, model, threads = args.cell.split(",")
        cell = run_cell(game, model, int(threads), args.batches, args.cell_s, args.cell_set)
        print(json.dumps(cell))
        return 0
    loads = ["idle", *(f"busy {n}" for n in args.busy_counts)]
    print(
        f"{args.model}, {os.cpu_count()} CPUs; env steps/s, median of up to {args.batches} batches"
    )
    print(
        f"{'game':<7}{'threads':>8}{'OMP_WAIT_POLICY':>17}{'load':>8}{'steps/s':>10}"
        f"{'vs 1T idle':>11}{'others%':>9}"
    )
    table: dict[tuple[str, int, str, str], float] = {}
    for game in args.games:
        for load in loads:
            busy = spinners(int(load.split()[1]) if load != "idle" else 0)
            try:
                time.sleep(0.5 if busy else 0)
                for threads in args.thread_counts:
                    for policy in args.policies:
                        cell = cell_in_subprocess(args, game, threads, policy)
                        table[game, threads, policy, load] = cell["steps_per_s"]
                        base = table.get((game, args.thread_counts[0], args.policies[0], "idle"))
                        ratio = f"{cell['steps_per_s'] / base:.2f}x" if base else ""
                        print(
                            f"{game:<7}{threads:>8}{policy:>17}{load:>8}"
                            f"{cell['steps_per_s']:>10.0f}{ratio:>11}"
                            f"{100 * cell['other_share']:>8.0f}%",
                            flush=True,
                        )
            finally:
                stop(busy)
    for game in args.games:
        worst = {
            (t, w): min(table[game, t, w, load] for load in loads)
            for t in args.thread_counts
            for w in args.policies
        }
        (t, w), rate = max(worst.items(), key=lambda kv: kv[1])
        print(f"{game}: fastest at its slowest load: {t} thread(s), {w} ({rate:.0f} steps/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
