"""The modules of ``environments`` import one another without a cycle.

Every import statement counts, also the ones inside functions (a lazy import is still an edge).
That ``environments`` imports nothing above it is ``tests/test_layering.py``'s check.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "environments"


def _imports(path: Path) -> set[str]:
    """Dotted names of every module ``path`` imports (``from x import y``: x and x.y)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
            names |= {f"{node.module}.{alias.name}" for alias in node.names}
    return names


def _graph() -> dict[str, set[str]]:
    modules = {f"environments.{p.stem}": p for p in PACKAGE.glob("*.py")}
    modules["environments"] = modules.pop("environments.__init__")
    return {
        name: {m for m in _imports(path) if m in modules and m != name}
        for name, path in modules.items()
    }


def test_environments_modules_have_no_import_cycle():
    graph = _graph()
    graph["environments"] = set()  # the package's __init__ runs first, whoever imports a module
    state: dict[str, int] = {}  # 1: on the stack, 2: done

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycle = path[path.index(nxt) :] + [nxt] if nxt in path else [node, nxt]
                raise AssertionError(f"import cycle: {' -> '.join(cycle)}")
            if nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = 2

    for start in sorted(graph):
        if start not in state:
            visit(start, [start])
