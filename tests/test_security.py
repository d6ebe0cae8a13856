"""Security by inspection: every ``torch.load`` in the sources unpickles nothing but
tensors (``weights_only=True``), nothing else unpickles or runs a shell, and the UI targets
of the Makefile serve on 127.0.0.1 only (docs/RELIABILITY.md says what exposing them needs).
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SOURCE_DIRS = ("somlab", "analysis", "studies", "benchmarks", "experiments")


def sources() -> list[Path]:
    files = sorted(p for d in SOURCE_DIRS if (REPO / d).is_dir() for p in (REPO / d).rglob("*.py"))
    assert any(p.is_relative_to(REPO / "somlab") for p in files), f"no sources under {REPO}"
    return files


def where(path: Path, node: ast.AST) -> str:
    return f"{path.relative_to(REPO)}:{node.lineno}"


class Loads(ast.NodeVisitor):
    """The calls of one module that load pickles: ``torch.load`` under any import alias
    (``import torch as T``, ``from torch import load as f``, ``torch.serialization.load``),
    and ``pickle``/``marshal``/``dill``/``cloudpickle``/``joblib`` ``load(s)``."""

    PICKLERS = {"pickle", "_pickle", "cPickle", "marshal", "dill", "cloudpickle", "joblib"}

    def __init__(self) -> None:
        self.torch_names = {"torch"}
        self.torch_load_names: set[str] = set()
        self.pickler_names: set[str] = set()
        self.torch_loads: list[ast.Call] = []
        self.pickle_loads: list[ast.Call] = []

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            if alias.name == "torch":
                self.torch_names.add(alias.asname or "torch")
            if alias.name in self.PICKLERS:
                self.pickler_names.add(alias.asname or alias.name)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        for alias in node.names:
            if node.module in ("torch", "torch.serialization") and alias.name == "load":
                self.torch_load_names.add(alias.asname or "load")
            if node.module in self.PICKLERS and alias.name in ("load", "loads", "Unpickler"):
                self.pickle_loads.append(node)  # type: ignore[arg-type]

    def visit_Call(self, node: ast.Call) -> None:
        func = node.func
        chain = []
        while isinstance(func, ast.Attribute):
            chain.append(func.attr)
            func = func.value
        if isinstance(func, ast.Name):
            chain.append(func.id)
        chain.reverse()  # e.g. ["torch", "serialization", "load"]
        if (len(chain) == 1 and chain[0] in self.torch_load_names) or (
            len(chain) >= 2 and chain[0] in self.torch_names and chain[-1] == "load"
        ):
            self.torch_loads.append(node)
        if len(chain) == 2 and chain[0] in self.pickler_names and chain[1] in ("load", "loads"):
            self.pickle_loads.append(node)
        self.generic_visit(node)


def scan() -> list[tuple[Path, Loads]]:
    out = []
    for path in sources():
        visitor = Loads()
        visitor.visit(ast.parse(path.read_text(), filename=str(path)))
        out.append((path, visitor))
    return out


def test_every_torch_load_passes_weights_only_true():
    calls, offenders = 0, []
    for path, found in scan():
        for call in found.torch_loads:
            calls += 1
            ok = any(
                kw.arg == "weights_only"
                and isinstance(kw.value, ast.Constant)
                and kw.value.value is True
                for kw in call.keywords
            )
            if not ok:  # missing, False, or hidden in **kwargs
                offenders.append(where(path, call))
    assert calls >= 1, "expected at least the checkpoint load in somlab/tracking/checkpoints.py"
    assert not offenders, f"torch.load without weights_only=True at {offenders}"


def test_the_scan_sees_aliased_torch_loads():
    code = (
        "import torch as T\nfrom torch import load as L\nimport torch.serialization\n"
        "T.load(f)\nL(f, weights_only=False)\ntorch.serialization.load(f, weights_only=True)\n"
        "import pickle as P\nP.loads(b)\n"
    )
    found = Loads()
    found.visit(ast.parse(code))
    assert len(found.torch_loads) == 3
    assert len(found.pickle_loads) == 1


def test_nothing_else_unpickles():
    offenders = [where(path, node) for path, found in scan() for node in found.pickle_loads]
    assert not offenders, f"pickle-style loads (arbitrary code on load) at {offenders}"


def test_no_shell_commands():
    offenders = [
        where(path, node)
        for path in sources()
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.keyword)
        and node.arg == "shell"
        and not (isinstance(node.value, ast.Constant) and node.value.value is False)
    ]
    assert not offenders, f"shell=True (a command line open to injection) at {offenders}"


# --------------------------------------------------------------------------- Makefile
def make_dry_run(env: dict[str, str]) -> list[str]:
    """The command lines ``make ui`` and ``make dashboard`` would run (``make -n`` runs
    nothing), joined across backslash continuations."""
    proc = subprocess.run(
        ["make", "-n", "--no-print-directory", "ui", "dashboard"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.replace("\\\n", " ").splitlines()
    return [line for line in lines if "mlflow ui" in line or "optuna-dashboard" in line]


NEEDS_MAKE = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


def host_of(line: str) -> str:
    words = line.split()
    assert words.count("--host") == 1, line
    return words[words.index("--host") + 1]


@NEEDS_MAKE
def test_make_ui_and_dashboard_bind_localhost():
    env = {k: v for k, v in os.environ.items() if k not in ("HOST", "PORT")}
    lines = make_dry_run(env)
    assert len(lines) == 2, lines
    for line in lines:
        assert host_of(line) == "127.0.0.1", line
        assert "--allowed-hosts" not in line and "--cors-allowed-origins" not in line, line


@NEEDS_MAKE
def test_a_stray_host_variable_does_not_expose_the_uis():
    """tcsh exports the machine's name as HOST: the Makefile's `:=` default ignores it (only
    `make ui HOST=...` overrides it)."""
    env = dict(os.environ, HOST=os.uname().nodename)
    for line in make_dry_run(env):
        assert host_of(line) == "127.0.0.1", line
