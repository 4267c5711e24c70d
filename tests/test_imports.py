"""Dependencies between the project's modules go one way (issue 24).

The import graph is read statically (``ast``) from every module of ``mwl``, ``data_tools`` and
``benchmarks``. Its rule:

* every ``import`` / ``from ... import`` of a project module counts, wherever it stands: at the
  top of the file, under ``if TYPE_CHECKING:``, in a ``try:`` or inside a function. A
  function-local import defers a dependency, it does not remove it, so a cycle that only
  function-local imports close is still a cycle (moving one of them to the top would break an
  import). Deferring a heavy *third-party* dependency (trimesh, matplotlib) stays fine: only
  project modules are nodes of the graph.
* importing ``a.b.c`` runs the ``__init__`` of ``a`` and ``a.b`` too, so it depends on them as
  well, except on the importing module's own parent packages (which Python has already begun
  loading: a package's ``__init__`` importing its own submodules is no cycle);
  ``from a.b import c`` names the submodule ``a.b.c`` when there is one (and runs ``a.b``),
  else ``a.b`` itself, even when that is an own parent (it needs a name the package defines).
* relative imports are resolved against the importing module's package; compiled extensions
  (the ``Extension`` names of ``setup.py``, built or not) are modules without imports.

A cycle of the graph (a strongly connected component of more than one module) fails the test,
which names the modules and the file and line of every import that closes it.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from collections.abc import Iterator
from itertools import pairwise
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mwl", "data_tools", "benchmarks")


def extension_modules() -> set[str]:
    """The compiled modules ``setup.py`` declares (``Extension("mwl._obj", ...)``)."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    return {
        node.args[0].value
        for node in ast.walk(tree)
        if isinstance(node, ast.Call)
        and getattr(node.func, "id", getattr(node.func, "attr", None)) == "Extension"
        and node.args
        and isinstance(node.args[0], ast.Constant)
    }


def project_modules() -> dict[str, Path]:
    """Dotted name -> file of every module of the project's packages (a compiled extension: its
    ``setup.py``)."""
    modules = dict.fromkeys(extension_modules(), ROOT / "setup.py")
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join(parts)] = path
    return modules


def _imported(tree: ast.AST, module: str, is_package: bool, modules: set[str]) -> Iterator[tuple[str, int]]:
    """(project module, line) every import statement under ``tree`` names: ``import a.b`` names
    ``a.b``; ``from a import b`` names the submodule ``a.b`` when there is one, else ``a``."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the importing module's package, one level up per extra dot
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [f"{target}.{a.name}" if f"{target}.{a.name}" in modules else target for a in node.names]
        else:
            continue
        for name in names:
            if name in modules:
                yield name, node.lineno


def import_graph() -> dict[str, dict[str, tuple[Path, int]]]:
    """Module -> {project module it depends on: (file, line of the import)}, by the rule above."""
    modules = project_modules()
    graph: dict[str, dict[str, tuple[Path, int]]] = {}
    for module, path in modules.items():
        edges: dict[str, tuple[Path, int]] = {}
        graph[module] = edges
        if path.suffix != ".py" or path.name == "setup.py":  # a compiled extension imports nothing of ours
            continue
        is_package = path.name == "__init__.py"
        parts = module.split(".")
        own_parents = {".".join(parts[:i]) for i in range(1, len(parts) + is_package)}
        tree = ast.parse(path.read_text(), str(path))
        for name, line in _imported(tree, module, is_package, set(modules)):
            edges.setdefault(name, (path, line))  # what the statement names, even an own parent
            named = name.split(".")
            for i in range(1, len(named)):  # the packages it runs on the way
                parent = ".".join(named[:i])
                if parent not in own_parents:
                    edges.setdefault(parent, (path, line))
        edges.pop(module, None)
    return graph


def strongly_connected(graph: dict[str, dict[str, tuple[Path, int]]]) -> list[list[str]]:
    """Tarjan's strongly connected components of ``graph`` with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(root: str) -> None:  # iterative: the graph may be deeper than the recursion limit
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, successors = work[-1]
            for succ in successors:
                if succ not in index:
                    index[succ] = low[succ] = len(index)
                    stack.append(succ)
                    on_stack.add(succ)
                    work.append((succ, iter(sorted(graph[succ]))))
                    break
                if succ in on_stack:
                    low[node] = min(low[node], index[succ])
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
                        components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


def cycle_in(component: list[str], graph: dict[str, dict[str, tuple[Path, int]]]) -> list[str]:
    """One shortest cycle through the first module of ``component``, as modules."""
    members = set(component)
    start = component[0]
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for succ in sorted(graph[node]):
                if succ == start:
                    return paths[node] + [start]
                if succ in members and succ not in paths:
                    paths[succ] = paths[node] + [succ]
                    following.append(succ)
        frontier = following
    raise AssertionError(f"no cycle through {start}")  # a component always holds one


def describe(cycle: list[str], graph: dict[str, dict[str, tuple[Path, int]]]) -> str:
    steps = []
    for here, there in pairwise(cycle):
        path, line = graph[here][there]
        steps.append(f"  {here} -> {there}  ({path.relative_to(ROOT)}:{line})")
    return "\n".join(steps)


def test_graph_sees_the_project():
    graph = import_graph()
    assert {"mwl", "mwl.data", "mwl.model", "data_tools", "benchmarks"} <= set(graph)
    assert "mwl.batch" in graph["mwl.data.batching"]
    assert "mwl.data.batching" in graph["mwl.data"]
    assert "mwl.model.config" in graph["mwl.model"]  # a package importing its own submodule
    assert "mwl.model" not in graph["mwl.model.config"]  # no implicit edge to one's own package


def test_cycle_detection_on_a_known_cycle():
    graph = {"a": {"b": (ROOT, 1)}, "b": {"c": (ROOT, 2)}, "c": {"a": (ROOT, 3)}, "d": {"a": (ROOT, 4)}}
    assert strongly_connected(graph) == [["a", "b", "c"]]
    assert cycle_in(["a", "b", "c"], graph) == ["a", "b", "c", "a"]


def test_no_import_cycles():
    graph = import_graph()
    cycles = [describe(cycle_in(c, graph), graph) for c in strongly_connected(graph)]
    assert not cycles, "import cycles among the project's modules:\n" + "\n\n".join(cycles)


def _fresh_imports(module: str) -> set[str]:
    code = f"import sys, {module}; print('\\n'.join(sorted(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    return set(out.split())


def test_data_does_not_load_the_model():
    loaded = _fresh_imports("mwl.data")
    model = sorted(m for m in loaded if m == "mwl.model" or m.startswith("mwl.model."))
    assert not model, f"import mwl.data loads {model}"


def reach(graph: dict[str, dict[str, tuple[Path, int]]], start: str) -> set[str]:
    """Every module ``start`` depends on, directly or through others."""
    seen, todo = set(), [start]
    while todo:
        for succ in graph[todo.pop()]:
            if succ not in seen:
                seen.add(succ)
                todo.append(succ)
    return seen


def _under(module: str, *packages: str) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


def test_memory_cost_model_is_a_leaf():
    """The memory model depends on the model (its config; its modules to count parameters and to
    group a real batch) and on the layers beneath it, never on the data code or the tools."""
    graph = import_graph()
    memory = [m for m in graph if _under(m, "mwl.model.memory")]
    assert {"mwl.model.memory.cost", "mwl.model.memory.estimate", "mwl.model.memory.shapes"} <= set(memory)
    for module in memory:
        above = sorted(
            m
            for m in reach(graph, module)
            if _under(m, "mwl.data", "mwl.cli", "mwl.lit", "mwl.predict", "benchmarks", "data_tools")
        )
        assert not above, f"{module} depends on {above}"
    loaded = _fresh_imports("mwl.model.memory")
    assert not {m for m in loaded if _under(m, "mwl.data", "benchmarks")}, (
        "import mwl.model.memory loads them"
    )


def test_pretrained_is_io_beneath_the_model():
    graph = import_graph()
    model = sorted(m for m in reach(graph, "mwl.pretrained") if _under(m, "mwl.model"))
    assert not model, f"mwl.pretrained depends on {model}"
    assert "mwl.pretrained" in graph["mwl.model.meshweaver"]
