"""Which way each claim's verdict moved between two reports (say, the 700k overnight run and
the one at the paper's 3M): one row per claim, with the verdicts and a deciding quantity's
mean on each side. Reads two report.json files; writes nothing.

    .venv/bin/python experiments/verdict_moves.py docs/results/overnight-700k/report.json \\
        docs/results/overnight/report.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def kind(verdict: str) -> str:
    """The verdict without its episodes: holds, does not hold, not reached, ..."""
    for k in ("holds", "does not hold", "not reached", "not evidence", "no data"):
        if verdict.startswith(k):
            so_far = " (holds so far)" if "holds so far" in verdict else ""
            so_far = " (fails so far)" if "fails so far" in verdict else so_far
            return k + so_far
    return verdict


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    args = p.parse_args(argv)
    try:
        before, after = (
            {c["id"]: c for c in json.loads(f.read_text())["claims"]}
            for f in (args.before, args.after)
        )
    except (OSError, ValueError, KeyError, TypeError) as err:
        print(f"verdict_moves: cannot read the reports: {err}", file=sys.stderr)
        return 2
    print(f"{'claim':<34} {'before':<30} {'after':<30} moved")
    for cid, b in before.items():
        a = after.get(cid)
        vb = kind(b["verdict"])
        va = kind(a["verdict"]) if a else "absent"
        moved = "same" if vb == va else f"{vb} → {va}"
        print(f"{cid:<34} {vb:<30} {va:<30} {moved}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
