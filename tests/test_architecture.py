"""The layout's dependency rules, read from the source with an AST walk.

Which wing may import which (README "Layout"):

- ``core`` is the method and imports nothing from ``service``;
- ``service.capture`` (the worker process) imports nothing from ``service.server`` or ``service.store``;
- ``service.server`` (the web process) reaches ``service.capture`` only through
  ``service.capture.supervisor`` (and the shared memory in ``service.shm``);
- ``service.shm`` and ``service.store`` import neither process's wing;
- nothing imports ``service.server.app`` but the entry points (``service.__main__``);
- no import cycles between modules anywhere, and no module in ``core/`` or ``service/`` over 700 lines.

Imports inside functions count (they run sooner or later); imports under ``if TYPE_CHECKING:`` do not
(they never run). ``from pkg import name`` is an edge to ``pkg.name`` when that is a module, else to
``pkg`` itself; importing ``a.b.c`` is an edge to ``a.b.c`` only (its parents' ``__init__`` files are
not counted as dependencies of the importer).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "service")
MAX_LINES = 700


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, Path]:
    found: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if "node_modules" not in path.parts:
                found[module_name(path)] = path
    return found


MODULES = project_modules()


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(node: ast.AST, here: str, is_package: bool) -> Iterator[str]:
    """Every module ``node``'s code imports, skipping ``if TYPE_CHECKING:`` bodies."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.If) and _is_type_checking(child.test):
            for other in child.orelse:
                yield from _imports(other, here, is_package)
            continue
        if isinstance(child, ast.Import):
            yield from (alias.name for alias in child.names)
        elif isinstance(child, ast.ImportFrom):
            base = child.module or ""
            if child.level:
                anchor = here.split(".") if is_package else here.split(".")[:-1]
                anchor = anchor[:len(anchor) - (child.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in child.names:
                full = f"{base}.{alias.name}"
                yield full if full in MODULES else base
        yield from _imports(child, here, is_package)


def graph() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {}
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        targets = set(_imports(tree, name, path.name == "__init__.py"))
        edges[name] = {t for t in targets if t in MODULES and t != name}
    return edges


EDGES = graph()


def in_wing(module: str, wing: str) -> bool:
    return module == wing or module.startswith(wing + ".")


def violations(source: str, forbidden: str, *, allowed: tuple[str, ...] = ()) -> list[str]:
    return sorted(f"{m} imports {t}" for m, targets in EDGES.items() if in_wing(m, source)
                  for t in targets if in_wing(t, forbidden) and t not in allowed)


def test_the_walk_sees_the_project() -> None:
    """A guard for the guard: the walk finds the modules and the edges we know are there."""
    assert {"core.extractor", "service.server.app", "service.capture.worker"} <= set(MODULES)
    assert "core.rotations" in EDGES["core.extractor"]
    assert "service.capture.supervisor" in EDGES["service.server.app"]


def test_type_checking_imports_do_not_count_and_function_imports_do() -> None:
    source = ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import service.server.app\n"
              "def f():\n    import core.rotations\n")
    found = set(_imports(ast.parse(source), "service.x", False))
    assert "core.rotations" in found and "service.server.app" not in found


def test_core_imports_nothing_from_service() -> None:
    assert violations("core", "service") == []


def test_capture_imports_neither_the_server_nor_the_store() -> None:
    assert violations("service.capture", "service.server") == []
    assert violations("service.capture", "service.store") == []


def test_the_server_reaches_capture_only_through_the_supervisor() -> None:
    assert violations("service.server", "service.capture", allowed=("service.capture.supervisor",)) == []


@pytest.mark.parametrize("wing", ["service.shm", "service.store"])
def test_shared_memory_and_store_belong_to_neither_process(wing: str) -> None:
    assert violations(wing, "service.server") + violations(wing, "service.capture") == []


def test_only_the_entry_point_imports_the_app() -> None:
    importers = sorted(m for m, targets in EDGES.items() if "service.server.app" in targets)
    assert importers == ["service.__main__"]


def _cycles() -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(EDGES[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(EDGES):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycles() -> None:
    assert _cycles() == []


def test_no_module_is_over_700_lines() -> None:
    lines = {name: len(path.read_text().splitlines()) for name, path in MODULES.items()}
    long = {name: n for name, n in lines.items() if n > MAX_LINES}
    assert long == {}
