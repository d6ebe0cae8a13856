"""The import graph of somlab, analysis and studies, checked against the layers.

    .venv/bin/python tools/layers.py          # the layers, each module's imports, violations
    .venv/bin/python tools/layers.py --check  # only the violations; exit 1 if there are any

Imports run one way, from a layer to the layers below it (docs/ARCHITECTURE.md):

    config, cpu, stop
    games, models                     the rules and the networks
    rollout, losses, metrics, reference, learner, optim, factories, memory
                                      playing a batch, the losses, the two backends, building,
                                      a run's memory estimate
    train, evaluate                   the backends' interface, the trainer, evaluation
    outbox, tracking, runs, replay    MLflow, one run as an MLflow run, a run's replays
    queue                             the queue that studies and the protocol share
    reproduce, study, studies         the paper's protocol and the Optuna studies on it
    cli, somlab                       the command line and the package's public names

``analysis`` reads runs only: it may import ``somlab`` (the package), ``somlab.config`` and
``somlab.tracking`` (the package and its modules), and only the CLI imports it. A module of
the ``studies`` package is a study's definition and imports at most ``somlab.config``.
Imports inside functions count like any other: the graph is what Python may load, not only
what loads at start-up.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("somlab", "analysis", "studies")
LAYERS: list[tuple[str, ...]] = [
    ("somlab.config", "somlab.cpu", "somlab.stop"),
    ("somlab.games", "somlab.models"),
    (
        "somlab.rollout",
        "somlab.losses",
        "somlab.metrics",
        "somlab.reference",
        "somlab.learner",
        "somlab.backend",
        "somlab.optim",
        "somlab.factories",
        "somlab.memory",
    ),
    ("somlab.train", "somlab.evaluate"),
    ("somlab.outbox", "somlab.tracking", "somlab.runs", "somlab.replay"),
    ("somlab.queue",),
    ("somlab.reproduce", "somlab.study", "studies"),
    ("somlab.cli", "somlab", "analysis.__main__"),
]
ANALYSIS_MAY_IMPORT = ("somlab", "somlab.config", "somlab.tracking", "somlab.tracking.*")
"""What a module of ``analysis`` may import besides ``analysis``; ``P.*`` is any module of
the package ``P`` (``somlab`` alone is the package's public names, not its modules)."""
IMPORTS_ANALYSIS = ("somlab.cli", "somlab.cli.*")
ENTRY_POINTS = ("analysis.__main__",)  # `python -m analysis` is `somlab figures`


def listed(module: str, patterns: tuple[str, ...]) -> bool:
    """Whether ``module`` is one of ``patterns``, where ``P.*`` names every module of ``P``."""
    return any(
        module == p or (p.endswith(".*") and module.startswith(p.removesuffix("*")))
        for p in patterns
    )


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            found[module_name(path)] = path
    return found


def imports(path: Path, known: set[str]) -> set[str]:
    """The project modules ``path`` imports (``from somlab import tracking`` is the module
    somlab.tracking when that is a module, else the package somlab)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [
                f"{node.module}.{alias.name}"
                if f"{node.module}.{alias.name}" in known
                else node.module
                for alias in node.names
            ]
        else:
            continue
        out.update(n for n in names if n.split(".")[0] in PACKAGES)
    return out


def layer(module: str) -> int | None:
    """The index of the layer ``module`` belongs to (the longest matching prefix)."""
    best, rank = -1, None
    for i, members in enumerate(LAYERS):
        for prefix in members:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    return rank


def violations(graph: dict[str, set[str]]) -> list[tuple[str, str, str]]:
    """``(importer, imported, why)`` for every import against the layers."""
    out = []
    for mod, deps in sorted(graph.items()):
        for dep in sorted(deps):
            if dep == mod or dep.startswith(mod + "."):
                continue  # a package importing its own modules
            if mod.split(".")[0] == "analysis" and mod not in ENTRY_POINTS:
                if dep.split(".")[0] != "analysis" and not listed(dep, ANALYSIS_MAY_IMPORT):
                    out.append((mod, dep, "analysis reads runs only"))
                continue
            if dep.split(".")[0] == "analysis":
                if not listed(mod, IMPORTS_ANALYSIS):
                    out.append((mod, dep, "only the CLI draws figures"))
                continue
            if mod.split(".")[0] == "studies" and dep != "somlab.config":
                out.append((mod, dep, "a study's definition imports only the config"))
                continue
            mine, theirs = layer(mod), layer(dep)
            if mine is None or theirs is None:
                out.append((mod, dep, "a module outside the layers"))
            elif theirs > mine:
                out.append((mod, dep, f"layer {mine} imports layer {theirs}"))
    return out


def graph() -> dict[str, set[str]]:
    found = modules()
    known = set(found)
    return {mod: imports(path, known) for mod, path in found.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="print only the violations")
    args = parser.parse_args(argv)
    g = graph()
    if not args.check:
        for i, members in enumerate(LAYERS):
            print(f"layer {i}: {', '.join(members)}")
        print()
        for mod, deps in sorted(g.items()):
            print(f"{mod} -> {', '.join(sorted(deps)) or '-'}")
        print()
    bad = violations(g)
    for mod, dep, why in bad:
        print(f"violation: {mod} imports {dep} ({why})")
    print(f"{len(bad)} violation(s) in {len(g)} modules")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
