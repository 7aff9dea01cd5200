"""No import cycles among the project's modules, counting every import statement.

Every module under ``early/`` and ``services/`` is parsed with ``ast``, and every
``import`` and ``from ... import`` in it counts, at any depth: inside functions, in
``try`` blocks and under ``if TYPE_CHECKING:``, because a lazy or type-only import
still ties the two modules together for whoever must change them.

How an import becomes edges of the module graph:

- ``import a.b.c`` and ``from a.b.c import name`` give an edge to ``a.b.c``; if
  ``name`` is a submodule of ``a.b.c`` (``from early.envs import task``), the edge
  goes to ``a.b.c.name`` instead. Relative imports are resolved against the
  importing module's package first.
- Importing a module runs its parent packages' ``__init__`` first, so an edge to
  ``a.b.c`` also gives edges to ``a`` and ``a.b``, the packages' ``__init__``
  modules, except to the importer itself and its own parent packages: those
  have already started running by the time the importer runs, so they add no
  ordering constraint. An explicit import of a package (``import a.b``, or ``from a.b
  import name`` where ``name`` is defined in ``a/b/__init__.py``) is an edge to
  that ``__init__`` even from inside the package, since it needs the package's
  own names.

A cycle is a strongly connected component of more than one module, or a module
with an edge to itself (a package ``__init__`` importing a name from itself).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("early", "services")


@dataclass(frozen=True)
class Edge:
    """One import of ``target`` made by ``source`` at ``line``."""

    source: str
    target: str
    line: int


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the project's packages by dotted name (a package by its ``__init__``)."""
    modules: dict[str, Path] = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _parents(module: str) -> list[str]:
    """``a.b.c`` -> ``["a", "a.b"]``."""
    parts = module.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def _imported(node: ast.Import | ast.ImportFrom, module: str, is_package: bool) -> Iterator[str]:
    """The dotted names ``node`` imports, with relative imports resolved."""
    if isinstance(node, ast.Import):
        for alias in node.names:
            yield alias.name
        return
    if node.level:
        package = module if is_package else module.rpartition(".")[0]
        parts = package.split(".")
        base = ".".join(parts[: len(parts) - node.level + 1])
        base = f"{base}.{node.module}" if node.module else base
    else:
        base = node.module or ""
    for alias in node.names:
        yield f"{base}.{alias.name}"
        yield base


def import_edges(modules: dict[str, Path]) -> list[Edge]:
    """Every edge of the module graph, by the rules in this file's docstring."""
    edges: list[Edge] = []
    for module, path in modules.items():
        is_package = path.name == "__init__.py"
        # the importer and its parent packages are already running when it imports
        running = {module, *_parents(module)}
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            names = list(_imported(node, module, is_package))
            if isinstance(node, ast.ImportFrom):
                # names come as (base.alias, base) pairs: the submodule if it is one, else the base
                pairs = zip(names[::2], names[1::2], strict=True)
                targets = [sub if sub in modules else base for sub, base in pairs]
            else:
                targets = names
            for target in targets:
                if target not in modules:
                    continue
                edges.append(Edge(module, target, node.lineno))
                for parent in _parents(target):
                    if parent in modules and parent not in running:
                        edges.append(Edge(module, parent, node.lineno))
    return edges


def cycles(modules: dict[str, Path], edges: list[Edge]) -> list[list[str]]:
    """The cycles of the graph: strongly connected components of two or more modules,
    and modules that import themselves (Tarjan's algorithm)."""
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for edge in edges:
        graph[edge.source].add(edge.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for succ in sorted(graph[node]):
            if succ not in index:
                visit(succ)
                low[node] = min(low[node], low[succ])
            elif succ in on_stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1 or node in graph[node]:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(found)


def _describe(component: list[str], modules: dict[str, Path], edges: list[Edge]) -> str:
    members = set(component)
    lines = [" <-> ".join(component)]
    for edge in sorted(
        {e for e in edges if e.source in members and e.target in members},
        key=lambda e: (e.source, e.line, e.target),
    ):
        where = modules[edge.source].relative_to(ROOT)
        lines.append(f"    {where}:{edge.line}: {edge.source} -> {edge.target}")
    return "\n".join(lines)


def test_no_import_cycles() -> None:
    modules = module_files()
    edges = import_edges(modules)
    found = cycles(modules, edges)
    assert not found, "import cycles:\n" + "\n".join(_describe(c, modules, edges) for c in found)


# What an actor must not load: it steps the env with SAC's policy and scores episodes with
# SAC's critics, so the planner, the other learners, the trainer and Ray are dead weight.
NOT_FOR_ACTORS = (
    "ompl",
    "ray",
    "matplotlib",
    "early.agent",
    "early.baselines",
    "early.learner",
    "early.methods",
    "early.oracle",
    "early.train",
)


# What the command line and `early status` must not load before a command needs it: torch
# alone takes seconds of CPU to import, which every `early --help` would pay.
NOT_FOR_THE_COMMAND_LINE = ("torch", "ompl", "ray", "matplotlib", "early.sac", "early.learner")


def _unneeded_imports(module: str, unneeded: tuple[str, ...]) -> list[str]:
    code = f"import json, sys, {module}; print(json.dumps(sorted(sys.modules)))"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, check=True
    )
    loaded = json.loads(result.stdout)
    return [m for m in loaded if any(m == p or m.startswith(f"{p}.") for p in unneeded)]


def test_an_actor_loads_only_what_it_needs() -> None:
    unneeded = _unneeded_imports("services.actor.service", NOT_FOR_ACTORS)
    assert not unneeded, f"importing services.actor.service loads {unneeded}"


@pytest.mark.parametrize("module", ["services.cli", "services.status"])
def test_the_command_line_starts_without_torch(module: str) -> None:
    unneeded = _unneeded_imports(module, NOT_FOR_THE_COMMAND_LINE)
    assert not unneeded, f"importing {module} loads {unneeded}"


def _graph_of(tmp_path: Path, files: dict[str, str]) -> list[list[str]]:
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    modules = module_files(tmp_path)
    return cycles(modules, import_edges(modules))


def test_finds_lazy_type_checking_and_relative_cycles(tmp_path: Path) -> None:
    found = _graph_of(
        tmp_path,
        {
            "early/__init__.py": "",
            "early/a.py": "def f():\n    from early import b\n",
            "early/b.py": "import typing\nif typing.TYPE_CHECKING:\n    from .a import f\n",
            "early/c.py": "import early.d\n",
            "early/d.py": "from . import c\n",
            "services/__init__.py": "",
        },
    )
    assert found == [["early.a", "early.b"], ["early.c", "early.d"]]


def test_package_init_rule(tmp_path: Path) -> None:
    found = _graph_of(
        tmp_path,
        {
            # a submodule importing a sibling runs its own package's __init__ first: no cycle
            "early/__init__.py": "",
            "early/envs/__init__.py": "from early.envs.task import Task\n",
            "early/envs/task.py": "from early.envs.dynamics import step\nclass Task: ...\n",
            "early/envs/dynamics.py": "def step(): ...\n",
            # reaching a submodule runs its package's __init__, which imports back
            "early/agent.py": "from early.envs.task import Task\n",
            "early/envs/nav.py": "",
            "services/__init__.py": "from services.pkg.mod import x\n",
            "services/pkg/__init__.py": "import services.pkg.mod\n",
            "services/pkg/mod.py": "from services.pkg import y\nx = 1\n",
            "services/other.py": "",
        },
    )
    assert found == [["services.pkg", "services.pkg.mod"]]


def test_self_import_of_a_package_is_a_cycle(tmp_path: Path) -> None:
    found = _graph_of(
        tmp_path,
        {
            "early/__init__.py": "",
            "early/pkg/__init__.py": "X = 1\nfrom early.pkg import X as Y\n",
            "services/__init__.py": "",
        },
    )
    assert found == [["early.pkg"]]
