"""Structure checks: every module imports on its own, and the library's import graph has no circle.

* Every module of ``vfe`` and ``vfe_env`` imports in a fresh interpreter (one child process that
  drops every ``vfe``/``vfe_env`` module from ``sys.modules`` before each import, so each one starts
  as ``python -c "import X"`` would and no earlier import can hide an import-order failure).
* The import graph of ``vfe``, read with :mod:`ast` from the source (module-level *and* function-level
  imports, relative ones resolved, ``from vfe import x`` resolved to the submodule ``vfe.x`` when there
  is one), has no cycle; every ``vfe`` import names a module (and, for ``from M import name``, a name)
  that exists; and no ``vfe`` module imports ``gymnasium``, ``stable_baselines3``, ``vfe_env`` or
  ``agents``: ``vfe`` is the library layer, the environment and the agents build on it.

Implicit parent-package imports (``import vfe.a.b`` runs ``vfe/a/__init__.py`` first) are not edges:
a package ``__init__`` that re-exports its submodules is the ordinary layout, and it is a circle only
when a submodule imports back from the package ``__init__``, which *is* an explicit edge here.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import textwrap
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LIBRARY = "vfe"
PACKAGES = ("vfe", "vfe_env")
#: Top-level packages the library layer must never import (at any level).
FORBIDDEN = ("gymnasium", "gym", "stable_baselines3", "vfe_env", "agents")

#: Edges (importer, imported) of known circles left out of the cycle search (each entry names the fix),
#: so that any *new* circle still fails; empty now. An entry whose edge no longer exists fails
#: :func:`test_cycle_allowlist_is_current`.
ALLOWED_CYCLE_EDGES: dict[tuple[str, str], str] = {}


@dataclass(frozen=True)
class Edge:
    """One import of a ``vfe`` module by another, where it is written."""

    src: str
    dst: str
    file: str
    line: int
    scope: str  # "module" (runs at import time, class bodies included) or "function"

    def __str__(self) -> str:
        return f"{self.src} -> {self.dst} ({self.file}:{self.line}, {self.scope}-level)"


@dataclass
class ImportGraph:
    """Modules of a package tree, the edges between them and the problems found while resolving."""

    modules: dict[str, Path]
    edges: list[Edge]
    forbidden: list[str]   # "module imports X (file:line)"
    unresolved: list[str]  # "module: cannot resolve ... (file:line)"


def module_files(root: Path, package: str) -> dict[str, Path]:
    """Dotted module name -> source file, for every ``*.py`` under ``root/package``."""
    out = {}
    for path in sorted((root / package).rglob("*.py")):
        if "__pycache__" in path.parts:
            continue
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _top_level_names(tree: ast.Module) -> tuple[set[str], bool]:
    """Names bound at a module's top level (descending into if/try/with/for blocks, not into defs and
    classes), and whether the module resolves names dynamically (``__getattr__`` or a star import)."""
    names: set[str] = set()
    dynamic = False

    def targets(node: ast.AST) -> Iterable[str]:
        if isinstance(node, ast.Name):
            yield node.id
        elif isinstance(node, (ast.Tuple, ast.List)):
            for elt in node.elts:
                yield from targets(elt)

    def visit(body: list[ast.stmt]) -> None:
        nonlocal dynamic
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(node.name)
                dynamic |= node.name == "__getattr__"
            elif isinstance(node, ast.Assign):
                for t in node.targets:
                    names.update(targets(t))
            elif isinstance(node, (ast.AnnAssign, ast.AugAssign)):
                names.update(targets(node.target))
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                for a in node.names:
                    if a.name == "*":
                        dynamic = True
                    else:
                        names.add(a.asname or a.name.split(".")[0])
            for field in ("body", "orelse", "finalbody"):
                if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    visit(getattr(node, field, []) or [])
            for handler in getattr(node, "handlers", []) or []:
                visit(handler.body)

    visit(tree.body)
    return names, dynamic


class _ImportCollector(ast.NodeVisitor):
    """Every Import/ImportFrom of a module with its line and whether it sits inside a function."""

    def __init__(self) -> None:
        self.depth = 0
        self.found: list[tuple[ast.Import | ast.ImportFrom, str]] = []

    def _scoped(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _scoped

    def visit_Import(self, node: ast.Import) -> None:
        self.found.append((node, "function" if self.depth else "module"))

    visit_ImportFrom = visit_Import


def build_import_graph(root: Path, package: str) -> ImportGraph:
    """Parse every module of ``root/package`` and resolve its imports of ``package`` modules."""
    modules = module_files(root, package)
    trees = {name: ast.parse(path.read_text(), filename=str(path)) for name, path in modules.items()}
    bound = {name: _top_level_names(tree) for name, tree in trees.items()}
    edges: list[Edge] = []
    forbidden: list[str] = []
    unresolved: list[str] = []

    def inside(name: str | None) -> bool:
        return name is not None and (name == package or name.startswith(package + "."))

    for src, tree in trees.items():
        path = modules[src]
        where_file = path.relative_to(root).as_posix()
        is_pkg = path.name == "__init__.py"
        collector = _ImportCollector()
        collector.visit(tree)
        for node, scope in collector.found:
            where = f"{where_file}:{node.lineno}"
            targets: list[str] = []  # the modules of `package` this statement imports
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] in FORBIDDEN:
                        forbidden.append(f"{src} imports {a.name} ({where})")
                    if inside(a.name):
                        if a.name in modules:
                            targets.append(a.name)
                        else:
                            unresolved.append(f"{src}: no module {a.name} ({where})")
            else:
                if node.level:  # relative: the importer's package, then up level - 1
                    parts = src.split(".") if is_pkg else src.split(".")[:-1]
                    parts = parts[: len(parts) - (node.level - 1)]
                    base = ".".join(parts + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                    if base.split(".")[0] in FORBIDDEN:
                        forbidden.append(f"{src} imports from {base} ({where})")
                for a in node.names if inside(base) else []:
                    if f"{base}.{a.name}" in modules:
                        targets.append(f"{base}.{a.name}")
                    elif base not in modules:
                        unresolved.append(f"{src}: no module {base} ({where})")
                    else:
                        targets.append(base)
                        names, dynamic = bound[base]
                        if a.name != "*" and not dynamic and a.name not in names:
                            unresolved.append(f"{src}: {base} defines no {a.name!r} ({where})")
            edges.extend(Edge(src, dst, where_file, node.lineno, scope) for dst in dict.fromkeys(targets))
    return ImportGraph(modules, edges, forbidden, unresolved)


def _adjacency(edges: Iterable[Edge]) -> dict[str, dict[str, Edge]]:
    graph: dict[str, dict[str, Edge]] = {}
    for e in edges:
        graph.setdefault(e.src, {}).setdefault(e.dst, e)  # the first place an edge is written
        graph.setdefault(e.dst, {})
    return graph


def circular_components(edges: Iterable[Edge]) -> list[set[str]]:
    """The strongly connected components that hold a circle (Tarjan), each a set of modules."""
    graph = _adjacency(edges)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []

    def strongconnect(v: str) -> None:  # recursion depth ≤ number of modules (a few dozen)
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph[v]:
                components.append(comp)

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return components


def find_cycles(edges: Iterable[Edge]) -> list[tuple[set[str], list[Edge]]]:
    """Per circular component: its modules and one shortest circle through its first module (the
    edges in order, each with the file and line where it is written)."""
    edges = list(edges)
    graph = _adjacency(edges)
    out = []
    for comp in circular_components(edges):
        start = min(comp)
        prev: dict[str, str] = {}
        frontier, seen, end = [start], {start}, None
        while frontier and end is None:  # breadth first, inside the component
            nxt = []
            for v in frontier:
                for w in sorted(graph[v]):
                    if w == start:
                        end = v
                        break
                    if w in comp and w not in seen:
                        seen.add(w)
                        prev[w] = v
                        nxt.append(w)
                if end is not None:
                    break
            frontier = nxt
        path = [end]
        while path[-1] != start:
            path.append(prev[path[-1]])
        path.reverse()
        path.append(start)
        out.append((comp, [graph[a][b] for a, b in zip(path, path[1:])]))
    return sorted(out, key=lambda c: min(c[0]))


def format_cycle(found: tuple[set[str], list[Edge]]) -> str:
    comp, cycle = found
    return (" -> ".join([cycle[0].src] + [e.dst for e in cycle]) + f"   (circle among {sorted(comp)})\n"
            + "\n".join(f"    {e}" for e in cycle))


@pytest.fixture(scope="module")
def graph() -> ImportGraph:
    return build_import_graph(REPO, LIBRARY)


# -- the repository ----------------------------------------------------------------------------------
def test_no_import_cycle_in_vfe(graph):
    edges = [e for e in graph.edges if (e.src, e.dst) not in ALLOWED_CYCLE_EDGES]
    cycles = find_cycles(edges)
    assert not cycles, "import cycles in vfe (module- or function-level):\n" + "\n".join(
        format_cycle(c) for c in cycles)


def test_cycle_allowlist_is_current(graph):
    """An allowed edge must still exist and still close a circle; once fixed, its entry goes."""
    present = {(e.src, e.dst) for e in graph.edges}
    circular = circular_components(graph.edges)
    stale = sorted(k for k in ALLOWED_CYCLE_EDGES
                   if k not in present or not any(k[0] in c and k[1] in c for c in circular))
    assert not stale, f"ALLOWED_CYCLE_EDGES entries that no longer close a circle (delete them): {stale}"


def test_vfe_imports_no_env_or_agent_layer(graph):
    assert not graph.forbidden, "vfe is the library layer; it must not import " + ", ".join(FORBIDDEN) + ":\n" \
        + "\n".join(graph.forbidden)


def test_every_vfe_import_resolves(graph):
    """A function-level import runs only when its function does: a stale one (a moved name) would
    surface as an ImportError in a user's run, not at import time. Resolve them all statically."""
    assert not graph.unresolved, "imports of vfe modules or names that do not exist:\n" + "\n".join(graph.unresolved)


_IMPORT_ALL = textwrap.dedent("""
    import importlib, json, sys, traceback
    names, out, forbidden = json.loads(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
    failed, leaked = {}, {}
    for name in names:
        for m in [m for m in sys.modules if m.split(".")[0] in ("vfe", "vfe_env")]:
            del sys.modules[m]
        try:
            importlib.import_module(name)
        except BaseException:
            failed[name] = traceback.format_exc()
        if name == "vfe" and "torch" in sys.modules:  # imported first of all: the lazy package root
            leaked[name] = ["torch"]
        elif name.split(".")[0] == "vfe":  # the library pass runs first: none of these may be loaded yet
            bad = sorted(f for f in forbidden if f in sys.modules)
            if bad:
                leaked[name] = bad
    with open(out, "w") as fh:
        json.dump({"failed": failed, "leaked": leaked}, fh)
""")


def test_every_module_imports_in_a_fresh_process(tmp_path):
    names = [n for pkg in PACKAGES for n in module_files(REPO, pkg)]
    names.sort(key=lambda n: (n.split(".")[0] != LIBRARY, n))  # `vfe` first, all of vfe before any vfe_env
    assert names[0] == "vfe" and "vfe.model" in names and "vfe_env.env" in names, names
    out = tmp_path / "result.json"
    proc = subprocess.run([sys.executable, "-c", _IMPORT_ALL, json.dumps(names), str(out), json.dumps(FORBIDDEN)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0 and out.is_file(), f"import runner died (rc {proc.returncode}):\n{proc.stderr[-4000:]}"
    result = json.loads(out.read_text())
    assert not result["failed"], "modules that fail to import on their own:\n" + "\n".join(
        f"--- {k}\n{v}" for k, v in result["failed"].items())
    assert not result["leaked"], ("vfe modules whose import loads the env/agent layer (or, for `vfe` "
                                  f"itself, torch, which it loads lazily): {result['leaked']}")


# -- the checker itself, on a made-up package ----------------------------------------------------------
def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))


def test_checker_finds_a_function_level_cycle_through_a_relative_import(tmp_path):
    _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "from pkg.b import g\n\ndef f():\n    return g()\n",
        "pkg/sub/__init__.py": "",
        "pkg/b.py": "def g():\n    from .sub import c\n    return c.h()\n",
        "pkg/sub/c.py": "def h():\n    from pkg import a\n    return a\n",
        "pkg/ok.py": "from pkg.a import f\n",
    })
    g = build_import_graph(tmp_path, "pkg")
    assert {(e.src, e.dst, e.scope) for e in g.edges} == {
        ("pkg.a", "pkg.b", "module"), ("pkg.b", "pkg.sub.c", "function"),
        ("pkg.sub.c", "pkg.a", "function"), ("pkg.ok", "pkg.a", "module")}
    cycles = find_cycles(g.edges)
    assert len(cycles) == 1
    text = format_cycle(cycles[0])
    assert text.splitlines()[0] == ("pkg.a -> pkg.b -> pkg.sub.c -> pkg.a   "
                                    "(circle among ['pkg.a', 'pkg.b', 'pkg.sub.c'])")
    assert "pkg/b.py:2, function-level" in text
    assert not find_cycles([e for e in g.edges if e.src != "pkg.sub.c"])


def test_checker_sees_submodules_importing_their_package_init(tmp_path):
    """``from pkg.m import Item`` in a submodule of ``pkg.m`` whose ``__init__`` imports it back (even
    inside a method) is a circle; the ``__init__`` importing its submodules alone is not."""
    _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/m/__init__.py": ("class Item:\n    def load(self):\n        from pkg.m.x import load\n"
                              "        return load()\n"),
        "pkg/m/x.py": "from pkg.m import Item\n\ndef load():\n    return Item\n",
        "pkg/n/__init__.py": "from .y import Y\n",
        "pkg/n/y.py": "Y = 1\n",
    })
    cycles = find_cycles(build_import_graph(tmp_path, "pkg").edges)
    assert [format_cycle(c).splitlines()[0] for c in cycles] == [
        "pkg.m -> pkg.m.x -> pkg.m   (circle among ['pkg.m', 'pkg.m.x'])"]


def test_checker_reports_forbidden_and_unresolved_imports(tmp_path):
    _write(tmp_path, {
        "pkg/__init__.py": "X = 1\n",
        "pkg/a.py": ("import numpy\n\ndef f():\n    import gymnasium as gym\n    from stable_baselines3 import PPO\n"
                     "    from pkg import X, Y\n    from pkg.gone import z\n    import pkg.also_gone\n"),
    })
    g = build_import_graph(tmp_path, "pkg")
    assert g.forbidden == ["pkg.a imports gymnasium (pkg/a.py:4)", "pkg.a imports from stable_baselines3 (pkg/a.py:5)"]
    assert g.unresolved == ["pkg.a: pkg defines no 'Y' (pkg/a.py:6)", "pkg.a: no module pkg.gone (pkg/a.py:7)",
                            "pkg.a: no module pkg.also_gone (pkg/a.py:8)"]
