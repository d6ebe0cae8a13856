r"""``make bench`` on an earlier commit and on this tree, alternately in one sitting, with the
ratio per row and the sitting's noise.

    .venv/bin/python benchmarks/before_after.py --before fd5d8dd
    .venv/bin/python benchmarks/before_after.py --before HEAD~3 --rounds 3 -- --games coin

It checks ``--before`` out as a ``git worktree`` in a temporary folder (removed at the end),
then runs ``benchmarks/run.py --no-mlflow --threads T`` (the arguments after ``--`` added)
``--rounds`` times for each tree, before and after in turn (B A B A ...), so that a drift
of the machine's speed falls on both alike. The earlier tree runs its own ``benchmarks/run.py``
with its own somlab first on ``PYTHONPATH``. Each run's output is kept in ``--out`` (default
``$SOMLAB_HOME/bench/before-after-COMMIT/``, ``SOMLAB_HOME`` being the current folder when
unset).

Then, per row of the throughput table (game, model, and the label of a variant row), it
prints the median steps/s of each tree over its rounds, the ratio after/before, and the
row's noise: the largest ratio between two rounds of the same tree (1.00 = the rounds
agreed). A ratio below 1 by more than the row's noise is a slowdown that the sitting can
tell from noise. Nothing else may run meanwhile: the benchmark says, per row, how much CPU
other processes took (``busy%``), and this script prints the largest.

Not a test: a full round of ``make bench`` takes several minutes on this 2-core machine.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

# a row of benchmarks/run.py's throughput table: game, model, B, steps/batch, steps/s,
# [min-max], s/batch, act%, busy% (and * when disturbed), rss MiB, then a variant's label
ROW = re.compile(
    r"^(?P<game>coin|recipe|door)\s+(?P<model>[a-z-]+)\s+(?P<batch>\d+)\s+\d+\s+"
    r"(?P<sps>\d+)\s+\[[\d.]+-[\d.]+\]\s+[\d.]+\s+\d+\s+(?P<busy>\d+)\*?\s+\d+(?:\s+(?P<label>.+))?$"
)


def parse_rows(text: str) -> dict[str, tuple[float, float]]:
    """Each throughput row of a benchmark's output: ``"game model[ label]"`` -> (median
    steps/s, busy%)."""
    rows = {}
    for line in text.splitlines():
        m = ROW.match(line.rstrip())
        if m:
            key = f"{m['game']} {m['model']}" + (f" {m['label'].strip()}" if m["label"] else "")
            rows[key] = (float(m["sps"]), float(m["busy"]))
    return rows


def noise(values: Iterable[float]) -> float:
    """The largest ratio between two of ``values`` (1.0 for one value)."""
    values = list(values)
    return max(values) / min(values) if values and min(values) > 0 else float("nan")


def common_rows(
    before: list[dict[str, tuple[float, float]]], after: list[dict[str, tuple[float, float]]]
) -> list[str]:
    """The rows (in the after tree's order) with a positive steps/s in every round of both."""
    return [k for k in after[0] if all(k in r and r[k][0] > 0 for r in before + after)]


def compare(
    before: list[dict[str, tuple[float, float]]], after: list[dict[str, tuple[float, float]]]
) -> list[str]:
    """The comparison table's lines, for rows that both trees printed in every round."""
    keys = common_rows(before, after)
    dropped = sorted({k for r in before + after for k in r} - set(keys))
    lines = [
        f"{'row':<34}{'before':>9}{'after':>9}{'ratio':>7}{'noise':>7}{'busy%':>7}",
        "-" * 73,
    ]
    ratios, noises = [], []
    for key in keys:
        b = [r[key][0] for r in before]
        a = [r[key][0] for r in after]
        ratio = statistics.median(a) / statistics.median(b)
        row_noise = max(noise(b), noise(a))
        busy = max(r[key][1] for r in before + after)
        ratios.append(ratio)
        noises.append(row_noise)
        flag = "  slower" if ratio * row_noise < 1 else ""
        lines.append(
            f"{key:<34}{statistics.median(b):>9.0f}{statistics.median(a):>9.0f}"
            f"{ratio:>7.2f}{row_noise:>7.2f}{busy:>7.0f}{flag}"
        )
    if keys:
        lines.append(
            f"{len(keys)} rows: ratio after/before median {statistics.median(ratios):.2f} "
            f"[{min(ratios):.2f}-{max(ratios):.2f}]; noise (same code, round to round) median "
            f"{statistics.median(noises):.2f}, largest {max(noises):.2f}; 'slower': the ratio "
            "is below 1 by more than its row's noise"
        )
    if dropped:
        lines.append(f"not compared (not in every round of both trees): {', '.join(dropped)}")
    return lines


def bench(tree: Path, args: argparse.Namespace, log: Path) -> dict[str, tuple[float, float]]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(tree), env.get("PYTHONPATH")) if p)
    cmd = [sys.executable, str(tree / "benchmarks" / "run.py"), "--no-mlflow"]
    cmd += ["--threads", str(args.threads), *args.bench_args]
    print(f"  {log.name}: {' '.join(cmd[1:])}", flush=True)
    proc = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True)
    log.write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        sys.exit(f"before_after: {log.name} exited {proc.returncode} (see {log})")
    return parse_rows(proc.stdout)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", required=True, metavar="REV", help="the earlier commit")
    p.add_argument("--rounds", type=int, default=2, help="runs of each tree (default 2)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", type=Path, default=None, help="folder for each run's output")
    p.add_argument("bench_args", nargs="*", help="after --: more arguments of run.py")
    args = p.parse_args(argv)
    if args.rounds < 1:
        p.error("--rounds must be at least 1")
    rev = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "--verify", "--quiet", f"{args.before}^{{commit}}"],
        capture_output=True,
        text=True,
    )
    if rev.returncode != 0:
        p.error(f"--before {args.before!r} is not a commit of {REPO}")
    home = Path(os.environ.get("SOMLAB_HOME") or ".")  # somlab's rule: the current folder
    out = args.out or home / "bench" / f"before-after-{rev.stdout.strip()[:7]}"
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="somlab-before-") as tmp:
        tree = Path(tmp) / "tree"
        added = subprocess.run(
            ["git", "-C", str(REPO), "worktree", "add", "--detach", "-q", str(tree), args.before],
            capture_output=True,
            text=True,
        )
        if added.returncode != 0:
            lines = (added.stderr.strip() or "no message").splitlines()
            print(f"before_after: error: git worktree add failed: {lines[-1]}", file=sys.stderr)
            return 2
        try:
            before, after = [], []
            for n in range(1, args.rounds + 1):
                before.append(bench(tree, args, out / f"before-{n}.txt"))
                after.append(bench(REPO, args, out / f"after-{n}.txt"))
        finally:
            subprocess.run(
                ["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)], check=False
            )
    print(
        f"before {args.before} ({rev.stdout.strip()[:7]}) and after (this tree), "
        f"{args.rounds} rounds each, alternately; outputs in {out}"
    )
    for line in compare(before, after):
        print(line)
    if not common_rows(before, after):
        print(
            "before_after: error: no throughput row in every round of both trees", file=sys.stderr
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
