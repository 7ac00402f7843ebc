"""The ``hybrid-felan`` command line.

Subcommands are modules of ``tools.commands`` registered by name below; each defines ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``. Only the command line reads files and the environment.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings

from hybrid_felan.errors import HybridFelanError

__all__ = ["COMMANDS", "main", "build_parser"]

COMMANDS = {
    "info": "hybrid_felan.tools.commands.info",
    "simulate": "hybrid_felan.tools.commands.simulate",
    "train": "hybrid_felan.tools.commands.train",
    "evaluate": "hybrid_felan.tools.commands.evaluate",
    "calibrate": "hybrid_felan.tools.commands.calibrate",
    "compare": "hybrid_felan.tools.commands.compare",
    "encode-can": "hybrid_felan.tools.commands.encode_can",
    "simulate-can": "hybrid_felan.tools.commands.simulate_can",
    "estimate": "hybrid_felan.tools.commands.estimate",
    "import": "hybrid_felan.tools.commands.import_data",
    "split": "hybrid_felan.tools.commands.split",
    "score": "hybrid_felan.tools.commands.score",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hybrid-felan", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _format_warning(message, category, filename, lineno, line=None) -> str:
    return f"hybrid-felan: {category.__name__}: {message}\n"


def main(argv: list[str] | None = None) -> int:
    warnings.formatwarning = _format_warning  # the command line speaks to people: no source lines
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except HybridFelanError as err:
        print(f"hybrid-felan {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
