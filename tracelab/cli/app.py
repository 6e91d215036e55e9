"""Command-line entry point: parse, dispatch to a command module, print.

Each sub-command lives in ``tracelab/commands/<name>.py`` and exposes ``register(sub)``
which adds its parser (with ``set_defaults(func=handler)``). Handlers take the parsed
``args`` and a :class:`tracelab.cli.console.Console` and return an exit code.

Exit codes: 0 ok, 1 failure (a bug or an unexpected condition), 2 bad usage or bad input.
User errors (:class:`tracelab.errors.TracelabError`) print one line, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from tracelab import __version__
from tracelab.errors import TracelabError

COMMANDS = ["run", "simulate", "ingest", "evaluate", "classify", "audit", "view", "predict"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # bad usage: one line, exit 2
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="tracelab", description="Probabilistic intersection traffic models from logs and video.")
    p.add_argument("--version", action="version", version=f"tracelab {__version__}")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="count", default=0, help="less output (no progress bars)")
    common.add_argument("-v", "--verbose", action="count", default=0, help="more output")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"tracelab.cli.commands.{name}")
        except ModuleNotFoundError as e:  # command not built yet
            if e.name == f"tracelab.cli.commands.{name}":
                continue
            raise
        mod.register(sub, common)
    return p


def main(argv: list[str] | None = None) -> int:
    from tracelab.cli.console import Console

    parser = build_parser()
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
