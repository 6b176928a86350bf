"""The package's import graph, read statically: no import cycle among the modules of
``robodreamer.envs`` or among those of ``robodreamer.training``, and the env never imports the
policy, training, evaluation or collection code.

The graph is built with ``ast`` from every ``import`` / ``from ... import`` in a module, at
module level and inside functions alike (a deferred import is still a dependency), with
relative imports resolved against the importing module. ``from package import name`` counts
as an import of ``package.name`` when that is a module, else of ``package``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = "robodreamer"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE

#: what nothing in ``robodreamer.envs`` may import: the env is below the policies, the training
#: stages, the evaluation and the collectors
ENV_FORBIDDEN = ("robodreamer.modules", "robodreamer.training", "robodreamer.evaluation", "robodreamer.collectors")


def package_modules(root: Path = ROOT, package: str = PACKAGE) -> dict[str, Path]:
    """Dotted module name -> source file, for every ``.py`` file under ``root`` (a package's
    ``__init__.py`` is the package itself)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = (package, *path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imported_modules(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The modules of ``modules`` that ``module`` imports anywhere in its file (module level and
    inside functions), relative imports resolved. ``import a.b.c`` and ``from a.b.c import x``
    depend on the deepest module ``a.b.c`` names; ``from a import b`` on ``a.b`` when that is
    a module, else on ``a``. The packages a submodule import runs first are not counted (else
    every module would depend on its package's ``__init__``)."""
    is_package = path.name == "__init__.py"

    def deepest(name: str) -> str | None:
        parts = name.split(".")
        while parts and ".".join(parts) not in modules:
            parts.pop()
        return ".".join(parts) or None

    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(deepest(alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]  # the importer's package
                base = base[: len(base) - (node.level - 1)]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module
            for alias in node.names:
                found.add(f"{stem}.{alias.name}" if f"{stem}.{alias.name}" in modules else deepest(stem))
    found.discard(None)
    found.discard(module)
    return found


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the modules of the package it imports."""
    return {module: imported_modules(module, path, modules) for module, path in modules.items()}


def find_cycle(graph: dict[str, set[str]], nodes: set[str] | None = None) -> list[str] | None:
    """A cycle ``[a, b, ..., a]`` among ``nodes`` (default all) following only edges inside
    ``nodes``, or None. Depth-first search, in sorted order so the answer is reproducible."""
    nodes = set(graph) if nodes is None else set(nodes)
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ()) & nodes):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(nodes):
        if start not in state:
            cycle = visit(start)
            if cycle:
                return cycle
    return None


def subpackage(graph: dict[str, set[str]], package: str) -> set[str]:
    return {m for m in graph if m == package or m.startswith(package + ".")}


@pytest.fixture(scope="module")
def graph():
    return import_graph(package_modules())


def test_the_cycle_finder_finds_a_cycle_and_only_inside_the_nodes_asked_about():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"a"}}
    assert find_cycle(g) == ["a", "b", "c", "a"]
    assert find_cycle(g, {"a", "b", "d", "e"}) is None  # the edge c -> a leaves these nodes
    assert find_cycle({"a": {"a"}}) == ["a", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_graph_resolves_relative_and_deferred_imports(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from .x import thing\n")
    (pkg / "sub" / "x.py").write_text("def f():\n    from ..y import g\n    from . import z\n")
    (pkg / "sub" / "z.py").write_text("import pkg.sub.x\n")
    (pkg / "y.py").write_text("from pkg.sub import x\n")
    edges = import_graph(package_modules(pkg, "pkg"))
    assert edges["pkg.sub"] == {"pkg.sub.x"}
    assert edges["pkg.sub.x"] == {"pkg.y", "pkg.sub.z"}  # function-level, relative; z is a module
    assert edges["pkg.y"] == {"pkg.sub.x"}
    assert edges["pkg.sub.z"] == {"pkg.sub.x"}
    assert find_cycle(edges, {"pkg.sub.x", "pkg.sub.z"}) == ["pkg.sub.x", "pkg.sub.z", "pkg.sub.x"]


def test_the_graph_covers_the_package(graph):
    assert {"robodreamer.envs.g1_tracking", "robodreamer.envs.physics", "robodreamer.training.teacher"} <= set(graph)
    assert "robodreamer.envs.physics" in graph["robodreamer.envs.g1_tracking"]  # a module-level import
    assert "robodreamer.training.teacher" in graph["robodreamer.training.pipeline"]


@pytest.mark.parametrize("package", ["robodreamer.envs", "robodreamer.training"])
def test_no_import_cycle_inside(graph, package):
    cycle = find_cycle(graph, subpackage(graph, package))
    assert cycle is None, f"import cycle inside {package}: {' -> '.join(cycle)}"


def test_the_env_imports_no_policy_training_evaluation_or_collector_code(graph):
    bad = sorted(
        f"{m} imports {d}"
        for m in subpackage(graph, "robodreamer.envs")
        for d in graph[m]
        if any(d == f or d.startswith(f + ".") for f in ENV_FORBIDDEN)
    )
    assert not bad, "robodreamer.envs depends on code above it: " + "; ".join(bad)
