"""The import graph of somlab, analysis and studies, by the layers of importlinter.toml.

    .venv/bin/python tools/layers.py    # the layers, then each module's layer and imports

Only a viewer: the check is import-linter's, on the contracts of importlinter.toml
(`make lint`, which `make test` runs; or `.venv/bin/lint-imports`), and this script reads its
layers from that file, so the two cannot list different layers. The graph is import-linter's
too (grimp's): imports inside functions count, and `from somlab import tracking` is the
module somlab.tracking.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

import grimp

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "importlinter.toml"


def config() -> dict:
    return tomllib.loads(CONFIG.read_text())


def containers(cfg: dict | None = None) -> list[str]:
    """The packages that have a layers contract (somlab, analysis), in the file's order."""
    cfg = cfg or config()
    return [c["containers"][0] for c in cfg["contracts"] if c["type"] == "layers"]


def layers(
    cfg: dict | None = None, container: str = "somlab"
) -> list[tuple[tuple[str, ...], bool]]:
    """The layers of ``container``'s layers contract, bottom first: each its members' full
    names and whether they are independent (``a | b``) or may import each other (``a : b``)."""
    cfg = cfg or config()
    (contract,) = [
        c for c in cfg["contracts"] if c["type"] == "layers" and c["containers"] == [container]
    ]
    out = []
    for layer in reversed(contract["layers"]):
        independent = ":" not in layer
        tails = layer.split("|" if independent else ":")
        members = tuple(f"{container}.{t.strip().strip('()')}" for t in tails)
        out.append((members, independent))
    return out


def layer_of(module: str, rows: list[tuple[tuple[str, ...], bool]]) -> int | None:
    """The index (from the bottom) of the layer ``module`` is in, a member's modules included;
    None for the container itself and for the packages outside the layers contract."""
    for i, (members, _) in enumerate(rows):
        if any(module == m or module.startswith(m + ".") for m in members):
            return i
    return None


def graph(cfg: dict) -> grimp.ImportGraph:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    return grimp.build_graph(*cfg["root_packages"], cache_dir=None)


def main(argv: list[str] | None = None) -> int:
    argparse.ArgumentParser(description=__doc__.split("\n\n")[0]).parse_args(argv)
    cfg = config()
    rows = {name: layers(cfg, name) for name in containers(cfg)}
    g = graph(cfg)

    def label(module: str) -> str:
        root = module.split(".")[0]
        i = layer_of(module, rows[root]) if root in rows else None
        return f"{module} [{i}]" if i is not None else module

    for name, its_rows in rows.items():
        print(f"layers of {name} in {CONFIG.name}, top first")
        print("  ('|': independent, ':' may import each other):")
        for i, (members, independent) in reversed(list(enumerate(its_rows))):
            print(f"  {i:2d}  {(' | ' if independent else ' : ').join(members)}")
    print("other contracts:")
    for c in cfg["contracts"]:
        if c["type"] != "layers":
            print(f"  {c['name']} ({c['type']})")
    print()
    for mod in sorted(g.modules):
        deps = sorted(g.find_modules_directly_imported_by(mod))
        print(f"{label(mod)} -> {', '.join(label(d) for d in deps) or '-'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
