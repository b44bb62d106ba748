"""No import cycle among the project's modules, at any depth.

Every ``import`` and ``from ... import`` of every module of ``dobjax`` and ``tuning`` counts,
those inside functions too (they are cycles waiting for the call that closes them), relative
imports included. ``from package import name`` is an edge to the submodule ``package.name``
where there is one, else to the package; the implicit import of a module's parent packages is
not counted (every module has it).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dobjax", "tuning")


def project_modules() -> dict[str, Path]:
    """Dotted name -> file of every module of the project's packages."""
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def imported(name: str, path: Path, known: set[str]) -> set[str]:
    """The project's modules that module ``name`` (file ``path``) imports anywhere in it."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*up, *([node.module] if node.module else [])])
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                out.add(sub if sub in known else base)
    return {m for m in out if m in known and m != name}


def import_graph() -> dict[str, set[str]]:
    modules = project_modules()
    known = set(modules)
    return {name: imported(name, path, known) for name, path in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed graph as a path ``[a, b, ..., a]``, or None if it is acyclic."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_graph_sees_every_kind_of_import():
    """The parser is not vacuous: top-level, function-local and relative-free package imports."""
    graph = import_graph()
    assert "tuning.runtime" in graph["tuning.cli"]  # top level
    assert "tuning.bench.harness" in graph["tuning.cli"]  # inside cmd_bench
    assert "tuning.registry" in graph["tuning.parameterisation"]  # inside paper_gains
    assert "dobjax.controllers" in graph["dobjax.paper"]  # from dobjax import controllers
    assert "tuning.bench.workers" in graph["tuning.bench.__main__"]


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_library_never_imports_the_edge():
    """``dobjax`` is pure numerics: nothing in it imports ``tuning``."""
    graph = import_graph()
    bad = {m: sorted(t for t in ts if t.startswith("tuning")) for m, ts in graph.items()}
    assert not {m: ts for m, ts in bad.items() if m.startswith("dobjax") and ts}
