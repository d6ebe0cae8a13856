"""Where the test suite's time goes: sums the lines that ``SOMLAB_TEST_CPU_LOG=FILE make
test`` writes (tests/conftest.py) by test file, lists the costliest tests, and says when
each test process (xdist worker) finished its last test: a process that finishes long
before the other is time the suite's order wasted. CPU seconds as well as wall-clock: on a
busy machine they still say which tests cost the most, and the child processes a test
waits for count too.

    SOMLAB_TEST_CPU_LOG=/tmp/cpu.tsv bash .ci/postgres.sh make test
    .venv/bin/python benchmarks/suite_time.py /tmp/cpu.tsv [--top 30]
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Test:
    node: str
    wall: float
    own: float  # CPU seconds of the test process
    children: float  # CPU seconds of the child processes it waited for
    worker: str
    ended: float  # time.time() when it ended

    @property
    def cpu(self) -> float:
        return self.own + self.children

    @property
    def file(self) -> str:
        return self.node.split("::")[0]


def read(path: Path) -> list[Test]:
    """The tests of the log, in the order they ended."""
    tests = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        fields = line.split("\t")
        try:
            node, wall, own, children, worker, ended = fields
            tests.append(Test(node, float(wall), float(own), float(children), worker, float(ended)))
        except ValueError:
            raise ValueError(f"{path}:{number}: expected 6 tab-separated fields") from None
    return sorted(tests, key=lambda t: t.ended)


def report(tests: list[Test], top: int) -> list[str]:
    cpu = sum(t.cpu for t in tests)
    start = min(t.ended - t.wall for t in tests)
    end = max(t.ended for t in tests)
    out = [
        f"{len(tests)} tests in {end - start:.0f} s, {cpu:.0f} CPU s, "
        f"{sum(t.wall for t in tests):.0f} test-seconds of wall-clock"
    ]
    workers: dict[str, list[Test]] = defaultdict(list)
    for t in tests:
        workers[t.worker].append(t)
    for name, mine in sorted(workers.items()):
        last = mine[-1]
        out.append(
            f"  {name}: {len(mine)} tests, busy {sum(t.wall for t in mine):.0f} s, last ended "
            f"{last.ended - start:.0f} s in ({end - last.ended:.0f} s before the end): {last.file}"
        )
    files: dict[str, list[Test]] = defaultdict(list)
    for t in tests:
        files[t.file].append(t)
    out.append("")
    out.append(f"{'file':<46} {'tests':>5} {'wall s':>7} {'CPU s':>7} {'children':>8} {'share':>6}")
    for name, mine in sorted(files.items(), key=lambda kv: -sum(t.wall for t in kv[1])):
        wall, used = sum(t.wall for t in mine), sum(t.cpu for t in mine)
        children = sum(t.children for t in mine)
        share = f"{used / cpu:>6.1%}" if cpu else f"{'-':>6}"
        out.append(f"{name:<46} {len(mine):>5} {wall:>7.1f} {used:>7.1f} {children:>8.1f} {share}")
    out.append("")
    out.append(f"the {top} longest tests (wall s; CPU s = own + children)")
    for t in sorted(tests, key=lambda t: -t.wall)[:top]:
        out.append(f"{t.wall:>7.1f} {t.cpu:>7.1f}  {t.node}")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("log", type=Path, help="the file SOMLAB_TEST_CPU_LOG named")
    parser.add_argument("--top", type=int, default=25, help="how many tests to list (25)")
    args = parser.parse_args(argv)
    try:
        tests = read(args.log)
    except (OSError, ValueError) as err:
        print(f"suite_time: {err}", file=sys.stderr)
        return 2
    if not tests:
        print(f"suite_time: {args.log} holds no tests", file=sys.stderr)
        return 2
    print("\n".join(report(tests, args.top)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
