"""The package structure of docs/architecture.md: no import cycles, short functions.

The layer contracts themselves (workbench > rl | identification > submodels, controller design
apart from the fitting code) are import-linter contracts in ``pyproject.toml``, checked by
``lint-imports`` in ``./run test``; these tests check what a layers contract cannot.
"""

from __future__ import annotations

import ast
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("workbench", "rl", "identification", "submodels")
MAX_FUNCTION_LINES = 80
#: Functions allowed to be longer, each a numeric kernel whose steps share one set of arrays.
NUMERIC_KERNELS: dict[str, str] = {}


def strongly_connected_components(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm, iterative; components of more than one node are import cycles."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == node:
                        break
                out.append(sorted(comp))
    return out


def test_tarjan_finds_a_hand_made_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    comps = strongly_connected_components(graph)
    assert sorted(map(tuple, comps)) == [("a", "b", "c"), ("d",), ("e",)]


def test_no_import_cycles_between_project_modules():
    graph = grimp.build_graph(*PACKAGES, cache_dir=None)
    modules = sorted(graph.modules)
    edges = {m: set(graph.find_modules_directly_imported_by(m)) & set(modules) for m in modules}
    # a package's __init__ importing its own submodules is not a cycle: Python runs the
    # __init__ first either way; only imports between sibling modules are
    for m in modules:
        edges[m] = {t for t in edges[m] if not t.startswith(m + ".")}
    cycles = [c for c in strongly_connected_components(edges) if len(c) > 1]
    assert cycles == [], f"import cycles: {cycles}"


def _functions(path: Path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.lineno, node.end_lineno - node.lineno + 1


@pytest.mark.parametrize("package", PACKAGES)
def test_no_function_over_80_lines(package):
    long = []
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        for name, line, n in _functions(path):
            if n > MAX_FUNCTION_LINES and f"{rel}::{name}" not in NUMERIC_KERNELS:
                long.append(f"{rel}:{line} {name} ({n} lines)")
    assert long == []


#: The signal chain's modules (docs/architecture.md, "The signal chain"): composed once, in records.
SIGNAL_CHAIN_MODULES = ("rl/chain.py", "rl/kernel.py", "rl/simulator.py", "rl/env_config.py", "rl/decisions.py",
                        "submodels/servo.py", "submodels/controllers.py", "workbench/robot/sim.py")
MAX_PARAMETERS = 12
MAX_MODULE_LINES = 600


def _parameter_counts(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            names = [p.arg for p in a.posonlyargs + a.args + a.kwonlyargs]
            n = len(names) - (names[:1] in (["self"], ["cls"])) + (a.vararg is not None) + (a.kwarg is not None)
            yield node.name, node.lineno, n


def test_parameter_count_counts_self_out():
    path = ROOT / "tests" / "test_architecture.py"
    counts = {name: n for name, _, n in _parameter_counts(path)}
    assert counts["_parameter_counts"] == 1 and counts["test_parameter_count_counts_self_out"] == 0


@pytest.mark.parametrize("module", SIGNAL_CHAIN_MODULES)
def test_signal_chain_modules_are_short_and_take_records(module):
    path = ROOT / module
    assert len(path.read_text().splitlines()) <= MAX_MODULE_LINES
    many = [f"{module}:{line} {name} ({n} parameters)" for name, line, n in _parameter_counts(path)
            if n > MAX_PARAMETERS]
    assert many == []
