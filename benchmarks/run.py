"""End-to-end training throughput of somlab, in env steps per second (``make bench``).

For each model (som, tog, nom, ipp, spp) on each game (coin; recipe, adversarial phase,
same-type pair; door, pool of 5), with the default :class:`RunConfig` of that game and
model (batch size included), it times whole batches of ``Trainer`` work — acting, SOM's
inference, the learners' updates (:mod:`benchmarks.throughput`) — one warm-up batch, then
``repeats`` repeats of a few batches; every figure is the median over the repeats. An env
step is one agent move in one episode (Coin: 20 per episode; Door: the steps played).

SOM is timed a second time on each game with exact goal inference
(``inference.method=exact``, rows labelled "exact inference"; ``--no-exact`` skips them),
with its cost per env step relative to SOM's SGD inference.

It also runs a per-episode reference of SOM on Coin (:mod:`benchmarks.reference`: batch
1, plain inference loop, one A2C update per episode, as one A3C worker), and prints the
batched/reference ratio, SOM's cost per env step relative to NOM's on each game and the
peak resident memory, and SOM on Coin once more beside a process that keeps a core busy
(its ratio to the same cell idle: the thread default's promise, flagged below
:data:`BUSY_CLIFF`; ``--no-busy`` skips it); all of it is logged to the MLflow experiment
``bench``. The last line printed is ``som-coin speedup vs per-episode: <ratio>x``.

``--profile`` instead profiles one training batch (torch.profiler and cProfile): SOM-Coin, or
the first of ``--games`` and ``--models`` (``--exact``: SOM with exact goal inference).

Usage: ``python benchmarks/run.py [--quick] [--profile] [--games coin,door] ...``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

from benchmarks.reference import check_inference, measure_reference  # noqa: E402
from benchmarks.threads import beside_busy  # noqa: E402
from benchmarks.throughput import (  # noqa: E402
    BUSY_LIMIT,
    Measurement,
    TrainerBench,
    measure,
    set_deadline,
    wait_until_quiet,
)
from somlab.config import DEFAULT_THREADS, GAME_NAMES, LEARNED_MODELS  # noqa: E402

GAMES = GAME_NAMES
MODELS = LEARNED_MODELS
# Timed batches per repeat: a Door batch (5 learners) costs ~5x a Coin batch of the same
# size, and Coin's batch (1024) is twice the others'.
BATCHES = {"coin": 2, "recipe": 3, "door": 2}
# SOM's rows with exact goal inference (inference.method), timed after the main table.
EXACT = ["inference.method=exact"]
# Coin variants of the default timed after the main table (label, model, overrides).
BUSY_CLIFF = 0.7
"""The least ratio, beside a busy process to idle, that SOM-Coin's row may show at the
default threads (one thread: 1.00x measured; two threads: 0.34x)."""
VARIANTS = (
    ("som dense projection", "som", ["train.sparse_observations=false"]),
    ("tog B=256", "tog", ["train.batch_size=256"]),
    ("tog B=512", "tog", ["train.batch_size=512"]),
    ("som a2c", "som", ["train.algorithm=a2c"]),
)


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_params(args: argparse.Namespace) -> dict[str, str]:
    return {
        "cpu_count": str(os.cpu_count()),
        "cpu_affinity": str(len(os.sched_getaffinity(0))),
        "cpu_model": cpu_model(),
        "torch_version": torch.__version__,
        "torch_threads": str(torch.get_num_threads()),
        "torch_interop_threads": str(torch.get_num_interop_threads()),
        "reference_threads": str(args.ref_threads or torch.get_num_threads()),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_avg_1m_start": f"{os.getloadavg()[0]:.2f}",
        "quick": str(args.quick),
        "warmup_batches": str(args.warmup),
        "repeats": str(args.repeats),
        "batches_per_repeat": json.dumps({g: args.batches or BATCHES[g] for g in args.games}),
        "reference_episodes_per_repeat": str(args.ref_episodes),
        "retries": str(args.retries),
        "budget_s": str(args.budget_s),
        "busy_limit": str(BUSY_LIMIT),
    }


def fmt_range(values: list[float], spec: str = ".0f") -> str:
    return f"[{min(values):{spec}}-{max(values):{spec}}]"


def table_row(game: str, model: str, batch_size: int, m: Measurement, label: str = "") -> str:
    """One line of the throughput table (``label``: what the row varies, for the variants)."""
    sps = m.steps_per_s()
    return (
        f"{game:<7}{model:<6}{batch_size:>5}{m.steps_per_batch():>12.0f}"
        f"{statistics.median(sps):>9.0f}{fmt_range(sps):>15}"
        f"{statistics.median(m.batch_s()):>9.2f}"
        f"{100 * statistics.median(m.act_share()):>6.0f}"
        f"{100 * max(m.busy):>6.0f}{'*' if m.contended else ' '}{peak_rss_mib():>9.0f}"
        + (f"  {label}" if label else "")
    )


def run_bench(args: argparse.Namespace) -> None:
    out_lines: list[str] = []

    def say(line: str = "") -> None:
        print(line, flush=True)
        out_lines.append(line)

    started = time.perf_counter()
    set_deadline(args.budget_s)
    params = machine_params(args)
    say(
        f"machine: {params['cpu_count']} CPUs ({params['cpu_model']}), torch "
        f"{params['torch_version']}, {params['torch_threads']} threads; "
        f"load average at start {params['load_avg_1m_start']}"
    )
    say(
        f"protocol: default RunConfig per game/model; {args.warmup} warm-up batch, "
        f"{args.repeats} repeats x {params['batches_per_repeat']} batches; medians over repeats"
    )
    say()
    header = (
        f"{'game':<7}{'model':<6}{'B':>5}{'steps/batch':>12}{'steps/s':>9}"
        f"{'(repeats)':>15}{'s/batch':>9}{'act%':>6}{'busy%':>7}{'rss MiB':>9}"
    )
    say(header)
    say("-" * len(header))
    results: dict[tuple[str, str], Measurement] = {}
    batch_sizes: dict[str, int] = {}
    waited = 0.0
    for game in args.games:
        for model in args.models:
            waited += wait_until_quiet(args.max_wait)
            bench = TrainerBench(game, model)
            batch_sizes[game] = bench.batch_size
            batches = args.batches or BATCHES[game]
            m = measure(bench, args.warmup, args.repeats, batches, args.retries)
            results[game, model] = m
            say(table_row(game, model, bench.batch_size, m))
            del bench
    say(
        "steps/s: env steps per second of whole training batches (acting + inference + "
        "updates), median [min-max] of the repeats; act%: share of acting (play_batch); "
        f"busy%: CPU share other processes took during the worst repeat (* = over "
        f"{100 * BUSY_LIMIT:.0f}% after {args.retries} retries: figure disturbed)"
    )
    say()

    # ---- SOM with exact goal inference (the posterior over the K goals, one f_other
    # state per candidate) beside SOM's SGD inference, per game
    exact_cost: dict[str, float] = {}
    if "som" in args.models and not args.no_exact:
        for game in args.games:
            waited += wait_until_quiet(args.max_wait)
            bench = TrainerBench(game, "som", EXACT)
            batches = args.batches or BATCHES[game]
            m = measure(bench, args.warmup, args.repeats, batches, args.retries)
            results[game, "som-exact"] = m
            say(table_row(game, "som", bench.batch_size, m, "exact inference"))
            del bench
        for game in args.games:
            if (game, "som") in results:
                ratio = (
                    results[game, "som"].median_steps_per_s()
                    / results[game, "som-exact"].median_steps_per_s()
                )
                exact_cost[game] = ratio
                say(f"SOM cost per env step with exact inference vs SGD on {game}: {ratio:.2f}x")
        say()

    # ---- variants of the default, side by side: the exact saving of the sparse input
    # projection, TOG's throughput at other batch sizes (for time-to-target), and SOM with
    # one update pass per batch (the reference's update work; the default makes four)
    variants: dict[str, Measurement] = {}
    if "coin" in args.games and not args.no_variants:
        for label, model, overrides in VARIANTS:
            if model not in args.models:
                continue
            waited += wait_until_quiet(args.max_wait)
            bench = TrainerBench("coin", model, overrides)
            m = measure(bench, args.warmup, args.repeats, args.batches or BATCHES["coin"], 1)
            variants[label] = m
            say(table_row("coin", model, bench.batch_size, m, label))
            del bench
        if ("coin", "som") in results and "som dense projection" in variants:
            ratio = (
                results["coin", "som"].median_steps_per_s()
                / variants["som dense projection"].median_steps_per_s()
            )
            say(f"sparse input projection (default) vs dense, SOM on Coin: {ratio:.2f}x")
        say()
    a2c = variants.get("som a2c")

    # ---- per-episode reference (one A3C worker), SOM on Coin
    diff = check_inference()
    waited += wait_until_quiet(args.max_wait)
    threads = torch.get_num_threads()
    if args.ref_threads:
        torch.set_num_threads(args.ref_threads)
    ref = measure_reference(1, args.repeats, args.ref_episodes, args.retries)
    torch.set_num_threads(threads)
    ref_sps = ref.steps_per_s()
    ref_med = statistics.median(ref_sps)
    shares = ref.shares()
    say(
        f"reference: SOM on Coin per episode (batch 1, plain 10-iteration inference, one A2C "
        f"update per episode, {args.ref_threads or threads} thread(s)): {ref_med:.1f} steps/s "
        f"median {fmt_range(ref_sps, '.1f')} over {args.repeats} x {args.ref_episodes} episodes"
        f"; busy {100 * max(ref.busy):.0f}%{' *' if max(ref.busy) > BUSY_LIMIT else ''}"
    )
    say(
        "  time per part: "
        + ", ".join(f"{k} {100 * v:.0f}%" for k, v in shares.items())
        + f"; plain inference == fast path (max |dz| = {diff:.1e})"
    )
    metrics: dict[str, float] = {
        "reference/som_coin/steps_per_s": ref_med,
        "reference/inference_max_abs_diff": diff,
    }
    metrics.update({f"reference/som_coin/share_{k}": v for k, v in shares.items()})
    for (game, model), m in results.items():
        metrics[f"steps_per_s/{game}/{model}"] = m.median_steps_per_s()
        metrics[f"batch_s/{game}/{model}"] = statistics.median(m.batch_s())
        metrics[f"act_share/{game}/{model}"] = statistics.median(m.act_share())
        metrics[f"steps_per_batch/{game}/{model}"] = m.steps_per_batch()
        metrics[f"other_cpu_share/{game}/{model}"] = max(m.busy)
    metrics["reference/som_coin/other_cpu_share"] = max(ref.busy)
    for game, ratio in exact_cost.items():
        metrics[f"exact_vs_sgd_cost_per_step/{game}"] = ratio
    for label, m in variants.items():
        metrics[f"variant/{label.replace(' ', '_').replace('=', '')}/steps_per_s"] = (
            m.median_steps_per_s()
        )

    # ---- SOM's cost per env step relative to NOM's
    say()
    for game in args.games:
        if (game, "som") in results and (game, "nom") in results:
            ratio = (
                results[game, "nom"].median_steps_per_s()
                / results[game, "som"].median_steps_per_s()
            )
            metrics[f"som_vs_nom_cost_per_step/{game}"] = ratio
            say(f"SOM cost per env step relative to NOM on {game}: {ratio:.2f}x")
    peak = peak_rss_mib()
    metrics["peak_rss_mib"] = peak
    say(f"peak resident memory of the process: {peak:.0f} MiB")
    speedup = None
    if ("coin", "som") in results:
        speedup = results["coin", "som"].median_steps_per_s() / ref_med
        metrics["speedup/som_coin_vs_per_episode"] = speedup
        workers = len(os.sched_getaffinity(0))
        say(
            f"SOM-Coin batched {results['coin', 'som'].median_steps_per_s():.0f} steps/s vs one "
            f"per-episode worker {ref_med:.1f} steps/s; vs {workers} such workers in parallel "
            f"(ideal scaling, one per core): {speedup / workers:.1f}x"
        )
        if a2c is not None:
            # the default (PPO, 4 epochs) learns per episode with 4 passes over each batch;
            # the reference makes one update per episode: this is the ratio at equal work
            a2c_speedup = a2c.median_steps_per_s() / ref_med
            metrics["speedup/som_coin_a2c_vs_per_episode"] = a2c_speedup
            say(
                f"at the reference's update work (train.algorithm=a2c, one pass per batch; "
                f"not the default): {a2c_speedup:.1f}x"
            )
    if ("coin", "som") in results and not args.no_busy:
        # the thread default's promise: a process beside other work keeps its speed (two
        # threads fell to 0.34x of one on Coin); a fall below BUSY_CLIFF is a regression
        row = beside_busy("coin", "som", args.threads or torch.get_num_threads(), 3, 30.0)
        metrics["beside_busy/som_coin/steps_per_s"] = row["busy"]["steps_per_s"]
        metrics["beside_busy/som_coin/ratio_to_idle"] = row["ratio"]
        cliff = row["ratio"] < BUSY_CLIFF
        say(
            f"SOM-Coin beside a busy process: {row['busy']['steps_per_s']:.0f} steps/s, "
            f"{row['ratio']:.2f}x of the same cell idle ({row['idle']['steps_per_s']:.0f})"
            + (f"  REGRESSION: below {BUSY_CLIFF}x" if cliff else "")
        )
    disturbed = [k for k, m in results.items() if m.contended]
    metrics["disturbed_figures"] = len(disturbed) + (max(ref.busy) > BUSY_LIMIT)
    if metrics["disturbed_figures"]:
        say(
            f"WARNING: {metrics['disturbed_figures']:.0f} figure(s) were measured "
            "while other processes used the CPUs (marked *); rerun on an idle machine"
        )
    wall = time.perf_counter() - started
    metrics["wall_s"] = wall
    metrics["waited_for_quiet_s"] = waited
    say(f"benchmark wall time: {wall:.0f} s (of which {waited:.0f} s waiting for an idle CPU)")

    if not args.no_mlflow:
        log_mlflow(params, metrics, results, ref, out_lines, batch_sizes)
    if speedup is not None:
        print(f"som-coin speedup vs per-episode: {speedup:.1f}x", flush=True)


def log_mlflow(params, metrics, results, ref, lines, batch_sizes) -> None:
    import mlflow

    from somlab import tracking

    tracking.setup()
    exp = tracking.experiment_id("bench")
    tags = {
        "somlab.type": "bench",
        "git_commit": tracking.git_commit(),
        "bench.disturbed": str(metrics["disturbed_figures"] > 0).lower(),
    }
    name = "throughput-quick" if params["quick"] == "True" else "throughput"
    with mlflow.start_run(experiment_id=exp, run_name=name, tags=tags) as run:
        mlflow.log_params(params | {f"batch_size.{g}": str(b) for g, b in batch_sizes.items()})
        mlflow.log_metrics(metrics)
        mlflow.log_text("\n".join(lines) + "\n", "bench.txt")
        raw = {f"{g}/{m}": r.to_dict() for (g, m), r in results.items()}
        raw["reference/som_coin"] = {
            "steps_per_s": ref.steps_per_s(),
            "shares": ref.shares(),
            "other_cpu_share": ref.busy,
        }
        mlflow.log_dict(raw, "bench.json")
        print(f"logged to MLflow experiment 'bench', run {run.info.run_id}", flush=True)


def run_profile(args: argparse.Namespace) -> None:
    """One training batch of the first of ``--games`` and ``--models`` (by default SOM on
    Coin) under torch.profiler, then one under cProfile."""
    import cProfile
    import io
    import pstats

    from torch.profiler import ProfilerActivity, profile

    game, model = args.games[0], args.models[0]
    bench = TrainerBench(game, model, EXACT if args.exact else [])
    bench.batch()  # warm-up
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        timing = bench.batch()
    name = f"{model.upper()}{'-exact' if args.exact else ''}-{game.capitalize()}"
    print(
        f"{name} training batch (B={bench.batch_size}, "
        f"{timing.steps} env steps): "
        f"{timing.seconds:.2f} s, act {timing.act_s:.2f} s, update {timing.update_s:.2f} s "
        "(under torch.profiler)"
    )
    print("\ntorch.profiler, top ops by self CPU time:")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.top))

    pr = cProfile.Profile()
    pr.enable()
    timing = bench.batch()
    pr.disable()
    stats = pstats.Stats(pr)
    cum: dict[str, float] = {}
    for (file, _, name), (_, _, _, ct, _) in stats.stats.items():  # type: ignore[attr-defined]
        if "somlab" in file or "benchmarks" in file:
            key = f"{Path(file).parent.name}/{Path(file).name}:{name}"
            cum[key] = max(cum.get(key, 0.0), ct)
    print(f"cProfile of one more batch ({timing.seconds:.2f} s under cProfile):")
    print("where the time goes (cumulative time of somlab functions, % of the batch):")
    for key in (
        "somlab/rollout.py:play_batch",
        "models/pool.py:infer_and_advance",
        "models/pool.py:goal_log_likelihoods",
        "models/kernels.py:__call__",
        "models/pool.py:step",
        "models/sparse.py:observe",
        "games/base.py:step",
        "somlab/metrics.py:batch_metrics",
        "somlab/learner.py:update_learners",
        "somlab/learner.py:update_pool",
        "somlab/learner.py:pool_outputs",
        "models/pool.py:unroll",
        "models/pool.py:input_gates",
        "models/sparse.py:sparse_matmul",
        "models/pool.py:heads",
        "models/pool.py:forward",
        "models/pool.py:backward",
        "somlab/learner.py:pool_sequences",
    ):
        if key in cum:
            print(f"  {key:<42}{cum[key]:>7.3f} s {100 * cum[key] / timing.seconds:>5.1f}%")
    buf = io.StringIO()
    pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(args.top)
    print(f"\ncProfile, top {args.top} functions by own time:")
    print(buf.getvalue().split("\n", 6)[-1].rstrip())


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="1 repeat of 1 batch (development)")
    p.add_argument(
        "--profile",
        action="store_true",
        help="profile one batch of the first of --games and --models (default SOM-Coin)",
    )
    p.add_argument("--games", default=",".join(GAMES), help="comma-separated subset of games")
    p.add_argument("--models", default=",".join(MODELS), help="comma-separated subset")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats (default 3)")
    p.add_argument("--batches", type=int, default=0, help="batches per repeat (0 = per game)")
    p.add_argument("--warmup", type=int, default=1, help="untimed warm-up batches")
    p.add_argument("--ref-episodes", type=int, default=None, help="reference episodes/repeat")
    p.add_argument(
        "--ref-threads",
        type=int,
        default=1,
        help="torch threads of the per-episode reference (1, as one A3C worker; 0 = default)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=DEFAULT_THREADS,
        help=f"torch threads (default {DEFAULT_THREADS}, training's default; 0 = torch's own)",
    )
    p.add_argument(
        "--no-busy",
        action="store_true",
        help="skip the row of SOM on Coin beside a process that keeps a core busy",
    )
    p.add_argument(
        "--no-variants",
        action="store_true",
        help="skip the Coin variants (dense projection; TOG at batch 256 and 512; SOM with a2c)",
    )
    p.add_argument(
        "--no-exact",
        action="store_true",
        help="skip SOM's rows with exact goal inference (inference.method=exact)",
    )
    busy_machine = (  # how the benchmark meets other processes on the CPUs
        ("--retries", int, 1, "retries of a repeat disturbed by other processes"),
        ("--max-wait", float, 20.0, "seconds to wait, before each figure, for them to leave"),
        ("--budget-s", float, 480.0, "after this many seconds, no more waiting or retries"),
    )
    for flag, kind, default, text in busy_machine:
        p.add_argument(flag, type=kind, default=default, help=f"{text} (default {default})")
    p.add_argument(
        "--exact",
        action="store_true",
        help="--profile: SOM with exact goal inference (inference.method=exact)",
    )
    p.add_argument("--top", type=int, default=15, help="--profile: rows per table")
    p.add_argument("--no-mlflow", action="store_true", help="do not log to MLflow")
    args = p.parse_args(argv)
    args.games = [g for g in args.games.split(",") if g]
    args.models = [m for m in args.models.split(",") if m]
    for g in args.games:
        if g not in GAMES:
            p.error(f"unknown game {g!r}; choose from {', '.join(GAMES)}")
    for m in args.models:
        if m not in MODELS:
            p.error(f"unknown model {m!r}; choose from {', '.join(MODELS)}")
    if args.exact and (not args.profile or args.models[0] != "som"):
        p.error("--exact goes with --profile and --models som")
    if args.repeats is None:
        args.repeats = 1 if args.quick else 3
    if args.quick and not args.batches:
        args.batches = 1
    if args.ref_episodes is None:
        args.ref_episodes = 3 if args.quick else 10
    for flag, value, least in (
        ("--repeats", args.repeats, 1),
        ("--batches", args.batches, 0),
        ("--warmup", args.warmup, 0),
        ("--ref-episodes", args.ref_episodes, 1),
        ("--ref-threads", args.ref_threads, 0),
        ("--threads", args.threads, 0),
    ):
        if value < least:
            p.error(f"{flag} must be at least {least} (got {value})")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.profile:
        run_profile(args)
    else:
        run_bench(args)


if __name__ == "__main__":
    main()
