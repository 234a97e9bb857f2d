"""The project's import graph is a DAG, and its packages are layered: gapplanner <- sim <- rlselect.

Every module of gapplanner, sim and rlselect is parsed with :mod:`ast`; every import that runs
counts, at module level and inside functions (a function-local import hides a cycle from
Python's import machinery, not from this graph). Imports under ``if TYPE_CHECKING:`` never run
and are left out: they name types for the type checker only.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator, Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES: tuple[str, ...] = ("gapplanner", "sim", "rlselect")


def module_name(path: Path) -> str:
    """``gapplanner/records.py`` -> ``gapplanner.records``; a package's ``__init__`` -> the package."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    """Every module of :data:`PACKAGES`, by dotted name."""
    return {module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))}


def _is_type_checking_block(node: ast.AST) -> bool:
    test = node.test if isinstance(node, ast.If) else None
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _runtime_nodes(tree: ast.AST) -> Iterator[ast.AST]:
    """Every node of ``tree`` except the bodies of ``if TYPE_CHECKING:`` blocks."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        if _is_type_checking_block(node):
            assert isinstance(node, ast.If)
            todo.extend(node.orelse)
            continue
        todo.extend(ast.iter_child_nodes(node))


def imported_names(tree: ast.AST, module: str, is_package: bool) -> Iterator[str]:
    """Dotted names of every ``import`` / ``from ... import`` in ``tree`` that runs (relative ones
    resolved; ``from a import b`` yields ``a.b`` as well as ``a``, since ``b`` may be a module)."""
    for node in _runtime_nodes(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = module.split(".") if is_package else module.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            yield base
            yield from (f"{base}.{alias.name}" for alias in node.names)


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (the nearest existing module of each name)."""
    modules = project_modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        targets: set[str] = set()
        for imported in imported_names(tree, name, path.name == "__init__.py"):
            parts = imported.split(".")
            while parts and ".".join(parts) not in modules:
                parts.pop()
            target = ".".join(parts)
            if target and target != name and not name.startswith(target + "."):  # not its own package
                targets.add(target)
        graph[name] = targets
    return graph


def find_cycle(graph: Mapping[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[a, b, ..., a]``, or None if it is acyclic (depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state:
                found = visit(nxt)
                if found is not None:
                    return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state:
            found = visit(start)
            if found is not None:
                return found
    return None


def cyclic_components(graph: Mapping[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components of ``graph`` with more than one module (Tarjan): the
    sets of modules that import each other, directly or not."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    components: list[frozenset[str]] = []

    def connect(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in index:
                connect(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(frozenset(component))

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return components


def test_find_cycle_finds_a_cycle_and_accepts_a_dag() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    graph = {"a": {"b"}, "b": {"a", "c"}, "c": {"d"}, "d": {"c"}, "e": {"a"}}
    assert sorted(map(sorted, cyclic_components(graph))) == [["a", "b"], ["c", "d"]]


def test_relative_and_function_level_imports_are_seen() -> None:
    source = "from . import x\nfrom .y import z\ndef f():\n    import sim.config\n"
    source += "if TYPE_CHECKING:\n    import t\n"
    names = set(imported_names(ast.parse(source), "pkg.mod", is_package=False))
    assert {"pkg", "pkg.x", "pkg.y", "pkg.y.z", "sim.config"} <= names
    assert "t" not in names


def test_the_project_import_graph_is_acyclic() -> None:
    graph = import_graph()
    assert len(graph) > 30, "the modules were found"
    assert "rlselect.agent_kinds" in graph["rlselect.agents"]
    for package in ("rlselect", "sim"):
        inside = {m: {t for t in ts if t.split(".")[0] == package} for m, ts in graph.items()}
        cycle = find_cycle({m: ts for m, ts in inside.items() if m.split(".")[0] == package})
        assert cycle is None, f"import cycle in {package}: " + " -> ".join(cycle or [])
    cycles = [sorted(c) for c in cyclic_components(graph)]
    assert not cycles, f"import cycles: {cycles}"


def test_packages_import_only_the_layers_below() -> None:
    graph = import_graph()
    forbidden = {"gapplanner": ("sim", "rlselect"), "sim": ("rlselect",)}
    wrong = [
        f"{module} imports {target}"
        for module, targets in graph.items()
        for target in targets
        if target.split(".")[0] in forbidden.get(module.split(".")[0], ())
    ]
    assert not wrong, wrong
