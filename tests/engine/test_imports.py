"""The engine's import graph has no cycles, function-level imports included.

A cycle hidden in a function (``from .splat import splat`` inside a method) still ties the
modules together: neither can be understood, tested or moved without the other, and the
order of the top-level imports decides whether a fresh interpreter gets a half-initialised
module. The graph is read from the source (every ``import`` statement, wherever it is) so
that the test is fast and needs no fresh interpreters.
"""
import ast
from pathlib import Path

import pytest

ENGINE = Path(__file__).resolve().parents[2] / "engine"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ENGINE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict:
    return {_module_name(p): p for p in sorted(ENGINE.rglob("*.py"))}


def _imports(name: str, path: Path, known) -> set:
    """engine modules that ``name`` imports anywhere in its source (parent packages implied by
    Python's import machinery are not edges: they would tie every module to engine/__init__)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for a in node.names:  # `from . import export` imports the module engine.export
                sub = f"{target}.{a.name}"
                out.add(sub if sub in known else target)
    return {m for m in out if m in known and m != name}


def import_graph() -> dict:
    mods = _modules()
    return {name: _imports(name, path, mods) for name, path in mods.items()}


def find_cycle(graph: dict):
    """One cycle as a list of module names (first == last), or None."""
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        state[node] = "done"
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_graph_reader_sees_function_level_imports_and_cycles():
    graph = import_graph()
    assert "engine.splat._taichi" in graph["engine.splat"]  # imported inside splat()
    assert {"engine.export", "engine.losses", "engine.state"} <= graph["engine"]  # `from . import ...`
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_engine_import_graph_is_acyclic():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


@pytest.mark.parametrize("low", ["engine._checks", "engine.geometry", "engine._runtime"])
def test_the_shared_helpers_import_no_other_engine_module(low):
    assert import_graph()[low] == set()
