"""One home for each default (issue #30, item 3): SOM's inference settings default only in
:class:`somlab.config.InferenceConfig`. Everywhere else in ``somlab/`` a parameter or a
dataclass field named like one of its fields (``lr``, ``inference_lr``, ...) takes no literal
default, and no call passes its default value as a literal: the settings come from a run's
config (:class:`somlab.backend.records.InferenceSettings`) or are required arguments."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

from somlab.config import InferenceConfig

SOMLAB = Path(__file__).resolve().parent.parent / "somlab"
HOME = SOMLAB / "config.py"
DEFAULTS = {f.name: f.default for f in dataclasses.fields(InferenceConfig)}


def literal(node: ast.expr | None) -> tuple[bool, object]:
    """Whether ``node`` is a literal (a constant, or a negated one), and its value."""
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        ok, value = literal(node.operand)
        return ok, -value if ok else None
    if isinstance(node, ast.Constant) and node.value is not None:
        return True, node.value
    return False, None


def field_of(name: str) -> str | None:
    """The InferenceConfig field ``name`` is named like: the field itself, or a name ending
    in ``_<field>`` (``inference_lr``, ``sgd_num_steps``)."""
    return next((f for f in DEFAULTS if name == f or name.endswith("_" + f)), None)


def defaults_written(path: Path, root: Path = SOMLAB.parent) -> list[str]:
    """``path:line name=value`` (``path`` relative to ``root``) for each default of
    InferenceConfig written again in ``path``: a function parameter or a class field (a
    dataclass's) named like a field with a literal default, or a call's keyword named like a
    field given the field's default."""
    found = []
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        pairs: list[tuple[str, ast.expr | None, bool]] = []  # (name, value, any literal)
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            args = node.args
            positional = args.posonlyargs + args.args
            with_defaults = positional[len(positional) - len(args.defaults) :]
            pairs += [(a.arg, d, True) for a, d in zip(with_defaults, args.defaults, strict=True)]
            pairs += [
                (a.arg, d, True) for a, d in zip(args.kwonlyargs, args.kw_defaults, strict=True)
            ]
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name):
                    pairs.append((item.target.id, item.value, True))
        elif isinstance(node, ast.Call):
            pairs += [(k.arg, k.value, False) for k in node.keywords if k.arg is not None]
        for name, value, any_literal in pairs:
            field = field_of(name)
            ok, got = literal(value)
            if field is None or not ok:
                continue
            if any_literal or got == DEFAULTS[field]:
                found.append(f"{path.relative_to(root)}:{value.lineno} {name}={got!r}")
    return found


def test_inference_defaults_have_one_home():
    written = [
        hit
        for path in sorted(SOMLAB.rglob("*.py"))
        if path != HOME
        for hit in defaults_written(path)
    ]
    assert written == [], (
        "a default of InferenceConfig written again outside somlab/config.py; take it from "
        f"the run's config (InferenceSettings.from_config) or make it required: {written}"
    )


def test_the_scan_finds_each_kind_of_second_default(tmp_path):
    """A planted file with each kind of duplicate: every one is found, and nothing else."""
    planted = tmp_path / "planted.py"
    planted.write_text(
        "from dataclasses import dataclass\n"
        "\n"
        "def infer(z, lr=0.1, *, temperature: float = 1.0):\n"  # two parameter defaults
        "    return z\n"
        "\n"
        "@dataclass\n"
        "class Settings:\n"
        "    num_steps: int = 10\n"  # a field's default, whatever its value
        "    inference_method: str = 'sgd'\n"
        "    lr: float = lr_from_config\n"  # not a literal: the config's value
        "\n"
        "infer(1.0, lr=0.1)\n"  # the default's value as a literal keyword
        "infer(1.0, lr=0.5)\n"  # another value: a choice, not a default
        "adam(weight_decay=0.0, steps=-1)\n"
    )
    names = sorted(hit.split(" ")[1] for hit in defaults_written(planted, tmp_path))
    assert names == [
        "inference_method='sgd'",
        "lr=0.1",
        "lr=0.1",
        "num_steps=10",
        "temperature=1.0",
    ]
