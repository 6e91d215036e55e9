"""Command-line entry point: parse, dispatch to a command module, print.

Each sub-command lives in ``tracelab/cli/commands/<name>.py`` and exposes
``register(sub, common)`` which adds its parser (with ``set_defaults(func=handler)``); only the
command being run is imported (:func:`build_parser`). Handlers take the parsed
``args`` and a :class:`tracelab.cli.console.Console` and return an exit code; the console and
the mapping of errors to exit codes are in :mod:`tracelab.cli.execute`, loaded only when a
command runs. This module itself imports argparse and nothing heavy: ``tracelab --help``,
``--version`` and bad usage never load numpy, rich or any layer below the CLI (issue 15;
``tests/cli/test_startup.py``).

Exit codes: 0 ok, 1 failure (a bug or an unexpected condition), 2 bad usage or bad input.
User errors (:class:`tracelab.errors.TracelabError`) print one line, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from tracelab.cli.commands import HELP
from tracelab.version import __version__

COMMANDS = list(HELP)
#: the module of each command's parser and handler (imported for the command named only)
COMMAND_MODULE = "tracelab.cli.commands.{}"
#: the module that runs a parsed command (console, errors -> exit codes): rich + numpy, so it is
#: imported by name when a command runs, like the command modules, never for --help
EXECUTE_MODULE = "tracelab.cli.execute"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # bad usage: one line, exit 2
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _chosen(argv: list[str] | None) -> str | None:
    """The command named on the command line (the first word not an option), if any."""
    for a in sys.argv[1:] if argv is None else argv:
        if not a.startswith("-"):
            return a if a in HELP else None
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the command named in ``argv`` (all, when ``argv`` is ``"all"``) is
    imported and registered in full, the others are listed by name and help."""
    p = _Parser(prog="tracelab", description="Probabilistic intersection traffic models from logs and video.")
    p.add_argument("--version", action="version", version=f"tracelab {__version__}")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="count", default=0, help="less output (no progress bars)")
    common.add_argument("-v", "--verbose", action="count", default=0, help="more output")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    chosen = set(COMMANDS) if argv == "all" else {_chosen(argv)}
    for name in COMMANDS:
        if name in chosen:
            importlib.import_module(COMMAND_MODULE.format(name)).register(sub, common)
        else:
            sub.add_parser(name, parents=[common], help=HELP[name])
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return importlib.import_module(EXECUTE_MODULE).execute(args)


if __name__ == "__main__":
    raise SystemExit(main())
