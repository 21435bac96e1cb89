"""The package structure of docs/architecture.md: no import cycles, short functions.

The layer contracts themselves (workbench > rl | identification > submodels, controller design
apart from the fitting code) are import-linter contracts in ``pyproject.toml``, checked by
``lint-imports`` in ``./run test``; these tests check what a layers contract cannot.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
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


MAX_MODULE_LINES = 600
#: The packages whose modules are kept under MAX_MODULE_LINES (each module one topic).
SIZED_PACKAGES = ("rl", "workbench/robot")
MAX_PARAMETERS = 12
#: Functions allowed more parameters: the compiled kernels' entry points, whose arguments are the
#: arrays numba receives (``module::function``).
KERNEL_ENTRY_POINTS: frozenset[str] = frozenset({"rl/mlp_kernels.py::_ppo_gradients"})


def _parameter_count(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    a = node.args
    n = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs)
    n += a.vararg is not None
    n += a.kwarg is not None
    first = (a.posonlyargs + a.args)[:1]
    if first and first[0].arg in ("self", "cls"):
        n -= 1
    return n


def _all_functions(package: str):
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield rel, node


def test_parameter_count_on_a_small_case():
    tree = ast.parse("class A:\n def f(self, a, /, b, *c, d, **e): pass\ndef g(x, y=1): pass\n")
    counts = {n.name: _parameter_count(n) for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
    assert counts == {"f": 5, "g": 2}


@pytest.mark.parametrize("package", SIZED_PACKAGES)
def test_no_module_over_600_lines(package):
    big = []
    for path in sorted((ROOT / package).rglob("*.py")):
        n = len(path.read_text().splitlines())
        if n > MAX_MODULE_LINES:
            big.append(f"{path.relative_to(ROOT).as_posix()} ({n} lines)")
    assert big == []


@pytest.mark.parametrize("package", PACKAGES)
def test_no_function_with_more_than_12_parameters(package):
    wide = [f"{rel}:{node.lineno} {node.name} ({_parameter_count(node)} parameters)"
            for rel, node in _all_functions(package)
            if _parameter_count(node) > MAX_PARAMETERS and f"{rel}::{node.name}" not in KERNEL_ENTRY_POINTS]
    assert wide == []


ISSUE_REFERENCE = re.compile(r"#.*\b(issue|task)s? \d+|\((issue|task)s? \d+", re.I)


def _comments_and_docstrings(text: str):
    """Yield (line, text) of every comment and docstring line of a Python source."""
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT:
            yield tok.start[0], tok.string
        elif tok.type == tokenize.STRING and tok.string.lstrip("rbuRBU").startswith(('"""', "'''")):
            for k, line in enumerate(tok.string.splitlines()):
                yield tok.start[0] + k, "# " + line


def test_issue_reference_pattern_on_small_cases():
    hits = [bool(ISSUE_REFERENCE.search(s)) for s in
            ("# Speed (issue 14)", "# see issue 3 for why", "# the tissue 4 model", "x = issue(4)")]
    assert hits == [True, True, False, False]


@pytest.mark.parametrize("package", PACKAGES)
def test_no_comment_cites_an_issue_number(package):
    cited = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for line, text in _comments_and_docstrings(path.read_text()):
            if ISSUE_REFERENCE.search(text):
                cited.append(f"{path.relative_to(ROOT).as_posix()}:{line} {text.strip()[:80]}")
    assert cited == []


@pytest.mark.parametrize("package", PACKAGES)
def test_no_export_is_also_the_name_of_a_submodule(package):
    import importlib
    import pkgutil

    pkg = importlib.import_module(package)
    exported = set(getattr(pkg, "__lazy_exports__", {})) | set(getattr(pkg, "__all__", ()))
    submodules = {m.name for m in pkgutil.iter_modules(pkg.__path__)}
    assert exported & submodules == set()
