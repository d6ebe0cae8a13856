"""The layer check (import-linter on importlinter.toml, which `make lint` runs) fails on each
kind of violation: each test plants one in a copy of the packages and runs the check there."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "importlinter.toml"
PACKAGES = ("somlab", "analysis", "studies")
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")

_spec = importlib.util.spec_from_file_location("layers", ROOT / "tools" / "layers.py")
layers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(layers)


def check(root: Path) -> tuple[int, str]:
    """Runs the check on the packages in ``root`` (its own folder first on sys.path, so the
    copy is what it reads, not the installed somlab); its exit status and output."""
    out = subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", "--no-logo", str(CONFIG)],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=120,
    )
    return out.returncode, out.stdout + out.stderr


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A copy of somlab, analysis and studies."""
    for package in PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("*.pyc"))
    return tmp_path


def plant(tree: Path, module: str, text: str) -> None:
    """Appends ``text`` to the file of ``module`` (created when it does not exist)."""
    path = tree.joinpath(*module.split("."))
    path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    old = path.read_text() if path.exists() else ""
    path.write_text(old + "\n" + text + "\n")


def contracts() -> list[dict]:
    return tomllib.loads(CONFIG.read_text())["contracts"]


def broken(output: str) -> list[str]:
    return [line.removesuffix(" BROKEN") for line in output.splitlines() if line.endswith("BROKEN")]


def test_the_tree_keeps_every_contract(tree):
    code, output = check(tree)
    assert code == 0, output
    assert f"Contracts: {len(contracts())} kept, 0 broken." in output
    assert "Analyzed" in output and "files" in output  # it read the copy's modules


NAMES = {c["id"]: c["name"] for c in contracts()}

PLANTED = [
    pytest.param(
        "somlab.scratch",
        "from somlab.config import RunConfig",
        "layers",
        ["The following modules are not listed as layers:", "- somlab.scratch"],
        id="unlisted-module",
    ),
    pytest.param(
        "somlab.reference",
        "from somlab.learner import PooledBackend",
        ("layers", "reference-not-pooled"),
        ["somlab.reference is not allowed to import somlab.learner:"],
        id="reference-learner-cycle",
    ),
    pytest.param(
        "somlab.optim",
        "from somlab.reference import ReferenceBackend",
        "pooled-not-reference",
        ["somlab.optim is not allowed to import somlab.reference:"],
        id="pooled-imports-reference",
    ),
    pytest.param(
        "somlab.train",
        "from somlab.evaluate import evaluate",
        "layers",
        ["somlab.train is not allowed to import somlab.evaluate:", "- somlab.train -> "],
        id="same-layer-independent",
    ),
    pytest.param(
        "somlab.games.coin",
        "def _model():\n    from somlab.models import agents\n\n    return agents",
        "layers",
        ["somlab.games is not allowed to import somlab.models:", "somlab.games.coin -> "],
        id="same-layer-inside-a-function",
    ),
    pytest.param(
        "somlab.models.network",
        "def _trainer():\n    from somlab.train import Trainer\n\n    return Trainer",
        # the trainer imports both backends: through it, each reaches the other
        ("layers", "reference-not-pooled", "pooled-not-reference"),
        ["somlab.models is not allowed to import somlab.train:", "somlab.models.network -> "],
        id="upward-inside-a-function",
    ),
    pytest.param(
        "somlab.tracking.store",
        "from somlab.runs import train_run",
        "layers",
        ["somlab.tracking is not allowed to import somlab.runs:"],
        id="upward",
    ),
    pytest.param(
        "analysis.stats",
        "import somlab.train",
        "analysis-reads-runs",
        ["analysis is not allowed to import somlab.train:", "analysis.stats -> somlab.train"],
        id="analysis-imports-train",
    ),
    pytest.param(
        "analysis.claims.base",
        "from somlab.runs import train_run",
        "analysis-reads-runs",
        ["analysis is not allowed to import somlab.runs:", "analysis.claims.base -> somlab.runs"],
        id="analysis-imports-runs",
    ),
    pytest.param(
        "analysis.stats",
        "from analysis.runs import train_runs",
        "analysis-layers",
        ["analysis.stats is not allowed to import analysis.runs:"],
        id="analysis-upward",
    ),
    pytest.param(
        "analysis.coin_reward",
        "from analysis import coin_strategy",
        "analysis-layers",
        ["analysis.coin_reward is not allowed to import analysis.coin_strategy:"],
        id="analysis-figure-imports-figure",
    ),
    pytest.param(
        "analysis.scratch",
        "from analysis.stats import final_value",
        "analysis-layers",
        ["The following modules are not listed as layers:", "- analysis.scratch"],
        id="analysis-unlisted-module",
    ),
    pytest.param(
        "somlab.runs",
        "import analysis",
        "cli-draws-figures",
        ["Illegal imports of protected package analysis:", "somlab.runs -> analysis"],
        id="not-the-cli-imports-analysis",
    ),
    pytest.param(
        "studies.ninf",
        "from somlab.train import Trainer",
        "studies-are-configs",
        ["studies is not allowed to import somlab:", "studies.ninf -> somlab.train"],
        id="study-imports-train",
    ),
    pytest.param(
        "somlab.queue",
        "import studies",
        "studies-on-the-queue",
        ["Illegal imports of protected package studies:", "somlab.queue -> studies"],
        id="queue-imports-studies",
    ),
    pytest.param(
        "somlab.tracking.queries",
        "import somlab",
        "package",
        ["somlab.tracking.queries -> somlab"],
        id="module-imports-the-package",
    ),
]


@pytest.mark.parametrize(("module", "text", "contract", "says"), PLANTED)
def test_the_check_fails_on_a_planted_violation(tree, module, text, contract, says):
    plant(tree, module, text)
    code, output = check(tree)
    print(output[output.find("Broken contracts") :])  # -s shows what each case printed
    assert code == 1, output
    expected = (contract,) if isinstance(contract, str) else contract
    assert sorted(broken(output)) == sorted(NAMES[c] for c in expected), output
    for line in says:
        assert line in output, output


def test_a_subpackage_is_one_member(tree):
    """A module split into a package keeps its place: its modules are the member's."""
    (tree / "somlab" / "outbox.py").rename(tree / "somlab" / "outbox_.py")
    (tree / "somlab" / "outbox").mkdir()
    (tree / "somlab" / "outbox_.py").rename(tree / "somlab" / "outbox" / "__init__.py")
    plant(tree, "somlab.outbox.parts", "from somlab.config import RunConfig")
    code, output = check(tree)
    assert code == 0, output


def test_the_viewer_reads_the_contracts_layers():
    rows = layers.layers()
    (contract,) = [c for c in contracts() if c["type"] == "layers" and c["id"] == "layers"]
    assert len(rows) == len(contract["layers"])
    assert rows[-1] == (("somlab.cli",), True)  # top last
    assert layers.layer_of("somlab.tracking.store", rows) == layers.layer_of(
        "somlab.tracking", rows
    )
    assert layers.layer_of("somlab.games.coin", rows) < layers.layer_of("somlab.train", rows)
    assert layers.layer_of("analysis.runs", rows) is None
    assert layers.containers() == ["somlab", "analysis", "analysis.claims"]
    inside = layers.layers(container="analysis")
    assert layers.layer_of("analysis.claims.base", inside) > layers.layer_of(
        "analysis.runs", inside
    )
    claims = layers.layers(container="analysis.claims")
    assert layers.layer_of("analysis.claims.verdicts", claims) == 0  # the rules at the bottom
    assert layers.layer_of("analysis.claims.coin", claims) == layers.layer_of(
        "analysis.claims.door", claims
    )


def test_the_viewer_prints_every_module(capsys):
    assert layers.main([]) == 0
    out = capsys.readouterr().out
    for mod in ("somlab.cli", "somlab.tracking.store", "analysis.runs", "studies.ninf"):
        assert f"\n{mod} " in out
