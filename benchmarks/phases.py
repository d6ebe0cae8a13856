"""CPU seconds per training batch of one game and model, by phase, on a given number of threads.

``python benchmarks/phases.py --game door --model som`` builds what ``make bench`` builds for
the default :class:`~somlab.config.RunConfig` of the game and model
(:class:`benchmarks.throughput.TrainerBench`: kernels compiled, as a full-length run
compiles them), plays ``--warmup`` untimed batches, then ``--batches`` timed ones, and
prints, per batch and as medians, the CPU seconds (``time.process_time``: this process's
user and system time, so that other jobs on the machine do not count; ``wall`` is the
batch's wall-clock seconds) of

- ``act``: the whole of :func:`~somlab.train.play_training_batch` (acting, SOM's inference,
  SPP's opponent steps, the batch's metrics), and inside it ``infer`` (SOM's inference,
  :func:`somlab.rollout.infer_other_goals`) and ``opp`` (SPP's opponent network's steps);
- ``update``: the backend's ``learn``, and inside it ``unroll`` (the learners' forward
  unrolls, :func:`somlab.models.pool.unroll`; ``opp-unroll`` is SPP's opponent's share),
  the rest being the loss, the backward pass and Adam.

The inner phases are timed by wrapping those functions from outside (the fast path is not
changed); each wrapper costs a ``process_time`` pair per call. ``--tree PATH`` imports
somlab from another checkout (a ``git worktree`` of an earlier commit), so that two commits
can be timed alternately on the same machine with this script::

    git worktree add ../before HEAD~1
    for i in 1 2 3; do
      python benchmarks/phases.py --game door --model som --tree ../before
      python benchmarks/phases.py --game door --model som
    done

``--callgrind``: run under ``valgrind --tool=callgrind --collect-atstart=no``; the script
switches instruction counting on for the timed batches only (``callgrind_control``), so
that the count is the batches' work whatever else runs on the machine::

    valgrind --tool=callgrind --collect-atstart=no --callgrind-out-file=cg.%p.out \\
        python benchmarks/phases.py --game coin --model spp --callgrind \\
        --set train.batch_size=128 --batches 2
    callgrind_annotate cg.<pid>.out | head   # "PROGRAM TOTALS": instructions (Ir)
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--game", default="door")
    p.add_argument("--model", default="som")
    p.add_argument("--batches", type=int, default=3, help="timed batches (default 3)")
    p.add_argument("--warmup", type=int, default=1, help="untimed batches first (default 1)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--set", action="append", default=[], help="config override a.b=v")
    p.add_argument("--tree", default=None, help="import somlab from this checkout")
    p.add_argument(
        "--callgrind",
        action="store_true",
        help="count instructions of the timed batches only (run under valgrind callgrind)",
    )
    return p.parse_args(argv)


def _callgrind(command: str) -> None:
    """``callgrind_control`` on this process: ``-i on`` / ``-i off`` (instrumentation)."""
    subprocess.run(["callgrind_control", *command.split(), str(os.getpid())], check=True)


def main(argv: list[str] | None = None) -> None:
    args = parse(argv)
    root = Path(args.tree).resolve() if args.tree else Path(__file__).resolve().parent.parent
    sys.path.insert(0, str(root))
    sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # benchmarks/ itself

    import torch

    torch.set_num_threads(args.threads)
    import somlab
    import somlab.learner as learner
    import somlab.rollout as rollout
    from benchmarks import throughput
    from benchmarks.throughput import TrainerBench
    from somlab.models import pool

    assert Path(somlab.__file__).resolve().is_relative_to(root), somlab.__file__
    spent: dict[str, float] = defaultdict(float)

    def timed(name, fn, which=None):
        def wrapper(*a, **kw):
            t = time.process_time()
            try:
                return fn(*a, **kw)
            finally:
                spent[which(*a) if which else name] += time.process_time() - t

        return wrapper

    def opponent(net, *_):  # SPP's opponent network: no z_b columns in its input weight
        return "opp" if net.w_in.shape[1] == net.obs_dim + net.goal_dim else "step"

    bench = TrainerBench(args.game, args.model, args.set)
    bench.backend.learn = timed("update", bench.backend.learn)
    throughput.play_training_batch = timed("act", throughput.play_training_batch)
    rollout.infer_other_goals = timed("infer", rollout.infer_other_goals)
    if args.model == "spp":
        rollout.pool.step = timed("step", pool.step, opponent)
        unroll = learner.unroll
        learner.unroll = timed("unroll", unroll, lambda net, *_: f"{opponent(net)}-unroll")

    for _ in range(args.warmup):
        bench.batch()
    rows = []
    if args.callgrind:
        _callgrind("-z")
        _callgrind("-i on")
    for _ in range(args.batches):
        spent.clear()
        timing = bench.batch()
        row = {"act": spent.pop("act"), "update": spent.pop("update"), "wall": timing.seconds}
        row.update(spent)
        row["total"] = row["act"] + row["update"]
        rows.append(row)
    if args.callgrind:
        _callgrind("-i off")
    c = bench.config
    print(
        f"{args.game} {args.model} B={bench.batch_size} H={c.hidden_size} "
        f"steps={c.num_inference_steps} compiled={bench.inference.compiled} "
        f"threads={torch.get_num_threads()} tree={root}"
    )
    keys = [k for k in ("act", "infer", "opp", "update", "opp-unroll", "step-unroll") if k in row]
    keys += ["total", "wall"]
    print("batch " + "".join(f"{k:>12}" for k in keys))
    for i, row in enumerate(rows):
        print(f"{i:<6}" + "".join(f"{row.get(k, 0.0):>12.3f}" for k in keys))
    med = {k: statistics.median(r.get(k, 0.0) for r in rows) for k in keys}
    print("median" + "".join(f"{med[k]:>12.3f}" for k in keys))
    print(f"episodes per CPU second (median batch): {bench.batch_size / med['total']:.1f}")


if __name__ == "__main__":
    main()
