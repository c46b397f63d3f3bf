"""The architecture as the README states it: floors import downward only, and no module imports
itself back through others (function-local imports included, since they also tie modules)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.helpers import REPO_ROOT

FLOORS = ("client", "models", "service")
#: What each floor may import of the others.
ALLOWED = {"client": set(), "models": {"client"}, "service": {"client", "models"}}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO_ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return "sqpd." + ".".join(parts)


def _imports() -> dict[str, set[str]]:
    """sqpd module → the sqpd modules it imports anywhere in its body."""
    files = [p for floor in FLOORS for p in (REPO_ROOT / floor).rglob("*.py")]
    modules = {_module_name(p): p for p in files}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                base = node.module
                for alias in node.names:
                    full = f"{base}.{alias.name}"
                    targets.add(full if full in modules else base)
            elif isinstance(node, ast.Import):
                targets.update(alias.name for alias in node.names)
        graph[name] = {t for t in targets if t in modules and t != name}
    return graph


def test_floors_import_downward_only() -> None:
    wrong = [
        f"{module} imports {target}"
        for module, targets in _imports().items()
        for target in targets
        if (floor := module.split(".")[1]) != (other := target.split(".")[1])
        and other not in ALLOWED[floor]
    ]
    assert not wrong, wrong


def test_no_import_cycles() -> None:
    graph = _imports()
    # A package's __init__ is imported by its submodules implicitly; only explicit edges count.
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                cycles.append([*path[path.index(target) :], target])
            elif target not in state:
                visit(target, [*path, target])
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert not cycles, cycles


@pytest.mark.parametrize("floor", FLOORS)
def test_every_floor_has_modules(floor: str) -> None:
    assert any(m.startswith(f"sqpd.{floor}.") for m in _imports()), floor
