"""The ``cbp-prio`` console entry point.

Each subcommand lives in its own module exposing ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``; this registry maps names to modules so that a subcommand's heavy imports
(torch, SUMO, matplotlib) happen only when that subcommand runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import Final

COMMANDS: Final[dict[str, str]] = {
    "generate": "cbp_prio.sources.sumo.cli",
    "show": "cbp_prio.viz.cli",
    "train": "cbp_prio.model.train_cli",
    "evaluate": "cbp_prio.model.evaluate_cli",
    "fusion-table": "cbp_prio.model.fusion_table_cli",
    "select": "cbp_prio.select_cli",
    "bench-mi": "cbp_prio.interactivity_bench",
    "bench-select": "cbp_prio.runtime_bench",
    "report": "cbp_prio.report.cli",
    "mine": "cbp_prio.report.mine_cli",
    "convert": "cbp_prio.commands.convert",
}


def build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    """Parser with every subcommand; only the one named in ``argv`` has its module imported.

    Args:
        argv: command-line arguments without the program name.

    Returns:
        The parser.
    """
    parser = argparse.ArgumentParser(prog="cbp-prio", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    wanted = next((a for a in argv if not a.startswith("-")), None)
    for name, module_name in COMMANDS.items():
        if name == wanted:
            module = importlib.import_module(module_name)
            p = sub.add_parser(name, help=module.HELP, description=module.HELP)
            module.add_arguments(p)
            p.set_defaults(_module=module_name)
        else:
            sub.add_parser(name, help=f"(run `cbp-prio {name} -h`)", add_help=False)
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
    return int(module.run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
