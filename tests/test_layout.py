"""The package layout as import rules, checked on the source (every import, also function-local ones).

- torch is imported only under ``cbp_prio/model/`` (the training subpackage);
- the core (the package-root modules) imports only the core, numpy, onnxruntime and the standard library;
- scene sources import only the core and other sources, and so do benchmarks and plots;
- the training subpackage imports no experiment (report, bench, causal, viz, commands) and no repo tool
  (``export``, ``planner_demo``).
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "cbp_prio"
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
