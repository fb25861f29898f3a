"""The packages import one another only downwards (docs/architecture.md, "Layers").

Every import statement of every module is read with :mod:`ast` - also the ones inside
functions, which a lazy import would otherwise hide - and an import of a package that is not
below the importer fails the test, naming the file and line.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

ALLOWED: dict[str, frozenset[str]] = {
    "core": frozenset(),
    "environments": frozenset({"core"}),
    "world_models": frozenset({"core"}),
    "planner": frozenset({"core"}),
    "tasks": frozenset({"core", "environments"}),
    "jobs": frozenset({"core", "environments", "world_models", "planner", "tasks", "rl"}),
    "rl": frozenset({"core", "world_models"}),
}
"""Package -> the project packages it may import. ``cli`` may import any; none imports it."""
PROJECT = frozenset({*ALLOWED, "cli"})


def _imported(tree: ast.AST) -> list[tuple[str, int]]:
    """Top-level names of the absolute imports in ``tree``, with their line numbers."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name.split(".")[0], node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.module.split(".")[0], node.lineno))
    return found


def upward_imports(root: Path) -> list[str]:
    """Every import in ``root``'s packages that breaks :data:`ALLOWED`, as ``file:line: a -> b``."""
    bad = []
    for package, allowed in ALLOWED.items():
        folder = root / package
        if not folder.is_dir():
            continue
        for path in sorted(folder.rglob("*.py")):
            tree = ast.parse(path.read_text(), filename=str(path))
            for name, line in _imported(tree):
                if name in PROJECT and name != package and name not in allowed:
                    bad.append(f"{path.relative_to(root)}:{line}: {package} -> {name}")
    return bad


def test_every_package_imports_only_the_layers_below_it():
    assert upward_imports(ROOT) == []


def test_every_package_of_the_project_has_a_layer():
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"tests", "benchmarks"}
    assert packages <= set(ALLOWED), f"packages without a layer: {packages - set(ALLOWED)}"


@pytest.mark.parametrize(
    ("package", "source", "expected"),
    [
        ("environments", "import planner\n", "environments -> planner"),
        ("world_models", "def f():\n    from environments import shards\n",
         "world_models -> environments"),
        ("planner", "from tasks.base import Task\n", "planner -> tasks"),
        ("core", "import world_models.config\n", "core -> world_models"),
        ("jobs", "import cli\n", "jobs -> cli"),
    ],
)
def test_an_upward_import_is_reported(tmp_path, package, source, expected):
    (tmp_path / package).mkdir()
    (tmp_path / package / "mod.py").write_text(source)
    assert [line.split(": ", 1)[1] for line in upward_imports(tmp_path)] == [expected]


def test_downward_and_relative_imports_pass(tmp_path):
    (tmp_path / "jobs").mkdir()
    (tmp_path / "jobs" / "mod.py").write_text(
        "import torch\nfrom core import files\nfrom planner import OPTIMIZERS\nfrom . import x\n"
    )
    assert upward_imports(tmp_path) == []
