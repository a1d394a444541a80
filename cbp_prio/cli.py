"""The ``cbp-prio`` console entry point.

Each subcommand lives in its own module exposing ``HELP`` (a one-line string literal saying what the
command does), ``add_arguments(parser)`` and ``run(args) -> int``; `COMMANDS` maps names to modules.
Only the module of the command being run is imported, so that a subcommand's heavy imports (torch,
SUMO, matplotlib) happen only when it runs; the one-line help of the others is read from their
source (the ``HELP = "..."`` assignment) without importing them.

An error that describes the user's input (a folder in use, a data or model file that is missing or
differs from its index or manifest, a malformed scene: `USER_ERRORS`) ends the command with one
line on stderr, ``cbp-prio COMMAND: error: ...``, and exit code 2 instead of a traceback.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Final

COMMANDS: Final[dict[str, str]] = {
    "generate": "cbp_prio.sources.sumo.cli",
    "counterfactuals": "cbp_prio.causal.counterfactuals_cli",
    "causal-bench": "cbp_prio.causal.bench_cli",
    "fit-combiner": "cbp_prio.causal.fit_combiner",
    "fit-fast": "cbp_prio.commands.fit_fast",
    "show": "cbp_prio.viz.cli",
    "train": "cbp_prio.model.train_cli",
    "evaluate": "cbp_prio.model.evaluate_cli",
    "fusion-table": "cbp_prio.report.fusion_table_cli",
    "select": "cbp_prio.commands.select",
    "bench-mi": "cbp_prio.bench.mi",
    "bench-select": "cbp_prio.bench.select",
    "select-agreement": "cbp_prio.bench.select_agreement",
    "lane-cap": "cbp_prio.bench.lane_cap",
    "fuzz": "cbp_prio.bench.fuzz",
    "report": "cbp_prio.report.cli",
    "mine": "cbp_prio.report.mine_cli",
    "convert": "cbp_prio.commands.convert",
    "fsck": "cbp_prio.commands.fsck",
}
"""Command name -> module (``HELP``, ``add_arguments``, ``run``)."""

USER_ERRORS: Final = (
    ("cbp_prio.io_utils", "FolderLockedError"),
    ("cbp_prio.sources.shards", "ShardError"),
    ("cbp_prio.scene", "SceneError"),
    ("cbp_prio.errors", "ModelFileError"),
    ("cbp_prio.model.data", "FeatureCacheError"),
    ("builtins", "FileNotFoundError"),
)
"""(module, class) of the errors a command reports in one line (subclasses included)."""

DESCRIPTION: Final = (
    "Conditional Behavior Prediction agent prioritisation: pick the agents an AV planner should "
    "predict in full (`select`), and the tools that generate data, train, evaluate and report on the model."
)


class CommandModuleError(RuntimeError):
    """A registered command module is missing or has no ``HELP`` string literal."""


def command_help(module_name: str) -> str:
    """The ``HELP`` line of a command module, read from its source without importing it.

    Args:
        module_name: dotted module name (a value of `COMMANDS`).

    Returns:
        The module-level ``HELP`` string.

    Raises:
        CommandModuleError: the module cannot be found or has no module-level ``HELP = "..."``.
    """
    source = _module_source(module_name)
    tree = ast.parse(source.read_text(encoding="utf-8"), filename=str(source))
    for node in tree.body:
        target, value = _assignment(node)
        if target == "HELP" and isinstance(value, ast.Constant) and isinstance(value.value, str):
            return value.value
    raise CommandModuleError(f"{source}: no module-level HELP string literal")


def _module_source(module_name: str) -> Path:
    """The ``.py`` file of a module; inside this package found by path, so no parent package is imported."""
    head, _, rest = module_name.partition(".")
    if head == __package__ and rest:
        path = Path(__file__).resolve().parent.joinpath(*rest.split(".")).with_suffix(".py")
        if path.is_file():
            return path
        raise CommandModuleError(f"{module_name}: command module not found ({path} missing)")
    spec = importlib.util.find_spec(module_name)
    if spec is None or spec.origin is None or not spec.origin.endswith(".py"):
        raise CommandModuleError(f"{module_name}: command module not found")
    return Path(spec.origin)


def _assignment(node: ast.stmt) -> tuple[str | None, ast.expr | None]:
    """Name and value of a ``NAME = value`` or ``NAME: T = value`` statement (else ``(None, None)``)."""
    if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
        return node.targets[0].id, node.value
    if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
        return node.target.id, node.value
    return None, None


def build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    """Parser with every subcommand; only the one named in ``argv`` has its module imported.

    Args:
        argv: command-line arguments without the program name.

    Returns:
        The parser.
    """
    parser = argparse.ArgumentParser(
        prog="cbp-prio",
        description=DESCRIPTION,
        epilog="run `cbp-prio COMMAND -h` for a command's options",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    wanted = next((a for a in argv if not a.startswith("-")), None)
    for name, module_name in COMMANDS.items():
        if name == wanted:
            module = importlib.import_module(module_name)
            p = sub.add_parser(name, help=module.HELP, description=module.HELP)
            module.add_arguments(p)
            p.set_defaults(_module=module_name)
        else:
            sub.add_parser(name, help=command_help(module_name), add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run a subcommand.

    Args:
        argv: arguments without the program name; defaults to ``sys.argv[1:]``.

    Returns:
        The process exit code.
    """
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(args_list)
    args = parser.parse_args(args_list)
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except Exception as e:
        if not is_user_error(e):
            raise
        print(f"cbp-prio {args.command}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2


def is_user_error(error: BaseException) -> bool:
    """Whether an error is one of `USER_ERRORS` (their modules are looked up, never imported, here).

    Args:
        error: the exception.

    Returns:
        True for a user error.
    """
    for module_name, name in USER_ERRORS:
        cls = getattr(sys.modules.get(module_name), name, None)
        if isinstance(cls, type) and isinstance(error, cls):
            return True
    return False


if __name__ == "__main__":
    raise SystemExit(main())
