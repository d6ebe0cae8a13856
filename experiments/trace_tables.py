r"""What an evaluation's trace says about the mechanism of its game's claims (issue #29): the
tables of :mod:`analysis.mechanism`, printed from the ``eval_trace.json`` that ``somlab eval
FILE --out DIR`` writes, so that a shipped network's roles and estimates can be read with no
MLflow store.

    .venv/bin/somlab eval docs/results/frozen-opponents/agents/recipe-som-vs-nom-s0.pt \
        --episodes 1000 --out /tmp/eval-recipe
    .venv/bin/python experiments/trace_tables.py /tmp/eval-recipe [DIR ...]

Per game (``metrics.json``'s ``eval/<game>/...`` keys say which):

- Recipe: :func:`~analysis.mechanism.recipe_role_table`, per model and role (``single``:
  needs one copy of the shared type, ``doubled``: two), the win rate and what the slot
  picked first;
- Door: :func:`~analysis.mechanism.door_role_table` and SOM's accuracy by the other's role
  (:func:`~analysis.mechanism.door_accuracy_by_role`);
- Coin: which colour SOM's estimates name (:func:`~analysis.mechanism.coin_estimate_names`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from analysis.mechanism import (  # noqa: E402
    coin_estimate_names,
    door_accuracy_by_role,
    door_role_table,
    recipe_role_table,
)


def read_trace(folder: Path) -> tuple[str, pd.DataFrame]:
    """The game (from ``metrics.json``'s keys) and the trace table of an eval folder."""
    table = json.loads((folder / "eval_trace.json").read_text())
    keys = json.loads((folder / "metrics.json").read_text())
    games = {k.split("/")[1] for k in keys if k.count("/") >= 2 and k.startswith("eval/")}
    game = next((g for g in ("recipe", "door", "coin") if g in games), "")
    return game, pd.DataFrame(table["data"], columns=table["columns"])


def tables(game: str, trace: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    if game == "recipe":
        return [("roles (single: needs one shared copy; doubled: two)", recipe_role_table(trace))]
    if game == "door":
        return [
            ("roles", door_role_table(trace)),
            ("SOM's accuracy by the other's role", door_accuracy_by_role(trace)),
        ]
    if game == "coin":
        names = coin_estimate_names(trace)
        return [("colours SOM's estimates name", pd.DataFrame([names], index=["som"]))]
    return []


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+", type=Path, help="folders written by somlab eval --out")
    args = p.parse_args(argv)
    for folder in args.folders:
        for name in ("eval_trace.json", "metrics.json"):
            if not (folder / name).is_file():
                print(f"trace_tables: error: no {name} in {folder}", file=sys.stderr)
                return 2
    read = [(folder, *read_trace(folder)) for folder in args.folders]
    for folder, game, _ in read:
        if not game:
            print(f"trace_tables: error: {folder}/metrics.json names no game", file=sys.stderr)
            return 2
    pd.set_option("display.width", 160)
    for folder, game, trace in read:
        print(f"== {folder} ({game}, {len(trace)} rows)")
        for title, table in tables(game, trace):
            print(f"{title}:")
            print(table.round(3).to_string() if not table.empty else "  (no rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
