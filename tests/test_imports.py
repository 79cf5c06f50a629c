"""Imports inside the library: at module top, dependencies one way (docs/package.md).

Read from the source (``ast``), not by importing it: a function-local import is allowed only
for the few heavy dependencies of :data:`LAZY` (and the public face's ``__getattr__``), and the
graph of module-level imports between the package's modules has no circle. A fresh interpreter
then imports every module.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "tdscr_ctrl"

#: third-party packages a function may import where it uses them (docs/package.md says why)
LAZY = {
    "matplotlib": "figures only; pyplot costs ~1 s and the Agg backend is chosen before it",
    "rerun": "recordings only; ~1.2 s",
    "qpsolvers": "the alternative QP backend (--qp qpsolvers, the MPC's fallback); ~0.2 s after scipy",
    "filterpy": "the Kalman update; filterpy.kalman loads scipy.stats (~1.3 s), imported when an estimator is built",
}
#: (file, function) -> why it imports inside a function (a module of the package, or one a start should not pay for)
LAZY_OWN = {
    ("tdscr_ctrl/__init__.py", "__getattr__"):
        "the public face loads tdscr_ctrl.api (~3 s) on first use, so `import tdscr_ctrl` and `tdscr --help` do not",
    ("tdscr_ctrl/cli.py", "version"):
        "importlib.metadata (~0.1 s) only for --version and --help, so that a verb's start does not pay for it",
}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


FILES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


@cache
def _tree(module: str) -> ast.Module:
    return ast.parse(FILES[module].read_text(), str(FILES[module]))


def _imports(tree: ast.AST, *, in_functions: bool):
    """(import node, enclosing function name or None) of a module, skipping ``if TYPE_CHECKING:`` blocks."""
    found = []

    def visit(node, function):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if in_functions:
                    visit(child, function or child.name)
            elif isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                for stmt in child.orelse:
                    visit(stmt, function)
            elif isinstance(child, (ast.Import, ast.ImportFrom)):
                if (function is not None) == in_functions:
                    found.append((child, function))
            else:
                visit(child, function)

    visit(tree, None)
    return found


def _absolute(node: ast.ImportFrom, module: str) -> str:
    """The module a ``from ... import`` names, made absolute."""
    if not node.level:
        return node.module or ""
    package = module if FILES[module].name == "__init__.py" else module.rpartition(".")[0]
    base = package.split(".")[: len(package.split(".")) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def _local_imports():
    """(file, line, function, imported module) of every function-local import of the package."""
    out = []
    for module, path in FILES.items():
        for node, function in _imports(_tree(module), in_functions=True):
            targets = ([a.name for a in node.names] if isinstance(node, ast.Import)
                       else [_absolute(node, module)])
            rel = path.relative_to(PACKAGE.parent).as_posix()
            out += [(rel, node.lineno, function, target) for target in targets]
    return out


def _ancestors(module: str) -> set[str]:
    parts = module.split(".")
    return {".".join(parts[:i]) for i in range(1, len(parts))}


def _edges() -> dict[str, set[str]]:
    """module -> the package's modules its module-level imports run first."""
    edges: dict[str, set[str]] = {m: set() for m in FILES}
    for module, path in FILES.items():
        own = _ancestors(module)  # already importing when this module runs: never an edge
        for node, _ in _imports(_tree(module), in_functions=False):
            if isinstance(node, ast.Import):
                targets = [(a.name, []) for a in node.names]
            else:
                targets = [(_absolute(node, module), [a.name for a in node.names])]
            for target, names in targets:
                if target.split(".")[0] != "tdscr_ctrl":
                    continue
                edges[module] |= _ancestors(target) - own - {module}
                submodules = {f"{target}.{n}" for n in names if f"{target}.{n}" in FILES}
                edges[module] |= submodules
                if target != module and (target not in own or len(submodules) < len(names) or not names):
                    edges[module].add(target)  # names defined by the module itself
    return edges


def _circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles = []
    for start in edges:
        if start in index:
            continue
        work = [(start, iter(sorted(edges[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in edges:
                    continue
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges[child]))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        circles.append(sorted(component))
    return circles


def test_no_function_local_imports_but_the_heavy_dependencies():
    found = _local_imports()
    assert any(target.split(".")[0] == "matplotlib" for *_, target in found)  # the scan sees function bodies
    bad = [f"{rel}:{line} in {function}(): import {target}" for rel, line, function, target in found
           if target.split(".")[0] not in LAZY and (rel, function) not in LAZY_OWN]
    assert not bad, "import these at module top (docs/package.md):\n" + "\n".join(bad)


def test_the_circle_finder_finds_a_circle():
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _circles(edges) == [["a", "b", "c"]]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_module_level_imports_have_no_circle():
    edges = _edges()
    assert "tdscr_ctrl.model.catheter" in edges["tdscr_ctrl.model"]  # the graph sees package imports
    circles = _circles(edges)
    assert not circles, f"import circles: {circles}"


def test_every_module_imports_in_a_fresh_interpreter():
    code = ("import importlib, sys\n"
            f"for name in {sorted(FILES)!r}:\n"
            "    importlib.import_module(name)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=PACKAGE.parent)
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.slow
def test_each_module_imports_first():
    """Each module imported first, the package's modules forgotten between (order-dependent circles)."""
    code = ("import importlib, sys\n"
            f"for name in {sorted(FILES)!r}:\n"
            "    for key in [k for k in sys.modules if k.split('.')[0] == 'tdscr_ctrl']:\n"
            "        del sys.modules[key]\n"
            "    try:\n"
            "        importlib.import_module(name)\n"
            "    except Exception as exc:\n"
            "        sys.exit(f'{name}: {exc!r}')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=PACKAGE.parent)
    assert done.returncode == 0, done.stderr[-2000:]


def test_the_planner_imports_no_qp_solver():
    """``tdscr plan`` (commands/plan.py, trajopt/) imports neither mpc.py nor osqp nor SciPy (docs/package.md)."""
    code = ("import sys, tdscr_ctrl.commands.plan\n"
            "print(sorted(m for m in ('tdscr_ctrl.mpc', 'osqp', 'scipy', 'qpsolvers', 'tdscr_ctrl.api') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
