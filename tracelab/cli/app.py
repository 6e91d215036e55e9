"""Command-line entry point: parse, dispatch to a command module, print.

Each sub-command lives in ``tracelab/cli/commands/<name>.py`` and exposes
``register(sub, common)`` which adds its parser (with ``set_defaults(func=handler)``); only the
command being run is imported (:func:`build_parser`). Handlers take the parsed
``args`` and a :class:`tracelab.cli.console.Console` and return an exit code.

Exit codes: 0 ok, 1 failure (a bug or an unexpected condition), 2 bad usage or bad input.
User errors (:class:`tracelab.errors.TracelabError`) print one line, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from tracelab.cli.commands import HELP
from tracelab.cli.console import Console
from tracelab.errors import TracelabError
from tracelab.version import __version__

COMMANDS = list(HELP)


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
            importlib.import_module(f"tracelab.cli.commands.{name}").register(sub, common)
        else:
            sub.add_parser(name, parents=[common], help=HELP[name])
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    console = Console(quiet=args.quiet, verbose=args.verbose, json_mode=bool(getattr(args, "json", False)))
    try:
        return int(args.func(args, console) or 0)
    except TracelabError as e:
        console.error(str(e))
        return e.exit_code
    except KeyboardInterrupt:
        console.error("interrupted")
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
