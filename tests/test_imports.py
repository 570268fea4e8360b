"""The package imports cleanly: every module on its own, and no import cycle between modules.

Two graphs are read from the source with :mod:`ast`:

* the **module-level** graph (imports executed when a module is imported, ``try``/``if``
  blocks included) must be acyclic -- a cycle there breaks whichever module is imported first;
* the **full** graph also counts imports inside functions.  A cycle there is a design
  cycle dodged by a lazy import; known ones are listed in ``KNOWN_LAZY_CYCLES``.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = {"ralpmr": REPO / "src" / "ralpmr", "ralpmr_flows": REPO / "flows"}

#: Lazy-import cycles tolerated: none (the scene split, issue 15 deliverable 4, removed the last one).
KNOWN_LAZY_CYCLES: list[frozenset[str]] = []


def package_modules() -> dict[str, tuple[Path, bool]]:
    """``{dotted name: (path, is_package)}`` for every module under :data:`ROOTS`."""
    mods = {}
    for top, folder in ROOTS.items():
        for path in sorted(folder.rglob("*.py")):
            parts = [top, *path.relative_to(folder).with_suffix("").parts]
            is_pkg = parts[-1] == "__init__"
            mods[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return mods


def _import_targets(module: str, is_pkg: bool, node: ast.Import | ast.ImportFrom, mods) -> set[str]:
    """Package modules *node* imports (``from pkg import sub`` names the submodule when it is one)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        if node.level:
            base = module.split(".") if is_pkg else module.split(".")[:-1]
            base = base[: len(base) - (node.level - 1)]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module or ""
        names = [f"{target}.{a.name}" if f"{target}.{a.name}" in mods else target for a in node.names]
    out = set()
    for name in names:
        while name and name not in mods:  # `import ralpmr.io.ply as x` → ralpmr.io.ply; attributes → their module
            name = name.rpartition(".")[0]
        if name and name != module:
            out.add(name)
    return out


def _is_type_checking_block(stmt: ast.stmt) -> bool:
    """``if TYPE_CHECKING:`` -- imports only a type checker runs, never the interpreter."""
    if not isinstance(stmt, ast.If):
        return False
    test = stmt.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def import_graph(include_lazy: bool) -> dict[str, set[str]]:
    """Edges module → package modules it imports (module level only, or everywhere)."""
    mods = package_modules()
    graph = {}
    for module, (path, is_pkg) in mods.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        tree.body = [stmt for stmt in tree.body if not _is_type_checking_block(stmt)]
        if include_lazy:
            nodes = list(ast.walk(tree))
        else:  # statements run at import time: top level, and inside top-level try/if/with blocks
            nodes = [n for stmt in tree.body if not isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                                      ast.ClassDef)) for n in ast.walk(stmt)]
        graph[module] = set()
        for node in nodes:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                graph[module] |= _import_targets(module, is_pkg, node, mods)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = set()
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.add(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        found.append(frozenset(comp))
    return found


def test_cycle_finder_finds_a_cycle_and_nothing_else():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(graph) == [frozenset("abc")]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_graph_resolves_relative_and_submodule_imports():
    graph = import_graph(include_lazy=False)
    assert "ralpmr.errors" in graph["ralpmr.tooltips.models"]  # from ..errors import RalpmrError
    assert "ralpmr.tooltips.data" in graph["ralpmr.tooltips.models"]  # from .data import TOOLS
    assert "ralpmr_flows._artifacts" in graph["ralpmr_flows.train_tooltips"]


def test_module_level_imports_have_no_cycle():
    assert cycles(import_graph(include_lazy=False)) == []


def test_no_new_lazy_import_cycle():
    new = [sorted(c) for c in cycles(import_graph(include_lazy=True)) if c not in KNOWN_LAZY_CYCLES]
    assert new == []


def test_scene_has_no_lazy_import_cycle():
    scene = [sorted(c) for c in cycles(import_graph(include_lazy=True)) if any(m.startswith("ralpmr.scene") for m in c)]
    assert scene == []


_IMPORT_EACH = """
import importlib, json, sys, traceback
failed = {}
for name in json.loads(sys.stdin.read()):
    for loaded in [m for m in sys.modules if m.split(".")[0] in ("ralpmr", "ralpmr_flows")]:
        del sys.modules[loaded]  # each module is the first of the package to be imported
    try:
        importlib.import_module(name)
    except Exception as exc:
        failed[name] = f"{type(exc).__name__}: {exc}"
print(json.dumps(failed))
"""


def test_every_module_imports_first_in_a_fresh_interpreter():
    names = sorted(m for m in package_modules() if not m.endswith(".__main__"))  # __main__ runs the CLI
    proc = subprocess.run([sys.executable, "-c", _IMPORT_EACH], input=json.dumps(names), capture_output=True,
                          text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {}
