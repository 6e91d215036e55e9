"""Command-line entry point: parse, dispatch to a command module, print.

A sub-command is three things: its one-line help in :data:`tracelab.cli.commands.HELP` (the
table of commands, in order), its parser in ``tracelab/cli/parsers/<name>.py``
(``register(sub, common)``, argparse only, returns the parser) and its handler
``handler(args, console) -> int`` in ``tracelab/cli/commands/<name>.py``. Only the command
named on the command line is imported: its parser module to parse, then its handler module to
run (:func:`build_parser`, :func:`main`). A command without a parser module registers itself
from its handler module (``register(sub, common)`` with ``set_defaults(func=handler)``), as
every command did before. The console and the mapping of errors to exit codes are in
:mod:`tracelab.cli.execute`, loaded only when a command runs. This module imports argparse and
nothing heavy: ``tracelab --help``, ``--version`` and bad usage never load numpy, rich or any
layer below the CLI (issue 15; ``tests/cli/test_startup.py``).

Exit codes: 0 ok, 1 failure (a bug or an unexpected condition), 2 bad usage or bad input.
User errors (:class:`tracelab.errors.TracelabError`) print one line, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys

from tracelab.cli.commands import HELP
from tracelab.version import __version__

COMMANDS = list(HELP)
#: each command's parser (argparse only) and handler modules, imported for the command named only
PARSER_MODULE = "tracelab.cli.parsers.{}"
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


def _register(name: str, sub, common) -> None:
    """The full parser of one command: from its parser module, else from its handler module."""
    module = PARSER_MODULE.format(name)
    if importlib.util.find_spec(module) is None:
        module = COMMAND_MODULE.format(name)
    importlib.import_module(module).register(sub, common)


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
            _register(name, sub, common)
        else:
            sub.add_parser(name, parents=[common], help=HELP[name])
    return p


class _PandasAbsent:
    """A meta-path finder that reports pandas missing (see :func:`main`)."""

    def find_spec(self, name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError("pandas is not used by the tracelab command line", name=name)
        return None


def _without_pandas() -> None:
    """pyarrow imports pandas (0.2-0.7 s) at its first array or table whenever pandas is
    installed, only for its pandas conversions, which no command uses: the command-line
    process (``main()`` from the console script or ``python -m tracelab``, not a caller that
    passes ``argv``) declares pandas absent, unless already imported or
    ``TRACELAB_ALLOW_PANDAS=1`` (issue 15)."""
    if "pandas" not in sys.modules and os.environ.get("TRACELAB_ALLOW_PANDAS", "") != "1":
        sys.meta_path.insert(0, _PandasAbsent())


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        _without_pandas()
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if not getattr(args, "func", None):
        args.func = importlib.import_module(COMMAND_MODULE.format(args.command)).handler
    return importlib.import_module(EXECUTE_MODULE).execute(args)


if __name__ == "__main__":
    raise SystemExit(main())
