"""The package layout as import rules, checked on the source (every import, also function-local ones).

- torch is imported only under ``cbp_prio/model/`` (the training subpackage);
- the core (the package-root modules) imports only the core, numpy, onnxruntime and the standard library;
- scene sources import only the core and other sources, and so do benchmarks and plots;
- the training subpackage imports no experiment (report, bench, causal, viz, commands) and no repo tool
  (``export``, ``planner_demo``);
- no import cycle between the modules of ``cbp_prio``, ``export`` and ``planner_demo``.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "cbp_prio"
CYCLE_ROOTS = ("cbp_prio", "export", "planner_demo")
"""Top-level packages whose modules may not import each other in a cycle."""
EXPERIMENTS = frozenset({"report", "bench", "causal", "viz", "commands"})
REPO_TOOLS = frozenset({"export", "planner_demo"})
CORE_THIRD_PARTY = frozenset({"numpy", "onnxruntime"})
NOT_CORE = frozenset({"cli"})  # root-level modules that are not core maths (the CLI imports by name only)


def _imports(path: Path) -> Iterator[tuple[int, str]]:
    """(line, absolute module name) of every import statement in a file."""
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module


def _layer(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else ("core" if rel.stem not in NOT_CORE else rel.stem)


def _cbp_part(module: str) -> str | None:
    """``cbp_prio.X...`` -> X (``core`` for a package-root module); None outside the package."""
    parts = module.split(".")
    if parts[0] != "cbp_prio":
        return None
    if len(parts) == 1 or (PACKAGE / f"{parts[1]}.py").is_file():
        return "core"
    return parts[1]


FILES = sorted(PACKAGE.rglob("*.py"))


def _violations(layer: str, allowed: frozenset[str], third_party: frozenset[str] | None) -> list[str]:
    """Imports of files in ``layer`` that reach a cbp_prio part outside ``allowed`` (or a non-allowed library)."""
    bad = []
    for path in FILES:
        if _layer(path) != layer:
            continue
        for line, module in _imports(path):
            part = _cbp_part(module)
            top = module.split(".")[0]
            if part is not None and part not in allowed:
                bad.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {module}")
            elif part is None and top in REPO_TOOLS:
                bad.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports the repo tool {module}")
            elif (
                part is None
                and third_party is not None
                and top not in third_party
                and top not in sys.stdlib_module_names
                and top != "__future__"
            ):
                bad.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {module}")
    return bad


def test_torch_only_in_the_training_subpackage() -> None:
    bad = [
        f"{path.relative_to(PACKAGE.parent)}:{line} imports {module}"
        for path in FILES
        if _layer(path) != "model"
        for line, module in _imports(path)
        if module.split(".")[0] == "torch"
    ]
    assert not bad, "\n".join(bad)


def test_core_imports_only_core_numpy_onnxruntime() -> None:
    bad = _violations("core", frozenset({"core"}), CORE_THIRD_PARTY)
    assert not bad, "\n".join(bad)


def test_sources_import_only_core_and_sources() -> None:
    bad = _violations("sources", frozenset({"core", "sources"}), None)
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("layer", ["bench", "viz"])
def test_benchmarks_and_plots_import_only_core_and_sources(layer: str) -> None:
    bad = _violations(layer, frozenset({"core", "sources", layer}), None)
    assert not bad, "\n".join(bad)


def test_training_imports_no_experiment_and_no_repo_tool() -> None:
    bad = _violations("model", frozenset({"core", "sources", "model"}), None)
    assert not bad, "\n".join(bad)


def test_the_rules_see_function_local_imports(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("def g():\n    import torch.nn\n    from cbp_prio.report import page\n")
    assert list(_imports(f)) == [(2, "torch.nn"), (3, "cbp_prio.report")]
    assert _cbp_part("cbp_prio.report.page") == "report" and _cbp_part("cbp_prio.scene") == "core"
    assert _cbp_part("cbp_prio") == "core" and _cbp_part("numpy") is None


@pytest.mark.parametrize("name", ["runtime_bench", "interactivity_bench", "select_cli"])
def test_benchmarks_and_commands_are_not_in_the_package_root(name: str) -> None:
    assert not (PACKAGE / f"{name}.py").exists()


def _module_names(root: Path, packages: Sequence[str]) -> dict[str, Path]:
    """Dotted module name -> file of every ``.py`` under ``root/<package>`` (a package by its ``__init__``)."""
    out = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def import_graph(root: Path, packages: Sequence[str]) -> dict[str, set[str]]:
    """Module -> the modules it imports, among those of ``packages`` (every import statement, at module
    level or inside a function; ``from P import n`` is an edge to ``P.n`` when that is a module, else to ``P``;
    relative imports resolved; an edge to a module does not add one to its parent packages).

    Args:
        root: the folder holding the packages.
        packages: top-level package names.

    Returns:
        The adjacency sets (self-imports dropped).
    """
    modules = _module_names(root, packages)

    def known(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        edges: set[str | None] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if isinstance(node, ast.Import):
                edges.update(known(alias.name) for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
                    base = ".".join([*pkg[: len(pkg) - node.level + 1], *([base] if base else [])])
                edges.update(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else known(base) for a in node.names)
        graph[name] = {e for e in edges if e is not None and e != name}
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of a graph: its strongly connected components of more than one module.

    Args:
        graph: module -> imported modules (`import_graph`).

    Returns:
        Each cycle's modules, sorted; the cycles sorted.
    """
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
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
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(cycles)


def test_no_import_cycle_between_modules() -> None:
    cycles = import_cycles(import_graph(REPO, CYCLE_ROOTS))
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_cycle_check_sees_function_local_and_relative_imports(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    for f in ("__init__.py", "sub/__init__.py", "c.py"):
        (pkg / f).write_text("")
    (pkg / "a.py").write_text("import os\n\ndef f():\n    from pkg.sub import b\n")
    (pkg / "sub" / "b.py").write_text("from .. import a\nfrom ..c import X\n")
    graph = import_graph(tmp_path, ["pkg"])
    assert graph["pkg.a"] == {"pkg.sub.b"} and graph["pkg.sub.b"] == {"pkg.a", "pkg.c"}
    assert import_cycles(graph) == [["pkg.a", "pkg.sub.b"]]
    (pkg / "a.py").write_text("")
    assert import_cycles(import_graph(tmp_path, ["pkg"])) == []
