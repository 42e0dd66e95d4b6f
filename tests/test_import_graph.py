"""The project's module graph: no import circles, and dependencies point one way (DESIGN.md section 2).

The graph is read from the source with ``ast``, never by importing, so an import that runs
only inside a function counts as much as one at the top of a module: a lazy import hides a
circle from the interpreter until the day both halves run, it does not remove it.

Nodes are the modules of the packages ``pyproject.toml`` maps (``digit/`` is ``recal.digit``,
``digit/sensors.py`` is ``recal.digit.sensors``, ``digit/__init__.py`` is ``recal.digit``).
Edges, for every ``import`` and ``from ... import`` anywhere in a module's file:

- relative imports resolve against the importing module's package (``from .x import y`` in
  ``recal.learning.student`` is ``recal.learning.x``; in ``recal/learning/__init__.py`` too);
- ``import a.b.c`` is an edge to ``a.b.c`` alone: the parents ``a`` and ``a.b`` that Python
  runs first are not edges, or every submodule would depend on its own package's
  ``__init__``, and an ``__init__`` that imports its submodules would close a circle with each;
- ``from pkg import name`` where ``pkg.name`` is a submodule is an edge to that submodule;
- ``from pkg import name`` where ``name`` is an object that ``pkg/__init__.py`` re-exports
  (``from .sub import name`` there) is an edge to the module that defines ``name``, followed
  through re-exporting ``__init__`` files; a name the ``__init__`` defines itself (or takes
  from a ``*`` import) is an edge to the package. A package ``__init__`` is a facade: what the importer needs is the module that
  defines the name, and an edge to the facade would tie every module that uses the package's
  public names to all of its submodules, a circle on paper and none in the code;
- ``from module import name`` where ``module`` is a plain module is an edge to that module,
  whatever ``name`` is (importing it runs the module).

A cycle is a strongly connected component with more than one module, or a module importing
itself. What this does not see: a submodule that imports its package's facade while that
``__init__`` is still running can fail on the order of the ``__init__``'s imports without any
circle between modules; ``tests/test_imports.py`` imports every module and catches that.
"""

from __future__ import annotations

import ast
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: What each package may import of the project besides itself (DESIGN.md section 2). The
#: shield sits in teachers/ (beside the teachers it falls back for), so digit/ needs no teacher.
ALLOWED = {
    "recal.safety": set(),
    "recal.digit": {"recal.safety"},
    "recal.teachers": {"recal.safety", "recal.digit"},
    "recal.learning": {"recal.digit"},
    "recal.evaluations": {"recal.safety", "recal.digit", "recal.teachers", "recal.learning"},
}


@dataclass(frozen=True)
class Edge:
    """``source`` imports ``target`` at ``line`` of ``path``; ``lazy``: inside a function."""

    source: str
    target: str
    path: Path
    line: int
    lazy: bool

    def __str__(self) -> str:
        where = f"{self.path.relative_to(ROOT) if self.path.is_relative_to(ROOT) else self.path.name}:{self.line}"
        return f"{self.source} -> {self.target} ({where}{', lazy' if self.lazy else ''})"


def package_dirs(root: Path = ROOT) -> dict[str, Path]:
    """Import name -> folder, as ``[tool.setuptools.package-dir]`` maps them."""
    config = tomllib.loads((root / "pyproject.toml").read_text())
    return {name: root / folder for name, folder in config["tool"]["setuptools"]["package-dir"].items()}


def discover(packages: dict[str, Path]) -> dict[str, Path]:
    """Module name -> file, for every ``.py`` file under each package folder."""
    modules = {}
    for package, folder in packages.items():
        for path in sorted(folder.rglob("*.py")):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join([package, *parts])] = path
    return modules


class ModuleGraph:
    """The import edges between ``modules`` (name -> file), by the rules of the module docstring."""

    def __init__(self, modules: dict[str, Path]):
        self.modules = modules
        self.trees = {name: ast.parse(path.read_text(), str(path)) for name, path in modules.items()}
        self.edges = [edge for name in modules for edge in self._edges_of(name)]

    def is_package(self, name: str) -> bool:
        return name in self.modules and self.modules[name].name == "__init__.py"

    def _base(self, module: str, node: ast.ImportFrom) -> str:
        """The absolute module a ``from`` import reads from."""
        if node.level == 0:
            return node.module or ""
        package = module if self.is_package(module) else module.rpartition(".")[0]
        parts = package.split(".")
        head = parts[: len(parts) - node.level + 1]
        return ".".join(head + ([node.module] if node.module else []))

    def defining_module(self, module: str, name: str, seen: frozenset = frozenset()) -> str:
        """The module whose object ``from module import name`` binds (re-exports followed)."""
        if f"{module}.{name}" in self.modules:
            return f"{module}.{name}"
        if not self.is_package(module) or (module, name) in seen:
            return module
        for node in self.trees[module].body:  # the facade's own top-level bindings
            if isinstance(node, ast.ImportFrom):
                base = self._base(module, node)
                for alias in node.names:
                    if (alias.asname or alias.name) == name and base in self.modules:
                        return self.defining_module(base, alias.name, seen | {(module, name)})
        return module

    def _edges_of(self, module: str):
        path = self.modules[module]
        lazy = {id(n) for f in ast.walk(self.trees[module]) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))}
        for node in ast.walk(self.trees[module]):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = self._base(module, node)
                targets = [self.defining_module(base, alias.name) for alias in node.names] if base in self.modules \
                    else [f"{base}.{alias.name}" for alias in node.names]  # e.g. ``from recal import digit``
            for target in dict.fromkeys(targets):  # one edge per statement and target
                if target in self.modules:
                    yield Edge(module, target, path, node.lineno, id(node) in lazy)

    def cycles(self) -> list[list[str]]:
        """Every strongly connected component with more than one module, or with a self-loop
        (Tarjan's algorithm), each sorted, in sorted order."""
        succ: dict[str, set[str]] = {name: set() for name in self.modules}
        for edge in self.edges:
            succ[edge.source].add(edge.target)
        index: dict[str, int] = {}
        low: dict[str, int] = {}
        stack: list[str] = []
        on_stack: set[str] = set()
        found = []

        def visit(v: str) -> None:
            index[v] = low[v] = len(index)
            stack.append(v)
            on_stack.add(v)
            for w in sorted(succ[v]):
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
                if len(component) > 1 or v in succ[v]:
                    found.append(sorted(component))

        for v in sorted(self.modules):
            if v not in index:
                visit(v)
        return sorted(found)

    def edges_within(self, component: list[str]) -> list[Edge]:
        inside = set(component)
        return sorted((e for e in self.edges if e.source in inside and e.target in inside),
                      key=lambda e: (e.source, e.target, e.line))


def top_package(module: str, packages) -> str:
    return max((p for p in packages if module == p or module.startswith(p + ".")), key=len)


@pytest.fixture(scope="module")
def project_graph() -> ModuleGraph:
    return ModuleGraph(discover(package_dirs()))


def test_the_project_has_no_import_cycles(project_graph):
    cycles = project_graph.cycles()
    report = "\n".join(f"cycle {' <-> '.join(c)}:\n    " + "\n    ".join(map(str, project_graph.edges_within(c)))
                       for c in cycles)
    assert not cycles, f"{len(cycles)} import cycle(s), lazy imports included:\n{report}"


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_only_what_the_design_allows(project_graph, package):
    packages = package_dirs()
    assert package in packages, f"{package}: not in pyproject.toml's package-dir"
    wrong = [e for e in project_graph.edges if top_package(e.source, packages) == package
             and top_package(e.target, packages) not in ALLOWED[package] | {package}]
    assert not wrong, f"{package} may import only {sorted(ALLOWED[package])}:\n" + "\n".join(map(str, wrong))


def test_every_mapped_package_has_a_layer():
    assert set(package_dirs()) == set(ALLOWED)


# -- the graph's rules, on a small project in a temporary folder ------------------------------

def _toy(tmp_path: Path, files: dict[str, str]) -> ModuleGraph:
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return ModuleGraph(discover({"top.a": tmp_path / "a", "top.b": tmp_path / "b"}))


def _pairs(graph: ModuleGraph) -> set[tuple[str, str]]:
    return {(e.source, e.target) for e in graph.edges}


def test_relative_and_lazy_imports_are_edges(tmp_path):
    graph = _toy(tmp_path, {
        "a/__init__.py": "",
        "a/x.py": "from .y import f\n",
        "a/y.py": "def f():\n    from . import x\n    from top.b.z import g\n",
        "b/__init__.py": "",
        "b/z.py": "g = 1\n",
    })
    assert _pairs(graph) == {("top.a.x", "top.a.y"), ("top.a.y", "top.a.x"), ("top.a.y", "top.b.z")}
    assert [e.lazy for e in graph.edges if e.source == "top.a.y"] == [True, True]
    assert graph.cycles() == [["top.a.x", "top.a.y"]]


def test_a_facade_reexport_points_to_the_defining_module_not_the_package(tmp_path):
    graph = _toy(tmp_path, {
        "a/__init__.py": "from .x import X\nfrom .y import Y\nLIMIT = 3\n",
        "a/x.py": "X = 1\n",
        "a/y.py": "from top.a import X, LIMIT\nY = X\n",
        "b/__init__.py": "from .z import *\n",
        "b/z.py": "import top.a.y\nfrom top import a\n",
    })
    assert _pairs(graph) == {("top.a", "top.a.x"), ("top.a", "top.a.y"), ("top.a.y", "top.a.x"),
                             ("top.a.y", "top.a"), ("top.b", "top.b.z"), ("top.b.z", "top.a.y"),
                             ("top.b.z", "top.a")}
    # y reads LIMIT from the facade itself: a real circle (y runs inside a's __init__)
    assert graph.cycles() == [["top.a", "top.a.y"]]


def test_a_module_importing_itself_is_a_cycle(tmp_path):
    graph = _toy(tmp_path, {"a/__init__.py": "", "a/x.py": "def f():\n    from top.a.x import f\n", "b/__init__.py": ""})
    assert graph.cycles() == [["top.a.x"]]
