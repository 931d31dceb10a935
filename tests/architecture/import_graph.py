"""The tree's import graph, read from the sources with ``ast`` (nothing is imported).

Every ``import`` and ``from ... import`` statement counts, wherever it is: at module level, under
``if TYPE_CHECKING:``, inside a function or a ``try``. A name imported from a package is an edge
to the submodule when a submodule of that name exists (``from fite_core.body import lbs``), else
to the package itself (its ``__init__``). Relative imports are resolved against the importing
module's package.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
"""The repository root."""

PACKAGES = ("fite_core", "api", "worker", "bench", "tools", "testkit")
"""Top-level folders whose imports are checked."""

ALL_PACKAGES = (*PACKAGES, "tests")
"""Top-level folders whose modules are known by name (to tell ``from pkg import submodule`` apart)."""

EXCLUDED_PARTS = frozenset({"node_modules", "__pycache__", ".venv"})


@dataclass(frozen=True)
class Import:
    """One import statement's edge: ``source`` imports ``target`` at ``path:line``."""

    source: str
    target: str
    path: Path
    line: int

    @property
    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"

    def __str__(self) -> str:
        return f"{self.where}: {self.source} imports {self.target}"


def module_name(path: Path) -> str:
    """``fite_core/body/lbs.py`` -> ``fite_core.body.lbs``; a package's ``__init__.py`` -> the package."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def source_files(packages: Iterable[str] = PACKAGES) -> Iterator[Path]:
    """The ``.py`` files of ``packages`` (no virtual environments, npm trees or caches)."""
    for package in packages:
        for path in sorted((ROOT / package).rglob("*.py")):
            if not EXCLUDED_PARTS.intersection(path.relative_to(ROOT).parts):
                yield path


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def _resolve_relative(module: str, is_package: bool, level: int, name: str | None) -> str:
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join([*base, name] if name else base)


def _targets(node: ast.AST, module: str, is_package: bool, known: set[str]) -> Iterator[str]:
    if isinstance(node, ast.Import):
        for alias in node.names:
            yield alias.name
    elif isinstance(node, ast.ImportFrom):
        base = _resolve_relative(module, is_package, node.level, node.module) if node.level else (node.module or "")
        for alias in node.names:
            sub = f"{base}.{alias.name}"
            yield sub if sub in known else base


def read_imports(packages: Iterable[str] = PACKAGES) -> list[Import]:
    """Every import edge of the modules of ``packages`` (targets outside the tree included)."""
    files = list(source_files(packages))
    known = {module_name(p) for p in source_files(ALL_PACKAGES)}
    edges = []
    for path in files:
        module = module_name(path)
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                for target in _targets(node, module, _is_package(path), known):
                    edges.append(Import(module, target, path, node.lineno))
    return sorted(edges, key=lambda e: (e.where, e.target))


def within(name: str, package: str) -> bool:
    """Whether module ``name`` is ``package`` or below it."""
    return name == package or name.startswith(package + ".")


def cycles(edges: Iterable[Import]) -> list[list[Import]]:
    """One cycle of edges through each strongly connected group of modules (Tarjan, iterative)."""
    graph: dict[str, list[Import]] = {}
    for e in edges:
        if e.source != e.target:
            graph.setdefault(e.source, []).append(e)
            graph.setdefault(e.target, [])
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    groups: list[set[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(graph[root]))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            for edge in children:
                child = edge.target
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(graph[child])))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    group = set()
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        group.add(member)
                        if member == node:
                            break
                    if len(group) > 1:
                        groups.append(group)
    return [_cycle_in(group, graph) for group in groups]


def _cycle_in(group: set[str], graph: dict[str, list[Import]]) -> list[Import]:
    """A shortest cycle through the first module of ``group`` (breadth-first inside the group)."""
    start = min(group)
    came: dict[str, Import] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for node in frontier:
            for edge in graph[node]:
                if edge.target not in group:
                    continue
                if edge.target == start:
                    path = [edge]
                    while path[0].source != start:
                        path.insert(0, came[path[0].source])
                    return path
                if edge.target not in came:
                    came[edge.target] = edge
                    nxt.append(edge.target)
        frontier = nxt
    raise AssertionError(f"no cycle found in the strongly connected group {sorted(group)}")
