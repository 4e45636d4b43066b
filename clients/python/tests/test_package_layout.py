"""The package's layout rules, read from the source with ``ast`` (nothing is imported):

- the import graph inside ``ata_client`` (subpackages included) has no cycle.  Module-level and
  function-level imports both count, and so do the names ``ata_client/__init__.py`` loads on
  first use (its ``_LAZY`` table); imports under ``if TYPE_CHECKING:`` do not.  Importing
  ``pkg.mod`` also runs ``pkg/__init__.py``, but that implicit edge to a parent package is not
  counted (every subpackage would be a cycle with it); ``from pkg import name`` where ``name`` is
  not a submodule is an edge to ``pkg`` itself;
- no ``import *`` anywhere under ``src/``;
- no hand-written module over 800 lines;
- unit tests are pytest files ``tests/test_*.py``: no ``test_*`` functions or ``Test*`` classes
  elsewhere under ``tests/``, and no ``unittest.TestCase``.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
TESTS = ROOT / "tests"
PACKAGE = "ata_client"
GENERATED = SRC / PACKAGE / "_proto"
MAX_LINES = 800

Graph = dict[str, set[str]]


def module_files(src: Path, package: str) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` file of ``package`` under ``src``."""
    out: dict[str, Path] = {}
    for path in sorted((src / package).rglob("*.py")):
        parts = list(path.relative_to(src).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(node: ast.AST) -> Iterable[ast.Import | ast.ImportFrom]:
    """Every import statement under ``node`` (at any depth), skipping ``if TYPE_CHECKING:`` bodies."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, (ast.Import, ast.ImportFrom)):
            yield child
        elif isinstance(child, ast.If) and _is_type_checking(child.test):
            for stmt in child.orelse:
                if isinstance(stmt, (ast.Import, ast.ImportFrom)):
                    yield stmt
                else:
                    yield from _imports(stmt)
        else:
            yield from _imports(child)


def _lazy_table(tree: ast.Module) -> list[str]:
    """The values of a module-level ``_LAZY = {name: submodule}`` table (``__init__``'s lazy names)."""
    for stmt in tree.body:
        target: ast.expr | None = None
        value: ast.expr | None = None
        if isinstance(stmt, ast.Assign) and len(stmt.targets) == 1:
            target, value = stmt.targets[0], stmt.value
        elif isinstance(stmt, ast.AnnAssign):
            target, value = stmt.target, stmt.value
        if isinstance(target, ast.Name) and target.id == "_LAZY" and isinstance(value, ast.Dict):
            return [v.value for v in value.values if isinstance(v, ast.Constant) and isinstance(v.value, str)]
    return []


def _resolve(name: str, modules: Mapping[str, Path]) -> str | None:
    """``name`` if it is a module of the package, else its longest prefix that is; None outside."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def import_graph(src: Path, package: str) -> Graph:
    """module -> the package's modules it imports."""
    modules = module_files(src, package)
    graph: Graph = {name: set() for name in modules}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        here = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets: list[str] = []
        for node in _imports(tree):
            if isinstance(node, ast.Import):
                targets.extend(alias.name for alias in node.names)
                continue
            if node.level:
                base_parts = here.split(".")
                if node.level > 1:
                    base_parts = base_parts[: -(node.level - 1)]
                base = ".".join(base_parts)
                base = f"{base}.{node.module}" if node.module else base
            else:
                base = node.module or ""
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                targets.append(sub if alias.name != "*" and sub in modules else base)
        if path.name == "__init__.py":
            targets.extend(f"{name}.{sub}" for sub in _lazy_table(tree))
        for target in targets:
            resolved = _resolve(target, modules)
            if resolved is not None and resolved != name:
                graph[name].add(resolved)
    return graph


def find_cycles(graph: Graph) -> list[list[str]]:
    """One cycle (``[a, b, ..., a]``) per strongly connected component that has one."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []

    def connect(v: str) -> None:  # Tarjan; the graph is small, recursion is fine
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component: set[str] = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1 or v in graph.get(v, ()):
                components.append(component)

    for v in sorted(graph):
        if v not in index:
            connect(v)

    cycles: list[list[str]] = []
    for component in components:
        start = min(component)
        # breadth-first inside the component: the shortest way from start back to start
        previous: dict[str, str] = {}
        frontier = [start]
        found: str | None = None
        while frontier and found is None:
            nxt: list[str] = []
            for v in frontier:
                for w in sorted(graph[v] & component):
                    if w == start:
                        found = v
                        break
                    if w not in previous:
                        previous[w] = v
                        nxt.append(w)
                if found is not None:
                    break
            frontier = nxt
        assert found is not None
        path = [found]
        while path[-1] != start:
            path.append(previous[path[-1]])
        cycles.append([*reversed(path), start])
    return sorted(cycles)


def _show(cycles: list[list[str]]) -> str:
    return "\n".join("  " + " -> ".join(cycle) for cycle in cycles)


# -- the checks ----------------------------------------------------------------------------------


def test_import_graph_has_no_cycle() -> None:
    graph = import_graph(SRC, PACKAGE)
    cycles = find_cycles(graph)
    if cycles:
        print("import cycles in ata_client:\n" + _show(cycles))
    assert not cycles, "import cycles in ata_client:\n" + _show(cycles)


def test_import_graph_sees_the_package() -> None:
    # guards the check itself: the parser must see relative, parent-relative, function-level
    # and lazy imports
    graph = import_graph(SRC, PACKAGE)
    assert {"ata_client.probe", "ata_client.adapters", "ata_client.ipc"} <= set(graph)
    assert "ata_client.servicer" in graph["ata_client.ipc"]  # module level, relative
    assert "ata_client.ipc" in graph["ata_client.backend"]  # inside serve()
    assert "ata_client.backend" in graph["ata_client.mock_server"]  # inside main()
    assert "ata_client.probe._probe" in graph["ata_client.adapters.lerobot"]  # from ..probe._probe
    assert "ata_client.probe" in graph["ata_client.adapters.openvla"]  # from ..probe import ImageSpan
    assert "ata_client" in graph["ata_client.mock_server"]  # from . import __version__
    assert "ata_client.backend" in graph["ata_client"]  # the lazy table


def _write(root: Path, files: Mapping[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")


def test_cycle_finder_finds_cycles(tmp_path: Path) -> None:
    _write(
        tmp_path,
        {
            "pkg/__init__.py": "_LAZY = {'Thing': 'lazy'}\n",
            "pkg/a.py": "from .b import x\n",
            "pkg/b.py": "def f():\n    from . import a\n",
            "pkg/lazy.py": "from . import __version__\n",
            "pkg/sub/__init__.py": "from ._impl import y\n",
            "pkg/sub/_impl.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import y\n",
            "pkg/c.py": "import pkg.sub._impl\nfrom .sub import y\n",
        },
    )
    graph = import_graph(tmp_path, "pkg")
    assert graph["pkg.sub._impl"] == set()  # TYPE_CHECKING imports do not count
    assert graph["pkg.c"] == {"pkg.sub._impl", "pkg.sub"}
    assert find_cycles(graph) == [["pkg", "pkg.lazy", "pkg"], ["pkg.a", "pkg.b", "pkg.a"]]


def test_no_star_imports() -> None:
    found = []
    for path in sorted(SRC.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and any(alias.name == "*" for alias in node.names):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not found, f"import * in: {found}"


def test_no_module_over_800_lines() -> None:
    long = {
        str(path.relative_to(ROOT)): n
        for path in sorted(SRC.rglob("*.py"))
        if GENERATED not in path.parents and (n := len(path.read_text(encoding="utf-8").splitlines())) > MAX_LINES
    }
    assert not long, f"modules over {MAX_LINES} lines (split them): {long}"


def test_unit_tests_are_pytest_files_named_test_star() -> None:
    stray = []
    for path in sorted(TESTS.rglob("*.py")):
        if path.name.endswith("_test.py"):
            stray.append(f"{path.name}: named *_test.py; tests are test_*.py")
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and any(
                (b.attr if isinstance(b, ast.Attribute) else getattr(b, "id", None)) == "TestCase" for b in node.bases
            ):
                stray.append(f"{path.name}:{node.lineno}: unittest.TestCase {node.name}")
            if path.name.startswith("test_"):
                continue
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name.startswith("test"):
                stray.append(f"{path.name}:{node.lineno}: {node.name} outside a test_*.py file")
            if isinstance(node, ast.ClassDef) and node.name.startswith("Test"):
                stray.append(f"{path.name}:{node.lineno}: {node.name} outside a test_*.py file")
    assert not stray, "\n".join(stray)
