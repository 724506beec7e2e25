"""The import graph of pipeline/, backend/ and console/: no cycles, and the layering backend → console → pipeline.

The graph is built statically from the source with :mod:`ast`, so that imports inside functions count too:
a function-level import that only dodges a cycle at load time is still a cycle in the design. No library in
the environment does this (grimp is not installed), and the walk is short.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "backend", "console")
#: Which top-level packages each package must not import (the service sits on the console, both on the pipeline).
FORBIDDEN = {"pipeline": ("backend", "console"), "console": ("backend",)}

ImportGraph = dict[str, set[str]]


def _modules(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """Dotted module name → source file, for every module of ``packages`` under ``root``."""
    found = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _imported(module: str, path: Path, known: Mapping[str, Path]) -> Iterator[str]:
    """The names ``module`` imports anywhere in its file (relative ones resolved), most specific first."""
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
                anchor = ".".join(package[: len(package) - node.level + 1])
                base = f"{anchor}.{base}" if base else anchor
            # ``from pkg import sub`` imports the submodule when there is one, else a name of ``pkg``.
            yield from (f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names)


def import_graph(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> ImportGraph:
    """Module → the modules of ``packages`` it imports (outside libraries and self-imports left out)."""
    known = _modules(root, packages)
    graph: ImportGraph = {}
    for module, path in known.items():
        targets = set()
        for name in _imported(module, path, known):
            while name and name not in known:  # ``import a.b.name`` → the module ``a.b``
                name = name.rpartition(".")[0]
            if name and name != module:
                targets.add(name)
        graph[module] = targets
    return graph


def _reachable(graph: ImportGraph, start: str) -> set[str]:
    """The modules ``start`` imports, directly or through others."""
    seen: set[str] = set()
    stack = list(graph[start])
    while stack:
        module = stack.pop()
        if module not in seen:
            seen.add(module)
            stack.extend(graph[module])
    return seen


def import_cycles(graph: ImportGraph) -> list[list[str]]:
    """The modules caught in each cycle, sorted: those that import each other, directly or not.

    Overlapping cycles come out as one group (a strongly connected component), the set that has to be
    untangled together. A few hundred modules make the quadratic reachability walk instant.
    """
    reach = {module: _reachable(graph, module) for module in graph}
    groups = {frozenset(m for m in reach[module] if module in reach[m]) for module in graph if module in reach[module]}
    return sorted(sorted(group) for group in groups)


def layering_violations(graph: ImportGraph) -> list[str]:
    """``importer → imported`` for each import that goes up the layering of :data:`FORBIDDEN`."""
    return sorted(
        f"{module} → {target}"
        for module, targets in graph.items()
        for target in targets
        if target.split(".")[0] in FORBIDDEN.get(module.split(".")[0], ())
    )


@pytest.fixture(scope="module")
def project_graph() -> ImportGraph:
    """The import graph of the real source tree, parsed once for the tests below."""
    return import_graph()


def test_no_import_cycles(project_graph: ImportGraph) -> None:
    cycles = import_cycles(project_graph)
    assert not cycles, "modules that import each other:\n" + "\n".join(" ↔ ".join(c) for c in cycles)


def test_pipeline_imports_neither_the_service_nor_the_console(project_graph: ImportGraph) -> None:
    violations = layering_violations(project_graph)
    assert not violations, "imports against the layering backend → console → pipeline:\n" + "\n".join(violations)


def _write(root: Path, files: Mapping[str, str]) -> None:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)


def test_a_cycle_through_a_function_level_relative_import_is_reported(tmp_path: Path) -> None:
    _write(
        tmp_path,
        {
            "pipeline/__init__.py": "",
            "pipeline/a/__init__.py": "from pipeline.a.b import f\n",
            "pipeline/a/b.py": "import numpy\nfrom . import c\ndef f():\n    pass\n",
            "pipeline/a/c.py": "def g():\n    from .b import f\n    from ..d import h\n",
            "pipeline/d.py": "import pipeline.a.b as b\nfrom pipeline import a\n",
        },
    )
    graph = import_graph(tmp_path, ("pipeline",))
    assert graph["pipeline.a.c"] == {"pipeline.a.b", "pipeline.d"}
    assert graph["pipeline.d"] == {"pipeline.a.b", "pipeline.a"}
    assert import_cycles(graph) == [["pipeline.a", "pipeline.a.b", "pipeline.a.c", "pipeline.d"]]
    graph["pipeline.a.c"].discard("pipeline.d")
    assert import_cycles(graph) == [["pipeline.a.b", "pipeline.a.c"]]
    graph["pipeline.a.c"].discard("pipeline.a.b")
    assert import_cycles(graph) == []


def test_an_import_up_the_layering_is_reported(tmp_path: Path) -> None:
    _write(
        tmp_path,
        {
            "pipeline/__init__.py": "",
            "pipeline/x.py": "def f():\n    from backend.app import app\n",
            "console/__init__.py": "import pipeline.x\nfrom backend import app\n",
            "backend/__init__.py": "",
            "backend/app.py": "from console import y\nimport pipeline\n",
        },
    )
    violations = layering_violations(import_graph(tmp_path))
    assert violations == ["console → backend.app", "pipeline.x → backend.app"]
